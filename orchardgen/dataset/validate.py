"""``orchardgen dataset validate``: prove a dataset directory is whole and sane.

Checks: the manifest's shape (:func:`orchardgen.dataset.manifest.check`: ids, canonical shard paths); every
shard listed in the manifest exists, is not empty, opens (a truncated or footer-less file is a problem, not
a traceback), matches its sha256, size and row count, reads with page-checksum verification and has the
columns of its schema version; its sidecar exists, loads (:func:`orchardgen.dataset.shard.load_sidecar`) and
agrees with the shard and the manifest (task, sha256, size, rows, frame ids); shards on disk that the
manifest does not list; per frame, the ids (every row: frame, tree, split, material, camera set and group
ids as :mod:`orchardgen.ids` documents them, the frame and group ids within their task's), and the
validators of the column table (:mod:`orchardgen.dataset.columns`: sizes within bounds, finite non-negative
depth of the right length, 8-bit images that decode at the frame's size, known label ids, a sane K, rigid
poses, known camera model and depth kind, a lens that builds, JSON columns that parse and agree with the
columns), split and tree as the shard's path says; frame ids unique; no tree in two splits.

Shards are checked one by one (in worker processes when there are many), then what spans shards. A shard
that passes every check of its own is stamped (``DATA/.validated/<task_id>.json``, for its exact bytes, its
sidecar's and these checks): the build checks and stamps each shard when its task is done, so finalize
(``use_stamps``) reads no row twice and, over thousands of shards, costs little more than their sha256.
``dataset validate`` reads every row.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen import atomic, ids, stamps
from orchardgen.dataset import columns
from orchardgen.dataset import manifest as manifests
from orchardgen.dataset import plan as plans
from orchardgen.dataset import shard as shards
from orchardgen.errors import InputError
from orchardgen.parallel import Workers

#: What opening or reading a damaged Parquet file raises (a truncated file, no footer, a bad page checksum).
PARQUET_ERRORS = (OSError, pa.ArrowException)


def _missing_columns(pf: pq.ParquetFile) -> list[str]:
    """Columns the shard's own schema version has but the file lacks."""
    try:
        md = json.loads((pf.schema_arrow.metadata or {}).get(b"orchardgen", b"{}"))
        version = int(str(md.get("schema", "")).rsplit("/", 1)[1])
    except (IndexError, ValueError, AttributeError):
        version = 1
    have = set(pf.schema_arrow.names)
    return [c.name for c in columns.COLUMNS if c.since <= version and c.name not in have]


def _file_task(pf: pq.ParquetFile) -> str | None:
    """The task id the shard's own metadata records, if any."""
    try:
        md = json.loads((pf.schema_arrow.metadata or {}).get(b"orchardgen", b"{}"))
        tid = md.get("task", {}).get("task_id")
    except (ValueError, AttributeError):
        return None
    return tid if isinstance(tid, str) else None


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0]


def _sidecar(data: Path, e: dict) -> tuple[dict | None, list[str]]:
    """The entry's sidecar and what is wrong with it on its own or against the manifest."""
    p = shards.sidecar_path(data, e)
    rel = p.relative_to(data)
    if not p.exists() and not p.is_symlink():
        return None, [f"{rel}: missing (the sidecar of {e['path']})"]
    try:
        sc = shards.load_sidecar(p, e)
    except InputError as exc:
        msg = str(exc)
        return None, [str(rel) + msg[len(str(p)):] if msg.startswith(str(p)) else f"{rel}: {msg}"]
    out = []
    for key in ("sha256", "rows", "bytes"):
        if sc[key] != e[key]:
            out.append(f"{rel}: {key} {sc[key]!r} differs from the manifest's {e[key]!r} for {e['path']}")
    return sc, out


#: ``dataset validate`` (and finalize's check) reads shards in worker processes (at most this many, at most
#: the CPUs this process may use) when the manifest lists at least PARALLEL_SHARDS shards.
MAX_WORKERS = 8
PARALLEL_SHARDS = 64


STAMP_SCHEMA = "orchardgen.validated/2"
#: What the checks are: a stamp made by other validators (this file or the column table changed) is not used.
CHECKS = hashlib.sha256(Path(__file__).read_bytes() + Path(columns.__file__).read_bytes()).hexdigest()


def stamp_path(data_dir, e: dict) -> Path:
    """``DATA/.validated/<task_id>.json``: the record that a shard passed every check of its own."""
    return ids.join(Path(data_dir) / ".validated", "task", e["task_id"], ".json", where="task_id")


def _identity(p: Path) -> list | None:
    """What changes whenever a file's bytes do (device, inode, size, modification and change times: the
    change time cannot be set back by a user), or None when it cannot be read."""
    try:
        st = p.stat()
    except OSError:
        return None
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


def _stamp(e: dict, shard_sha: str, sidecar_sha: str | None, ident: list | None) -> dict:
    """What a stamp records: the checks, the manifest entry, the shard's and the sidecar's sha256 and the
    shard file's identity (:func:`_identity`) when it was checked."""
    return {"schema": STAMP_SCHEMA, "task_id": e["task_id"], "checks": CHECKS,
            "entry": {k: e[k] for k in sorted(e)}, "shard_sha256": shard_sha, "sidecar_sha256": sidecar_sha,
            "shard_identity": ident}


def _sha256_of(p: Path) -> str | None:
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError:
        return None


def validate(data_dir, sample_every: int = 1, manifest: dict | None = None, use_stamps: bool = False) -> list[str]:
    """All problems found, as lines naming the shard (and frame). Empty when the dataset is valid.
    ``manifest``: check this manifest (not yet written) instead of ``DATA/dataset.json``. A manifest that is
    not one (wrong shape, ids that could leave the dataset) is an :class:`InputError`, not a problem list.

    A shard that passes every check of its own with every frame checked gets a stamp
    (``DATA/.validated/<task_id>.json``: the checks' version, its manifest entry, its sha256 and its sidecar's).
    With ``use_stamps`` (finalize), a shard whose stamp matches (same checks, same entry, the shard's sha256
    computed now and the sidecar's bytes) is not read row by row again: its frame ids are its sidecar's (they
    were checked equal). Without it (``dataset validate``) every shard is read.

    Each shard is checked on its own (:func:`_shard_findings`; many shards in worker processes), then the
    findings are taken shard by shard, in the manifest's order, with what spans shards (a frame id in two
    shards, a tree in two splits): the same lines, in the same order, as checking one shard after another."""
    data = Path(data_dir)
    problems: list[str] = []
    man = manifests.load(data) if manifest is None else manifests.check(manifest, data / "dataset.json")
    problems += stray_files(data, {e["path"] for e in man["shards"]})
    split_of_tree: dict[str, set[str]] = {}
    for split, trees in man["splits"].items():
        for t in trees:
            split_of_tree.setdefault(t, set()).add(split)
    seen_ids: dict[str, str] = {}
    entries = man["shards"]
    findings = _map_shards(data, entries, sample_every, use_stamps)
    for e, found in zip(entries, findings):
        rel = e["path"]
        split_of_tree.setdefault(e["tree_id"], set()).add(e["split"])
        for item in found:
            if isinstance(item, str):
                problems.append(item)
                continue
            before, fid, after, tree_split = item  # a row: its own lines, then what needs the other shards
            problems += before
            if fid is None:
                continue
            if fid in seen_ids:
                problems.append(f"{rel}: frame {fid} also in {seen_ids[fid]}")
            seen_ids[fid] = rel
            problems += after
            split_of_tree.setdefault(tree_split[0], set()).add(tree_split[1])
    for tree, splits in sorted(split_of_tree.items()):
        if len(splits) > 1:
            problems.append(f"tree {tree} is in more than one split: {', '.join(sorted(splits))}")
    return problems


def _map_shards(data: Path, entries: list[dict], sample_every: int, use_stamps: bool):
    """:func:`_shard_findings` of each entry, in order (in forked worker processes when there are many)."""
    n = plans.workers(MAX_WORKERS) if len(entries) >= PARALLEL_SHARDS else 1
    with Workers(n, start="fork") as pool:
        yield from pool.imap(functools.partial(_findings_of, data, sample_every, use_stamps), entries,
                             chunksize=max(1, min(32, len(entries) // (4 * n))))


def _findings_of(data: Path, sample_every: int, use_stamps: bool, e: dict) -> list:
    return _shard_findings(data, e, sample_every, use_stamps)


def _shard_findings(data: Path, e: dict, sample_every: int, use_stamps: bool = False, locked: bool = False) -> list:
    """What one manifest entry's shard and sidecar show on their own, in order: problem lines, and per row
    ``(lines, frame_id, lines_after, (tree_id, split))`` (frame_id None when the row's ids are bad: then
    nothing after); the frame id is checked against the other shards' by :func:`validate` between the two.
    Stamps the shard when everything of its own passed with every frame checked; with ``use_stamps`` a
    matching stamp stands for the row-by-row reading (see :func:`validate`)."""
    rel = e["path"]
    p = shards.shard_path(data, e)
    out: list = []
    if Path(rel).parts[:3] != ("shards", e["split"], e["tree_id"]):
        out.append(f"{rel}: path does not match its split {e['split']!r} and tree {e['tree_id']!r}")
    sc, found = _sidecar(data, e)
    out += found
    if not p.is_file():
        out.append(f"{rel}: {'missing' if not p.exists() else 'not a file'}")
        return out
    ident = _identity(p)
    size = p.stat().st_size
    if size == 0:
        out.append(f"{rel}: empty file (0 bytes)")
        return out
    if size != e["bytes"]:
        out.append(f"{rel}: {size} bytes, the manifest says {e['bytes']}")
    sha = shards.sha256_file(p)
    if sha != e["sha256"]:
        out.append(f"{rel}: sha256 differs from the manifest (corrupt or replaced)")
    if sc is not None and sha != sc["sha256"]:
        out.append(f"{rel}: sha256 differs from its sidecar {shards.sidecar_path(data, e).relative_to(data)}")
    stamp = None
    if not out and sc is not None and isinstance(sc.get("frames"), list) and ident == _identity(p):
        stamp = _stamp(e, sha, _sha256_of(shards.sidecar_path(data, e)), ident)
        if use_stamps and _read_stamp(data, e) == stamp:  # these exact bytes passed these checks
            return [([], fid, [], (e["tree_id"], e["split"])) for fid in sc["frames"]]
    try:
        pf = pq.ParquetFile(str(p), page_checksum_verification=True)
        num_rows = pf.metadata.num_rows
    except PARQUET_ERRORS as exc:  # truncated, no footer
        out.append(f"{rel}: cannot be read as Parquet (truncated or damaged): {_first_line(exc)}")
        return out
    if num_rows != e["rows"]:
        out.append(f"{rel}: {num_rows} rows, the manifest says {e['rows']}")
    if sc is not None and num_rows != sc["rows"]:
        out.append(f"{rel}: {num_rows} rows, its sidecar says {sc['rows']}")
    file_task = _file_task(pf)
    if file_task is not None and file_task != e["task_id"]:
        out.append(f"{rel}: the shard's metadata names task {file_task!r}, the manifest {e['task_id']!r}"[:300])
    missing = _missing_columns(pf)
    if missing:
        out.append(f"{rel}: columns missing: {', '.join(missing)}")
        return out
    frame_ids: list = []
    try:
        for rg in range(pf.num_row_groups):
            for row in pf.read_row_group(rg).to_pylist():
                full = len(frame_ids) % sample_every == 0
                out.append(_row_problems(rel, e, row, full))
                frame_ids.append(row.get("frame_id"))
    except PARQUET_ERRORS as exc:  # a bad page checksum, a page that does not decompress
        out.append(f"{rel}: cannot be read: {_first_line(exc)}")
        return out
    if sc is not None and "frames" in sc and sc["frames"] != frame_ids:
        out.append(f"{rel}: frame ids differ from those its sidecar lists")
    clean = all(not isinstance(x, str) and not x[0] and x[1] is not None and not x[2]
                and x[3] == (e["tree_id"], e["split"]) for x in out)
    if (stamp is not None and clean and sample_every == 1 and stamp["sidecar_sha256"] is not None
            and _identity(p) == stamp["shard_identity"]):
        _write_stamp(data, e, stamp, locked)
    return out


def _read_stamp(data: Path, e: dict) -> dict | None:
    """The shard's stamp if this user's checker wrote it (its signature verifies, :mod:`orchardgen.stamps`),
    else None: a stamp edited, forged, or written by someone else is no stamp."""
    try:
        doc = json.loads(stamp_path(data, e).read_text())
    except (OSError, ValueError):
        return None
    return stamps.verified(doc)


def _write_stamp(data: Path, e: dict, stamp: dict, locked: bool = False) -> None:
    """Write a shard's signed stamp unless it is there already, under its task's lock (``locked``: the caller
    holds it), so that another validator does not take the stamp's temp file for a killed writer's; a task
    another process holds, a dataset that cannot be written to (read-only, full), or a user without a stamp
    key just has no stamp."""
    from orchardgen.dataset.build import task_lock

    if _read_stamp(data, e) == stamp:
        return
    signed = stamps.sign(stamp)
    if signed is None:
        return
    try:
        if locked:
            atomic.write_json(stamp_path(data, e), signed, sort_keys=True)
            return
        with task_lock(data, e["task_id"]) as held:
            if held:
                atomic.write_json(stamp_path(data, e), signed, sort_keys=True)
    except OSError:
        pass


def stray_files(data: Path, listed: set[str]) -> list[str]:
    """What does not belong in a finished dataset: files under shards/ that the manifest does not list, temp
    files of atomic writes anywhere (a killed writer's; not those of a task another process holds now) and
    staging folders of prediction sets (a killed or running writer's). One line each."""
    from orchardgen.dataset.build import temp_busy

    out = []
    temps = set(atomic.stray_temps(data))
    for p in sorted((data / "shards").rglob("*")) if (data / "shards").is_dir() else []:
        rel = str(p.relative_to(data))
        if p.is_file() and rel not in listed and p not in temps:
            out.append(f"{rel}: file under shards/ that the manifest does not list")
    for p in sorted(temps):
        if temp_busy(data, p):
            continue  # a write another process is making (a task's, or the plan's and manifest's): not left over
        out.append(f"{p.relative_to(data)}: temp file of an interrupted write (the next run of the command that"
                   " writes it removes it)")
    staging = data / "predictions" / ".staging~"
    if staging.is_dir() and any(q.name != "lock" for q in staging.iterdir()):
        out.append("predictions/.staging~: prediction sets being written, or left by a killed writer"
                   f" ({', '.join(sorted(q.name for q in staging.iterdir() if q.name != 'lock'))[:200]})")
    return out  # .work/ holds the resumable frames of unfinished tasks: the build's own state, cleaned by it


def verify_file(data_dir, e: dict) -> str | None:
    """Why a listed shard's bytes are not the manifest's (None: they are), for readers: its size, and its
    sha256 unless its stamp proves the file has not changed since these checks read it (same identity,
    :func:`_identity`, and the manifest's entry). Page checksums then cover what is read; this covers the
    rest of the file."""
    data = Path(data_dir)
    p = shards.shard_path(data, e)
    ident = _identity(p)
    if ident is None:
        return "missing"
    if ident[2] != e["bytes"]:
        return f"{ident[2]} bytes, the manifest says {e['bytes']}"
    st = _read_stamp(data, e)
    stamped = st.get("entry", {}) if st is not None else {}
    if (st is not None and st.get("shard_identity") == ident and st.get("shard_sha256") == e["sha256"]
            and all(stamped.get(k) == e[k] for k in ("path", "task_id", "bytes", "sha256"))):
        return None  # a selected entry (rows kept, shots) is the same shard
    if shards.sha256_file(p) != e["sha256"]:
        return "sha256 differs from the manifest (corrupt or replaced)"
    return None


def check_shard(data_dir, entry: dict) -> list[str]:
    """The checks of one shard on its own (no other shard is looked at), every frame, stamping it when it
    passes: for a build to call when a task's shard and sidecar are written, so that finalize does not read
    the shard's rows again (``entry``: the manifest entry, :func:`orchardgen.dataset.manifest.entry_of`).
    Returns the problem lines (empty: stamped). The caller holds the task's lock."""
    found = _shard_findings(Path(data_dir), entry, 1, locked=True)
    return [x for x in found if isinstance(x, str)] + [line for x in found if not isinstance(x, str)
                                                      for line in x[0] + x[2]]


def _row_problems(rel: str, e: dict, row: dict, full: bool) -> tuple:
    """One row: its ids (always) and with ``full`` every column's validator; then (ids good) the shard it is
    in. ``(lines, frame_id or None, lines_after, (tree_id, split))``: see :func:`_shard_findings`."""
    fid = row.get("frame_id")
    bad_ids = columns.id_problems(row)
    name = fid if ids.valid("frame", fid) else repr(fid)[:80]
    out = [f"{rel}: frame {name}: {m}" for m in (columns.problems(row) if full else bad_ids)]
    if bad_ids:
        return out, None, [], None
    after = []
    if row.get("tree_id") != e["tree_id"] or row.get("split") != e["split"]:
        after.append(f"{rel}: frame {fid}: tree/split {row.get('tree_id')}/{row.get('split')}"
                     f" differ from the shard's {e['tree_id']}/{e['split']}")
    for key in ("material", "camera_set"):
        if key in row and row[key] != e[key]:
            after.append(f"{rel}: frame {fid}: {key} {row[key]!r} differs from the shard's {e[key]!r}")
    task = e["task_id"]
    for key in ("frame_id", "group_id"):
        if key in row and not row[key].startswith(task + "."):
            after.append(f"{rel}: frame {fid}: {key} {row[key]!r} is not within the shard's task {task!r}"
                         f" ({task}.<...>)")
    return out, fid, after, (row["tree_id"], row["split"])
