"""Choosing frames at read time: camera-set selectors with position ranges, tree re-splits by seed, and one
view per stereo rig. Numpy only; :class:`orchardgen.dataset.reader.Dataset` applies them.

**Camera-set selectors.** Wherever camera sets are chosen when reading, a set may carry a range of its
camera positions (:mod:`orchardgen.scene.shots`: an arc pose with all its heights, a ``levels`` place, a
multiview pair, a ``fixed`` entry), written like a Python slice of non-negative integers::

    cam            every frame of set cam
    cam[0:4]       positions 0, 1, 2, 3 (the paper's cam1..cam4), every height and view
    box_cam[4:]    positions 4 to the last
    cam[7]         position 7 only

One name given several times selects the union of its ranges. A range needs the dataset's record of
positions (``dataset.json`` ``camera_sets``, written from plans made by this version); a range past a set's
last position is an error.

**Seeded tree splits** (:func:`split_seed`, :func:`resolve_splits`): the paper's ablations are "5 seeds
varying which trees are sampled" (8 train + 2 validation trees of 10). ``split_seed(trees, S, n_trees,
val_fraction)`` draws them from the dataset's trees, deterministically in S, the validation trees disjoint
from the training trees; one render then serves every seed. Without a seed the manifest's own split holds.

**Views.** ``views = "one-per-rig"``: of each rig (a shot: the views ``c``, ``l``, ``r`` of a stereo rig, or
a multiview pair) one view, chosen at random, seeded per (tree, camera set, shot) as the seed trained; the
same view for every material. ``"all"`` (the default): every view. ``view`` (names such as ``["l", "r"]``)
keeps only those members of each rig, before ``one-per-rig`` draws among them (the paper: l or r, no centre).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from orchardgen.errors import InputError
from orchardgen.scene.shots import name_key

VIEW_MODES = ("all", "one-per-rig")
_SELECTOR = re.compile(r"^([A-Za-z0-9_-]+)(?:\[\s*(\d*)\s*(?:(:)\s*(\d*)\s*)?\])?$")


@dataclass(frozen=True)
class SetSelector:
    """A camera set and, when ``ranged``, the camera positions ``start`` ≤ p < ``stop`` (None: open end)."""

    name: str
    start: int | None = None
    stop: int | None = None
    ranged: bool = False

    def __str__(self) -> str:
        if not self.ranged:
            return self.name
        a = "" if self.start is None else str(self.start)
        b = "" if self.stop is None else str(self.stop)
        return f"{self.name}[{a}:{b}]"

    def positions(self, n_positions: int) -> range:
        """The selected positions of a set with ``n_positions`` (all of them when not ranged)."""
        if not self.ranged:
            return range(n_positions)
        start = 0 if self.start is None else self.start
        stop = n_positions if self.stop is None else self.stop
        if start >= n_positions or stop > n_positions:
            raise InputError(f"camera set {str(self)!r}: {self.name} has positions 0-{n_positions - 1}")
        return range(start, stop)


def parse_camera_set(text, where: str = "camera_set") -> SetSelector:
    """One selector: ``name``, ``name[a:b]``, ``name[a:]``, ``name[:b]`` or ``name[i]``."""
    if not isinstance(text, str):
        raise InputError(f"{where}: a camera set must be a string, got {text!r}")
    m = _SELECTOR.match(text.strip())
    if not m:
        raise InputError(f"{where}: {text!r} is not a camera set or a set with a position range"
                         " (e.g. cam, cam[0:4], box_cam[4:], cam[7])")
    name, a, colon, b = m.groups()
    if a is None and colon is None:
        return SetSelector(name)
    if colon is None:  # name[i]
        if a == "":
            raise InputError(f"{where}: {text!r}: empty position (e.g. {name}[0:4] or {name}[3])")
        return SetSelector(name, int(a), int(a) + 1, True)
    start = int(a) if a else None
    stop = int(b) if b else None
    if start is not None and stop is not None and start >= stop:
        raise InputError(f"{where}: {text!r} selects no position (start {start} >= stop {stop})")
    return SetSelector(name, start, stop, True)


def parse_camera_sets(value, where: str = "camera_set") -> list[SetSelector] | None:
    """None, a selector or a list (tuple, set) of selectors → a list of :class:`SetSelector` (None: every set)."""
    if value is None:
        return None
    if isinstance(value, (str, SetSelector)):
        value = [value]
    out = [v if isinstance(v, SetSelector) else parse_camera_set(v, where) for v in value]
    return out or None


def shots_for(camera_set: str, selectors: list[SetSelector], info: dict | None) -> list[int] | None:
    """The shots of ``camera_set`` that ``selectors`` select (None: all of them). ``info``: the set's record
    in ``dataset.json`` (``{"positions": [...], "views": [...]}`` per shot), needed for a range."""
    mine = [s for s in selectors if s.name == camera_set]
    if not mine or any(not s.ranged for s in mine):
        return None
    if not info or "positions" not in info:
        raise InputError(f"camera set {str(mine[0])!r}: this dataset records no camera positions (planned by an"
                         " older orchardgen); select whole camera sets, or plan and build it again")
    positions = _counts(info, "positions", camera_set, lo=0)
    n = max(positions) + 1 if positions else 0
    wanted: set[int] = set()
    for s in mine:
        wanted.update(s.positions(n))
    return [shot for shot, p in enumerate(positions) if p in wanted]


def _counts(info: dict, key: str, camera_set: str, lo: int) -> list[int]:
    """``dataset.json`` ``camera_sets.<set>.<key>``: a list of integers >= lo (a one-line error otherwise)."""
    v = info.get(key) if isinstance(info, dict) else None
    if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) and x >= lo for x in v):
        raise InputError(f"dataset.json: camera_sets.{camera_set}.{key}: must be a list of integers >= {lo}")
    return v


def rig_view(seed: int, tree_id: str, camera_set: str, shot: int, views: list[str]) -> str:
    """``views = "one-per-rig"``: the view of a rig (``views``: its views in file order) used, seeded per
    (tree, camera set, shot)."""
    rng = np.random.default_rng(np.random.SeedSequence(
        seed, spawn_key=(name_key("one-per-rig"), name_key(tree_id), name_key(camera_set), int(shot))))
    return views[int(rng.integers(len(views)))]


def partial(entry: dict) -> bool:
    """Whether an entry of :meth:`Dataset.select <orchardgen.dataset.reader.Dataset.select>` keeps only some
    rows of its shard (camera positions, one view per rig, named views)."""
    return entry.get("shots") is not None or entry.get("views", "all") != "all" or bool(entry.get("view_names"))


def row_mask(entry: dict, shots: np.ndarray, views: np.ndarray) -> np.ndarray | None:
    """Which rows of a shard (its ``shot`` and ``view`` columns, in file order) an entry of
    :meth:`Dataset.select <orchardgen.dataset.reader.Dataset.select>` keeps (None: every row)."""
    keep = None
    if entry.get("shots") is not None:
        keep = np.isin(shots, np.asarray(entry["shots"], dtype=np.int64))
    if entry.get("view_names"):
        named = np.isin(views.astype(str), list(entry["view_names"]))
        keep = named if keep is None else keep & named
    if entry.get("views", "all") == "one-per-rig":
        keep = np.ones(len(shots), bool) if keep is None else keep
        chosen = np.zeros(len(shots), bool)
        by_shot: dict[int, list[int]] = {}
        for i in np.flatnonzero(keep):
            by_shot.setdefault(int(shots[i]), []).append(int(i))
        for shot, rows in by_shot.items():
            names = [str(views[i]) for i in rows]
            pick = rig_view(int(entry.get("view_seed", 0)), entry["tree_id"], entry["camera_set"], shot, names)
            chosen[rows[names.index(pick)]] = True
        keep = chosen
    return keep


def rows_kept(entry: dict, info: dict | None) -> int | None:
    """How many rows an entry keeps, from the dataset's camera-set record (None: unknown without reading)."""
    one = entry.get("views", "all") == "one-per-rig"
    named = entry.get("view_names")
    if entry.get("shots") is None and not one and not named:
        return int(entry["rows"])
    if not info or "views" not in info or (named and "view_names" not in info):
        return None
    if named:  # the members of each shot that are named (a rig without them keeps no row)
        per_shot = [sum(v in named for v in names) for names in _names(info, entry["camera_set"])]
    else:
        per_shot = _counts(info, "views", entry["camera_set"], lo=1)
    if entry.get("shots") is not None and any(s >= len(per_shot) for s in entry["shots"]):
        raise InputError(f"dataset.json: camera_sets.{entry['camera_set']}: positions and views differ in length")
    shots = range(len(per_shot)) if entry.get("shots") is None else entry["shots"]
    return sum(min(1, per_shot[s]) if one else per_shot[s] for s in shots)


def _names(info: dict, camera_set: str) -> list[list[str]]:
    """``dataset.json`` ``camera_sets.<set>.view_names``: each shot's view names (a one-line error otherwise)."""
    v = info.get("view_names")
    if not isinstance(v, list) or not all(isinstance(x, list) and all(isinstance(n, str) for n in x) for x in v):
        raise InputError(f"dataset.json: camera_sets.{camera_set}.view_names: must be a list of lists of view names")
    return v


# ---------------------------------------------------------------------- seeded tree splits


def split_seed(trees, seed: int, n_trees: int | None = None, val_fraction: float = 0.2
               ) -> tuple[list[str], list[str]]:
    """(train trees, validation trees) drawn from ``trees`` with seed ``seed``: ``n_trees`` of them (None:
    all) in a seeded random order, the first ``round(n_trees · val_fraction)`` (at least one, and at least one
    left to train on) for validation. Disjoint, sorted, the same for the same arguments everywhere."""
    pool = sorted(set(trees))
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"--split-seed: must be a non-negative integer, got {seed!r}")
    n = len(pool) if n_trees is None else int(n_trees)
    if n < 2:
        raise InputError(f"--split-trees: a train/validation split needs at least 2 trees, got {n}")
    if n > len(pool):
        raise InputError(f"--split-trees: {n} trees asked for, the dataset has {len(pool)}")
    if not (0.0 < float(val_fraction) < 1.0):
        raise InputError(f"--val-fraction: must be between 0 and 1 (exclusive), got {val_fraction!r}")
    n_val = min(n - 1, max(1, int(np.floor(n * float(val_fraction) + 0.5))))
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(name_key("split-seed"),)))
    drawn = [pool[i] for i in rng.permutation(len(pool))[:n]]
    return sorted(drawn[n_val:]), sorted(drawn[:n_val])


_draw = split_seed  # resolve_splits has a keyword of the same name


@dataclass
class Splits:
    """What :func:`resolve_splits` gives: per split, its trees and the shard entries to read; ``record``
    goes into every output made from them (how the trees were split)."""

    trees: dict[str, list[str]]
    entries: dict[str, list[dict]]
    record: dict = field(default_factory=dict)


def resolve_splits(ds, *, split_seed: int | None = None, split_trees: int | None = None,
                   val_fraction: float | None = None, splits=("train", "val"), camera_set=None, material=None,
                   views: str = "all", view_seed: int = 0, view=None) -> Splits:
    """The trees and shard entries of each split, re-split by seed or the manifest's own.

    With ``split_seed`` (a non-negative integer): :func:`split_seed` over every tree of the dataset
    (``split_trees`` of them, ``val_fraction`` for validation, default 0.2), giving the splits ``train`` and
    ``val`` (``splits`` must be among them). Without it: the manifest's splits (``split_trees`` and
    ``val_fraction`` are then refused). ``camera_set``, ``material``, ``views``, ``view_seed`` and ``view`` are
    passed to :meth:`Dataset.select <orchardgen.dataset.reader.Dataset.select>`. ``record``: ``{"split_seed",
    "split_trees", "val_fraction", "trees": {split: [...]}}`` (the seed's draw, or the manifest's split)."""
    seed = split_seed
    splits = (splits,) if isinstance(splits, str) else tuple(splits)
    if seed is None:
        if split_trees is not None:
            raise InputError("--split-trees: only with --split-seed")
        if val_fraction is not None:
            raise InputError("--val-fraction: only with --split-seed")
        trees = {s: sorted(ds.splits.get(ds.split_name(s), [])) for s in splits}
        entries = {s: ds.select(split=s, camera_set=camera_set, material=material, views=views,
                                view_seed=view_seed, view=view) for s in splits}
        record = {"split_seed": None, "split_trees": None, "val_fraction": None, "trees": trees}
        return Splits(trees, entries, record)
    unknown = [s for s in splits if s not in ("train", "val", "validation")]
    if unknown:
        raise InputError(f"--split: with --split-seed the splits are train and val, not {unknown[0]!r}"
                         " ('validation' is accepted for 'val')")
    frac = 0.2 if val_fraction is None else val_fraction
    train, val = _draw(ds.trees, seed, split_trees, frac)
    drawn = {"train": train, "val": val, "validation": val}
    trees = {s: drawn[s] for s in splits}
    entries = {s: ds.select(tree=trees[s], camera_set=camera_set, material=material, views=views,
                            view_seed=view_seed, view=view) for s in splits}
    record = {"split_seed": int(seed), "split_trees": len(train) + len(val), "val_fraction": float(frac),
              "trees": {"train": train, "val": val}}
    return Splits(trees, entries, record)


# ------------------------------------------------------------------------ shards of a split

def rows_of(entries) -> list[int]:
    """Each shard entry's rows: the weights of a pass over those shards (:meth:`orchardgen.parallel.Workers.map`)."""
    return [int(e.get("rows") or 0) for e in entries]


def entries_for(data_dir, splits=None):
    from orchardgen.dataset import manifest

    man = manifest.load(data_dir)
    return [e for e in man["shards"] if splits is None or e["split"] in splits]


def split_entries(data_dir, splits, split_draw: dict | None = None, camera_set=None) -> tuple[dict, dict]:
    """``({split: shard entries}, record)`` of ``splits``: the manifest's split, or the trees re-drawn at read
    time when ``split_draw`` holds a ``split_seed`` (with ``split_trees``, ``val_fraction``;
    :func:`orchardgen.dataset.select.resolve_splits`, ``camera_set`` position ranges too), and the frames its
    selection keeps (``camera_sets``, ``materials``, ``views``: :class:`orchardgen.splits.SplitDraw`). Each entry
    is a copy labelled with the split it was selected for (``selected_as``, what
    :func:`orchardgen.depth.pairs.pairs_of` gives its frames); ``record`` (the draw) goes into the output."""
    from orchardgen import dataset

    d = {k: v for k, v in (split_draw or {}).items() if v is not None}
    sets, materials, names = (list(d.pop(k, None) or []) for k in ("camera_sets", "materials", "views"))
    if sets and camera_set:
        raise InputError(f"camera sets chosen twice: {list(camera_set)} and the selection's {sets}")
    res = resolve_splits(dataset.open(data_dir), splits=tuple(dict.fromkeys(splits)), camera_set=camera_set or
                         sets or None, material=materials or None, view=names or None, **d)
    if selects(split_draw):
        res.record["selection"] = {"camera_sets": sets, "materials": materials, "views": names}
    return {s: [{**e, "selected_as": s} for e in res.entries[s]] for s in res.entries}, res.record


def selects(split_draw: dict | None) -> bool:
    """Whether ``split_draw`` keeps only some frames (camera sets, materials or views)."""
    return any((split_draw or {}).get(k) for k in ("camera_sets", "materials", "views"))


def seeded(split_draw: dict | None) -> bool:
    """Whether ``split_draw`` re-draws the trees (a ``split_seed``)."""
    return bool(split_draw) and split_draw.get("split_seed") is not None



# ------------------------------------------------------------------------ what the learners take

#: The one kind of frame the learners' warping and losses assume: planar z from a pinhole camera.
LEARNER_FRAMES = ("planar", "pinhole")
LENS_COLUMNS = ("frame_id", "camera_model", "depth_kind")


def require_pinhole_planar(frames, who: str) -> None:
    """Refuse (one line naming ``who`` and the frame) any frame that is not planar depth from a pinhole
    camera: every learner (the refiners, self-supervised depth) warps with K and planar z, so a fisheye or
    range frame would be mis-used, not learnt from. ``frames``: dicts with ``frame_id``, ``camera_model`` and
    ``depth_kind`` (absent: pinhole, planar, as shards of schema 1 are)."""
    for f in frames:
        kind, model = f.get("depth_kind") or "planar", f.get("camera_model") or "pinhole"
        if (kind, model) != LEARNER_FRAMES:
            raise InputError(f"{who}: frame {f['frame_id']} holds {kind} depth from a {model} camera; the learners"
                             " (refiners, self-supervised depth) take planar pinhole frames (rectify fisheye sets"
                             " first: orchardgen dataset rectify)")


def require_learnable(ds, entries, who: str) -> None:
    """:func:`require_pinhole_planar` over every frame of the shards ``entries`` (their lens columns only)."""
    for e in entries:
        require_pinhole_planar(ds.rows(e, columns=list(LENS_COLUMNS)), who)
