"""Reading a dataset: ``orchardgen.dataset.open(DATA)``.

    ds = orchardgen.dataset.open("data/default")
    for f in ds.frames(split="train", camera_set="box"):   # decoded, one row group in memory at a time
        f["rgb"], f["depth"], f["labels"], f["K"], f["cam2world"], f["meta"]
    f = ds.get("envy_s7_000.bark_brown.front.0003.c")
    for group in ds.groups(split="val"):                    # stereo / multi-view groups, in view order
        ...
    for entry in ds.select(split="val"):                    # one shard at a time, columns projected
        for f in ds.rows(entry, columns=["frame_id", "depth", "labels"]):
            ...
    ds.frames(camera_set=["cam[0:4]", "box_cam[0:4]"])      # camera positions 0-3 of two sets
    ds.select(camera_set="cam", views="one-per-rig")        # one view of each stereo rig, seeded

The user-facing side is a sequence of frames (:class:`Frames`)::

    len(ds), ds[0], [f.frame_id for f in ds]                 # every frame, in manifest and file order
    val = ds.where(split="validation", camera_set="box_stereo", view="l")   # "validation" = "val"
    f = val[0]; f["depth"][f["depth"] == 0] = float("nan")   # writable float32 metres

A frame (:class:`orchardgen.dataset.columns.Frame`) holds ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32
metres (0 = no surface; writable), ``labels`` (H, W) uint8, ``K`` (3, 3), ``cam2world`` (4, 4), ``tree_to_world``,
``box_to_world``, ``part_ids``/``cylinder_ids`` (int32), ``radius`` (float32) and ``parts`` where the shard has
the pruning ground truth, ``meta`` (the frame's full metadata) and every scalar column (ids, ``shot``,
``view``, sizes, ``camera_model``, ``depth_kind``, ...).

A name the dataset does not have (a split, tree, camera set, material or view that would match nothing) is
refused with the names it has (:class:`orchardgen.errors.InputError`); ``train`` and ``val`` are always
names of splits, possibly empty ones.

Camera sets may carry position ranges and ``views`` picks one view per rig (:mod:`orchardgen.dataset.select`);
an entry of :meth:`Dataset.select` then holds ``shots`` / ``views`` and the ``rows`` it keeps, and
:meth:`Dataset.rows` reads only those rows.

Columns may be named as stored (``labels_png``) or as decoded (``labels``); see
:func:`orchardgen.dataset.columns.columns_for`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen.dataset import columns as cols
from orchardgen.dataset import manifest as manifests
from orchardgen.dataset import shard as shards
from orchardgen.errors import InputError

DEPTH_KINDS = ("planar", "range")
#: Split names as Hugging Face names them → the name a dataset may use instead (``ds.where(split="validation")``
#: selects a dataset's ``val`` split, and the other way round).
SPLIT_ALIASES = {"validation": "val", "val": "validation"}
#: What pyarrow raises for a damaged Parquet file (no footer, truncated, a page whose checksum fails).
PARQUET_ERRORS = (OSError, pa.ArrowException)

class Dataset:
    def __init__(self, data_dir, manifest: dict | None = None):
        self.root = Path(data_dir)
        self.manifest = manifests.load(self.root) if manifest is None else manifest
        self.shards = self.manifest["shards"]
        self._index: dict[str, tuple[str, int]] | None = None
        self._verified: set[str] = set()  # shards whose whole file was checked (validate.verify_file)

    @property
    def splits(self) -> dict[str, list[str]]:
        return self.manifest["splits"]

    @property
    def trees(self) -> list[str]:
        return sorted({s["tree_id"] for s in self.shards})

    def __len__(self) -> int:
        return self.manifest["totals"]["frames"]

    def split_name(self, split):
        """A split name (or a list of them) as this dataset spells it: ``validation`` → ``val`` where the dataset
        has ``val`` and no ``validation`` (and the other way round); other names unchanged, None stays None."""
        if split is None:
            return None
        if isinstance(split, (list, tuple, set)):
            return [self.split_name(s) for s in split]
        if split not in self.splits and SPLIT_ALIASES.get(split) in self.splits:
            return SPLIT_ALIASES[split]
        return split

    def where(self, split=None, tree=None, camera_set=None, material=None, view=None, views: str = "all",
              view_seed: int = 0, depth_kind: str | None = None) -> Frames:
        """The matching frames as a sequence (:class:`Frames`: ``len``, ``[i]``, iteration). Each keyword takes a
        name or a list of names (None: all); ``split`` also as Hugging Face names it (``validation`` for ``val``);
        ``view`` is the frame's view (``c``, ``l``, ``r`` or a multi-view index); ``camera_set``, ``views``,
        ``view_seed`` and ``depth_kind`` as in :meth:`frames`."""
        return Frames(self, dict(split=split, tree=tree, camera_set=camera_set, material=material, views=views,
                                 view_seed=view_seed), view, depth_kind)

    def __getitem__(self, i: int) -> cols.Frame:
        return self.where()[i]

    def __iter__(self) -> Iterator[cols.Frame]:
        return iter(self.where())

    def known(self, field: str) -> list[str]:
        """The names a selection by ``field`` (split, tree, camera_set, material) can take in this dataset."""
        if field == "split":  # train and val are always names of splits, possibly empty ones
            return sorted({*self.splits, "train", "val"})
        key = {"tree": "tree_id"}.get(field, field)
        return sorted({s[key] for s in self.shards})

    def check_names(self, **wanted) -> None:
        """Refuse a selection by a name the dataset does not have (a split, tree, camera set or material that
        would match nothing): one line naming the field, the name and the names it has. None passes."""
        for field, want in wanted.items():
            if want is None:
                continue
            known = self.known(field)
            for name in [want] if isinstance(want, str) else list(want):
                if name not in known:
                    hint = " ('validation' is accepted for 'val')" if field == "split" else ""
                    raise InputError(f"{field}: {name!r} matches nothing in {self.root}: its {field.replace('_', ' ')}s"
                                     f" are {', '.join(known) or 'none'}{hint}")

    def select(self, split=None, tree=None, camera_set=None, material=None, views: str = "all",
               view_seed: int = 0, view=None) -> list[dict]:
        """Manifest entries of the shards that match (None matches everything; lists allowed). ``camera_set``
        names may carry position ranges (``cam[0:4]``); ``views = "one-per-rig"`` keeps one view per rig,
        seeded by ``view_seed``, among the views named by ``view`` (a name or a list: ``["l", "r"]``; None: all)
        (:mod:`orchardgen.dataset.select`). Such an entry is a copy holding what it keeps (``shots``, ``views``,
        ``view_seed``, ``view_names``) and the number of rows it keeps (``rows``)."""
        from orchardgen.dataset import select as sel

        if views not in sel.VIEW_MODES:
            raise InputError(f"views: must be one of {', '.join(sel.VIEW_MODES)}, got {views!r}")
        selectors = sel.parse_camera_sets(camera_set)
        named = None if view is None else sorted({view} if isinstance(view, str) else set(view)) or None
        names = None if selectors is None else [s.name for s in selectors]
        split = self.split_name(split)
        self.check_names(split=split, tree=tree, camera_set=names, material=material)

        def ok(value, want):
            return want is None or value == want or (isinstance(want, (list, tuple, set)) and value in want)

        out = []
        infos = self.manifest.get("camera_sets") or {}
        for s in self.shards:
            if not (ok(s["split"], split) and ok(s["tree_id"], tree) and ok(s["camera_set"], names)
                    and ok(s["material"], material)):
                continue
            shots = None if selectors is None else sel.shots_for(s["camera_set"], selectors, infos.get(s["camera_set"]))
            if shots is None and views == "all" and named is None:
                out.append(s)
                continue
            e = {**s, "shots": shots, "views": views, "view_seed": int(view_seed), "view_names": named}
            kept = sel.rows_kept(e, infos.get(s["camera_set"]))
            e["rows"] = kept if kept is not None else int(np.count_nonzero(self._mask(e)))
            out.append(e)
        return out

    def _mask(self, entry: dict):
        """The rows of a shard that a selected entry keeps (None: all)."""
        from orchardgen.dataset import select as sel

        if not sel.partial(entry):
            return None
        t = self._table(entry, ["shot", "view"])
        return sel.row_mask(entry, np.asarray(t.column("shot").to_pylist(), np.int64),
                            np.asarray(t.column("view").to_pylist(), object))

    def path(self, entry: dict) -> Path:
        """The shard file of an entry (``shards/<split>/<tree_id>/<task_id>.parquet``, ids checked)."""
        return shards.shard_path(self.root, entry)

    def _open(self, entry: dict) -> pq.ParquetFile:
        """The entry's shard, opened with page-checksum verification (every page read is checked against the
        CRC written with it): a damaged file is a one-line :class:`InputError` naming it."""
        p = self.path(entry)
        if entry["task_id"] not in self._verified and p.is_file():  # the pages not read are the manifest's too
            from orchardgen.dataset.validate import verify_file

            why = verify_file(self.root, entry)
            if why:
                raise InputError(f"{p}: damaged shard, not read: {why} (run `orchardgen dataset validate`)")
            self._verified.add(entry["task_id"])
        try:
            return pq.ParquetFile(str(p), memory_map=True, page_checksum_verification=True)
        except FileNotFoundError:
            raise InputError(f"{p}: missing (listed in {self.root / 'dataset.json'})") from None
        except PARQUET_ERRORS as exc:
            raise InputError(_damaged(p, exc)) from None

    def _table(self, entry: dict, columns) -> pa.Table:
        """Whole columns of one shard (small ones: ids, shots), verified like every read."""
        pf = self._open(entry)
        try:
            return pf.read(columns=columns, use_threads=False)
        except PARQUET_ERRORS as exc:
            raise InputError(_damaged(self.path(entry), exc)) from None

    def _iter_rows(self, entry: dict, columns=None) -> Iterator[dict]:
        pf = self._open(entry)
        if columns is not None:  # shards of an older schema lack the newer columns
            have = set(pf.schema_arrow.names)
            columns = cols.in_shard(columns, have)  # with the other encodings it holds (rgb_zstd for rgb_png)
        keep = self._mask(entry)
        first = 0
        for rg in range(pf.num_row_groups):  # one row group (a few frames) in memory at a time
            n = pf.metadata.row_group(rg).num_rows
            part = None if keep is None else keep[first:first + n]
            first += n
            if part is not None and not part.any():
                continue
            try:
                table = pf.read_row_group(rg, columns=columns, use_threads=False)
            except PARQUET_ERRORS as exc:
                raise InputError(_damaged(self.path(entry), exc)) from None
            if part is not None and not part.all():
                table = table.filter(pa.array(part))
            for batch in table.to_batches():
                for row in shards.rows_of_batch(batch):
                    yield self._checked(entry, row)

    def _checked(self, entry: dict, row: dict) -> dict:
        """``row`` if its ids are valid (they become file names downstream: checked where they are read)."""
        bad = cols.id_problems(row)
        if bad:
            raise InputError(f"{self.path(entry)}: frame {str(row.get('frame_id'))[:80]!r}: {bad[0]}"
                             " (run `orchardgen dataset validate`)")
        return row

    def _decode(self, entry: dict, row: dict) -> cols.Frame:
        try:
            return shards.decode_row(row)
        except (ValueError, TypeError, KeyError, RecursionError) as exc:  # a cell of the wrong size or type
            raise InputError(f"{self.path(entry)}: frame {str(row.get('frame_id'))[:80]!r}: cannot be decoded"
                             f" ({_first_line(exc)}; run `orchardgen dataset validate`)") from None

    def rows(self, entry: dict, columns=None, decode: bool = True, depth_kind: str | None = None) -> Iterator[dict]:
        """The frames of one shard (an entry of :meth:`select` or :attr:`shards`), in file order, one row
        group in memory at a time. ``columns``: stored or decoded names to read (None: all), with what their
        decoders need; ``decode=False`` gives raw rows (binary cells as Arrow buffers); ``depth_kind`` as in
        :meth:`frames`."""
        if depth_kind not in (None, *DEPTH_KINDS):
            raise InputError(f"depth_kind: must be planar or range, got {depth_kind!r}")
        names = None if columns is None else cols.columns_for(columns)
        for row in self._iter_rows(entry, names):
            if not decode:
                yield row
                continue
            f = self._decode(entry, row)
            if depth_kind and "depth" in f and f.get("depth_kind", "planar") != depth_kind:
                f["depth"] = convert_depth(f, depth_kind)
                f["depth_kind"] = depth_kind
            yield f

    def frames(self, split=None, tree=None, camera_set=None, material=None, columns=None,
               decode: bool = True, depth_kind: str | None = None, views: str = "all",
               view_seed: int = 0) -> Iterator[dict]:
        """Frames of the matching shards, in manifest order; memory bounded by a couple of rows.
        ``depth_kind`` = ``planar`` or ``range`` converts each frame's depth to that kind (fisheye frames
        store range, pinhole frames planar z); None leaves it as stored. ``camera_set``, ``views`` and
        ``view_seed`` as in :meth:`select`."""
        if depth_kind not in (None, *DEPTH_KINDS):
            raise InputError(f"depth_kind: must be planar or range, got {depth_kind!r}")
        for entry in self.select(split, tree, camera_set, material, views, view_seed):
            yield from self.rows(entry, columns, decode, depth_kind)

    def _build_index(self) -> dict[str, tuple[dict, int]]:
        idx = {}
        for entry in self.shards:
            table = self._table(entry, ["frame_id"])
            for i, fid in enumerate(table.column("frame_id").to_pylist()):
                idx[fid] = (entry, i)
        return idx

    def frame_ids(self, **filters) -> list[str]:
        """Frame ids of the frames :meth:`select` (same keywords) keeps, in manifest and file order."""
        out = []
        for entry in self.select(**filters):
            table = self._table(entry, ["frame_id"])
            keep = self._mask(entry)
            if keep is not None:
                table = table.filter(pa.array(keep))
            out += table.column("frame_id").to_pylist()
        return out

    def get(self, frame_id: str) -> dict:
        """One decoded frame by id (its depth writable, as :meth:`where`'s frames)."""
        if self._index is None:
            self._index = self._build_index()
        if frame_id not in self._index:
            raise KeyError(frame_id)
        entry, i = self._index[frame_id]
        pf = self._open(entry)
        rows_before = 0
        for rg in range(pf.num_row_groups):
            n = pf.metadata.row_group(rg).num_rows
            if i < rows_before + n:
                try:
                    row = pf.read_row_group(rg, use_threads=False).slice(i - rows_before, 1).to_pylist()[0]
                except PARQUET_ERRORS as exc:
                    raise InputError(_damaged(self.path(entry), exc)) from None
                return writable(self._decode(entry, self._checked(entry, row)))
            rows_before += n
        raise KeyError(frame_id)

    def groups(self, split=None, tree=None, camera_set=None, material=None) -> Iterator[list[dict]]:
        """Stereo / multi-view groups: lists of decoded frames sharing a group_id. A group never
        crosses shards (a shard is one tree × material × camera set). ``camera_set`` as in :meth:`select`."""
        for entry in self.select(split, tree, camera_set, material):
            current, members = None, []
            for row in self._iter_rows(entry):
                if row["group_id"] != current and members:
                    yield members
                    members = []
                current = row["group_id"]
                members.append(self._decode(entry, row))
            if members:
                yield members


class Frames:
    """A selection of a dataset's frames as a sequence: ``len(v)``, ``v[i]`` (negative too), ``for f in v``, in
    manifest and file order (:meth:`Dataset.where`). Frames are decoded on access; their depth (float32 metres) is a
    writable copy. Iterating reads each shard once, a row group at a time; ``v[i]`` reads the row group holding
    frame i (the last one read is kept, so consecutive indices decode each row group once)."""

    def __init__(self, ds: Dataset, filters: dict, view=None, depth_kind: str | None = None):
        if depth_kind not in (None, *DEPTH_KINDS):
            raise InputError(f"depth_kind: must be planar or range, got {depth_kind!r}")
        self.ds, self.filters, self.depth_kind = ds, filters, depth_kind
        self.view = None if view is None else {view} if isinstance(view, str) else set(view)
        self.entries = ds.select(**filters)
        if self.view is not None:
            seen = {v for e in self.entries for v in ds._table(e, ["view"]).column("view").to_pylist()}
            for v in sorted(self.view - seen):
                raise InputError(f"view: {v!r} matches nothing in the selected frames of {ds.root}: their views are"
                                 f" {', '.join(sorted(seen)) or 'none'}")
        self._rows: list[tuple[int, int]] | None = None  # (entry index, row in its file) of each frame
        self._cached: tuple | None = None  # (entry index, row group, first row, table)

    def _index(self) -> list[tuple[int, int]]:
        if self._rows is None:
            rows = []
            for k, e in enumerate(self.entries):
                t = self.ds._table(e, ["view"])
                keep = np.ones(t.num_rows, bool)
                mask = self.ds._mask(e)
                if mask is not None:
                    keep &= mask
                if self.view is not None:
                    keep &= np.isin(np.asarray(t.column("view").to_pylist(), object), list(self.view))
                rows += [(k, int(j)) for j in np.flatnonzero(keep)]
            self._rows = rows
        return self._rows

    def __len__(self) -> int:
        if self._rows is None and self.view is None:
            return sum(int(e["rows"]) for e in self.entries)
        return len(self._index())

    def __getitem__(self, i: int) -> cols.Frame:
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"frame index must be an integer, got {type(i).__name__}")
        rows = self._index()
        if not -len(rows) <= i < len(rows):
            raise IndexError(f"frame index {i} out of range for {len(rows)} frames")
        k, j = rows[int(i)]
        entry = self.entries[k]
        c = self._cached
        if c is None or c[0] != k or not c[2] <= j < c[2] + c[3].num_rows:
            pf = self.ds._open(entry)
            first = 0
            for rg in range(pf.num_row_groups):
                n = pf.metadata.row_group(rg).num_rows
                if j < first + n:
                    break
                first += n
            try:
                table = pf.read_row_group(rg, use_threads=False)
            except PARQUET_ERRORS as exc:
                raise InputError(_damaged(self.ds.path(entry), exc)) from None
            c = self._cached = (k, rg, first, table)
        row = c[3].slice(j - c[2], 1).to_pylist()[0]
        return self._finish(self.ds._decode(entry, self.ds._checked(entry, row)))

    def _finish(self, f: cols.Frame) -> cols.Frame:
        if self.depth_kind and "depth" in f and f.get("depth_kind", "planar") != self.depth_kind:
            f["depth"] = convert_depth(f, self.depth_kind)
            f["depth_kind"] = self.depth_kind
        return writable(f)

    def __iter__(self) -> Iterator[cols.Frame]:
        for e in self.entries:
            for f in self.ds.rows(e):
                if self.view is None or f["view"] in self.view:
                    yield self._finish(f)

    def frame_ids(self) -> list[str]:
        """The frame ids, in order (reads only the id column)."""
        by_entry: dict[int, list[int]] = {}
        for k, j in self._index():
            by_entry.setdefault(k, []).append(j)
        out = []
        for k, rows in by_entry.items():
            ids_ = self.ds._table(self.entries[k], ["frame_id"]).column("frame_id").to_pylist()
            out += [ids_[j] for j in rows]
        return out

    def __repr__(self) -> str:
        shown = {k: v for k, v in self.filters.items() if v is not None and (k, v) not in (("views", "all"),
                                                                                          ("view_seed", 0))}
        if self.view is not None:
            shown["view"] = sorted(self.view)
        return f"<orchardgen frames of {self.ds.root.name}: {len(self)} frames {shown or ''}>"


def writable(f: cols.Frame) -> cols.Frame:
    """``f`` with its depth as a writable array (the reader's decode is a read-only view of the shard's buffer)."""
    d = f.get("depth")
    if isinstance(d, np.ndarray) and not d.flags.writeable:
        f["depth"] = d.copy()
    return f


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0][:300]


def _damaged(path, exc: BaseException) -> str:
    return f"{path}: damaged shard, not read: {_first_line(exc)} (run `orchardgen dataset validate`)"


def convert_depth(f: dict, kind: str):
    """A decoded frame's depth as ``kind`` (planar or range)."""
    from orchardgen import camera, fisheye

    if kind == "range":  # stored planar (pinhole)
        return fisheye.planar_to_range(f["K"], f["depth"])
    lens = camera.lens_from(f.get("camera_model", "pinhole"), f["camera_params"])
    if not isinstance(lens, fisheye.FisheyeLens):
        raise InputError(f"frame {f.get('frame_id')}: range depth of a {f.get('camera_model')} camera")
    return fisheye.range_to_planar(lens, f["depth"])


def planned(plan: dict, data_dir=".") -> Dataset:
    """A dataset as planned (a ``plan.json`` document, not built): its shards are the plan's tasks with the
    frames planned as rows, so :meth:`Dataset.select` counts what a selection keeps before anything is
    rendered; reading a frame needs the built dataset."""
    info = plan.get("scene_info") or {}
    shards = [{"task_id": t["task_id"], "tree_id": t["tree_id"], "split": t["split"], "material": t["material"],
               "camera_set": t["camera_set"], "rows": int(t["frames"])} for t in plan["tasks"]]
    return Dataset(data_dir, {"splits": plan["splits"], "camera_sets": info.get("camera_sets"),
                              "tree_kinds": info.get("tree_kinds"), "shards": shards,
                              "totals": {"frames": sum(e["rows"] for e in shards)}})


def open_dataset(data_dir) -> Dataset:
    if not Path(data_dir).exists():
        raise InputError(f"{data_dir}: no such dataset directory")
    return Dataset(data_dir)
