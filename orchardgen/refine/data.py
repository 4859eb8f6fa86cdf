"""View groups for multi-view refinement, from the shards.

For every view ``l`` or ``r`` of a stereo rig (the frames sharing a group id: views ``l`` and ``r``, with or
without a centre view ``c``, or any two views), a group is: the target view, its stereo partner, then the
``l``/``r`` views of ``pairs − 1`` other rigs of the **same shot height** (the seed's "same shot" across the
set's positions: an arc's other poses at that height), drawn without replacement with probability ∝ 1 /
(distance between the rig centres), seeded by the target frame (:func:`_orders`) — all from the same shard,
so a group never mixes trees, splits or camera sets. A centre view ``c`` is never in a group. A rig's height
is the rank of its shot among the shots of its camera position (``dataset.json`` ``camera_sets``: an arc's
six heights are ranks 0-5 at every pose); a dataset that records no positions puts all its rigs at one height.

Each view carries RGB (bilinear resize, ImageNet-normalised), the input depth from a named prediction set
(bilinear; an optional calibration α, β is applied), GT depth and masks (nearest neighbour only), K (scaled to
the new size) and cam2world; with ``full=True`` the target view also keeps its full-resolution GT and masks
(for scoring at full resolution). The input depth must be metres: a relative or disparity set is refused
unless a calibration fit on that kind converts it (:func:`check_input_kind`).

Which groups a shard holds is decided from cheap columns (frame id, shot, view, group id, pose) and the
prediction set's frame list, before any image is decoded (:func:`shard_plan`): a shard without a group is
never decoded, and :meth:`GroupPlan.stream` (the training order: a seeded shuffle buffer) resumes after the
groups a run already consumed without decoding the shards whose groups were all among them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from orchardgen.dataset.select import require_pinhole_planar
from orchardgen.errors import InputError
from orchardgen.scene.shots import name_key
from orchardgen.vocab import IMAGENET_MEAN, IMAGENET_STD, MASKS, SAMPLE_MASKS

MASK_NAMES = SAMPLE_MASKS
_MEAN = np.array(IMAGENET_MEAN, np.float32)
_STD = np.array(IMAGENET_STD, np.float32)
SHUFFLE_BUFFER = 16
"""Groups held by the training shuffle buffer."""


def _prepare(f: dict, pred: np.ndarray, size: tuple[int, int], calib, full: bool = False):
    from orchardgen.calib.data import calibrated_depth

    W, H = size
    h, w = f["depth"].shape
    rgb = cv2.resize(f["rgb"], (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    gt = cv2.resize(f["depth"], (W, H), interpolation=cv2.INTER_NEAREST)
    labels = cv2.resize(f["labels"], (W, H), interpolation=cv2.INTER_NEAREST)
    p = pred.astype(np.float32)
    if calib is not None:
        p = calibrated_depth(p, calib["alpha"], calib["beta"], calib["space"], calib.get("kind", "metric"))
    p = np.nan_to_num(p, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
    dep = cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR)
    K = f["K"].copy()
    K[0] *= W / w
    K[1] *= H / h
    K[0, 2] = (f["K"][0, 2] + 0.5) * W / w - 0.5
    K[1, 2] = (f["K"][1, 2] + 0.5) * H / h - 0.5
    v = {"rgb": ((rgb - _MEAN) / _STD).transpose(2, 0, 1), "depth_in": dep[None],
         "gt": gt, "masks": np.stack([np.isin(labels, MASKS[m]) for m in MASK_NAMES]), "K": K,
         "cam2world": f["cam2world"], "frame_id": f["frame_id"], "view": f["view"]}
    if full:
        v["gt_full"] = f["depth"]
        v["masks_full"] = np.stack([np.isin(f["labels"], MASKS[m]) for m in MASK_NAMES])
    return v


#: What a view needs of its frame (stored or decoded names).
VIEW_COLUMNS = ("frame_id", "view", "group_id", "rgb", "depth", "labels", "K", "cam2world")
#: What deciding a shard's groups needs (no image).
PLAN_COLUMNS = ("frame_id", "shot", "view", "group_id", "cam2world", "depth_kind", "camera_model")


def shot_levels(info: dict | None) -> dict[int, int] | None:
    """Each shot's height level within its camera set: the rank of the shot among the shots of its camera
    position (``info``: the set's ``dataset.json`` record, ``{"positions": [...], ...}``), or None when the
    dataset records no positions."""
    positions = info.get("positions") if isinstance(info, dict) else None
    if not isinstance(positions, list):
        return None
    seen: dict[int, int] = {}
    levels = {}
    for shot, p in enumerate(positions):
        levels[shot] = seen.get(p, 0)
        seen[p] = levels[shot] + 1
    return levels


def _pair(views: list[dict], members: list[int]) -> list[int] | None:
    """The stereo pair of a rig (view indices, l before r), or None when the rig has none (a group id that
    spans several shots, such as a sequence's, is not a rig)."""
    names = [views[k]["view"] for k in members]
    if names.count("l") == 1 and names.count("r") == 1 and len(members) <= 3:
        return [members[names.index("l")], members[names.index("r")]]
    if len(members) == 2:
        return sorted(members, key=lambda k: views[k]["view"])
    return None


def _orders(views: list[dict], pairs: int, levels: dict[int, int] | None = None, seed: int = 0) -> list[list[int]]:
    """The groups of one shard's views (dicts with frame_id, group_id, view, cam2world and, with ``levels``,
    shot) as lists of view indices: per target (l or r of a rig) the target, its partner, then the pairs of
    ``pairs − 1`` other rigs at the target rig's height level (``levels``: shot → level, see
    :func:`shot_levels`; None: one level), drawn with probability ∝ 1 / centre distance, seeded by
    (``seed``, target frame id, ``pairs``). A target without enough rigs at its height gives no group."""
    rigs: dict[str, list[int]] = {}
    for i, v in enumerate(views):
        rigs.setdefault(v["group_id"], []).append(i)
    stereo = {g: p for g, m in rigs.items() for p in [_pair(views, m)] if p is not None}
    centres = {g: np.mean([views[k]["cam2world"][:3, 3] for k in p], axis=0) for g, p in stereo.items()}

    def level(g):
        return 0 if levels is None else levels.get(int(views[stereo[g][0]]["shot"]), -1)

    out = []
    for g, members in stereo.items():
        others = [o for o in stereo if o != g and level(o) == level(g)]
        if len(others) < pairs - 1:
            continue
        dist = np.array([np.linalg.norm(centres[o] - centres[g]) for o in others])
        weights = 1.0 / np.maximum(dist, 1e-6)
        for t in members:
            chosen: list[int] = []
            if pairs > 1:
                rng = np.random.default_rng(np.random.SeedSequence(
                    seed, spawn_key=(name_key("refine-groups"), name_key(views[t]["frame_id"]), pairs)))
                drawn = rng.choice(len(others), size=pairs - 1, replace=False, p=weights / weights.sum())
                chosen = sorted(drawn.tolist(), key=lambda j: (dist[j], j))  # nearest first
            out.append([t] + [k for k in members if k != t] + [k for j in chosen for k in stereo[others[j]]])
    return out


def check_input_kind(ps, calib: dict | None) -> None:
    """The refiners take depth in metres: a ``relative`` or ``disparity`` prediction set only with a
    calibration fit on that kind (which converts it), and a calibration only on the kind it was fit on."""
    kind = ps.kind
    fit = None if calib is None else calib.get("kind", "metric")
    if fit is None and kind != "metric":
        raise InputError(f"--pred: {ps.name}: holds {kind} depth, not metres; the refiners take metric depth: give"
                         f" --calib with a calibration fit on it, or a calibrated set (orchardgen predictions calibrate)")
    if fit is not None and fit != kind:
        raise InputError(f"--calib: fit on {fit} predictions, but --pred {ps.name} holds {kind} depth")


def shard_plan(ds, ps, entry: dict, pairs: int, seed: int = 0) -> list[list[str]]:
    """The groups of one shard as lists of frame ids (target first), from cheap columns only."""
    have = set(ps.frame_ids(entry["task_id"]))
    if not have:
        return []
    metas = [f for f in ds.rows(entry, columns=PLAN_COLUMNS) if f["frame_id"] in have]
    require_pinhole_planar(metas, "refine")  # the refiners warp with K and planar z
    infos = (getattr(ds, "manifest", None) or {}).get("camera_sets") or {}
    levels = shot_levels(infos.get(entry.get("camera_set")))
    return [[metas[k]["frame_id"] for k in order] for order in _orders(metas, pairs, levels, seed)]


def _build(ds, ps, entry: dict, plan: list[list[str]], size, calib, full: bool) -> list[dict]:
    """Decode one shard's views that ``plan`` uses and stack them into its groups, in plan order."""
    from orchardgen.depth import join

    used = {fid for group in plan for fid in group}
    views = {}
    for f, p in join.pairs(ds, ps, [entry], VIEW_COLUMNS):  # frames with a prediction, in shard order
        if f["frame_id"] in used:
            views[f["frame_id"]] = _prepare(f, p, size, calib, full)  # small: the shard's views stay in memory
    groups = []
    for order in plan:
        chosen = [views[fid] for fid in order]
        group = {key: np.stack([c[key] for c in chosen]) for key in ("rgb", "depth_in", "gt", "masks", "K", "cam2world")}
        group.update(frame_ids=list(order), tree_id=entry["tree_id"], split=entry["split"],
                     camera_set=entry["camera_set"])
        if full:
            group.update(gt_full=chosen[0]["gt_full"], masks_full=chosen[0]["masks_full"])
        groups.append(group)
    return groups


@dataclass(frozen=True)
class RefineInput:
    """What a refiner reads, opened once: the dataset and the input prediction set (its depth kind checked
    against the calibration that converts it). A training run opens it once and hands it to every pass."""

    ds: object  # orchardgen.dataset.reader.Dataset
    ps: object  # orchardgen.depth.predictions.PredictionSet
    calib: dict | None = None


def open_input(data_dir, pred_name: str, calib: dict | None = None) -> RefineInput:
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(data_dir, pred_name)
    check_input_kind(ps, calib)
    return RefineInput(dataset.open(data_dir), ps, calib)


def _open(data, pred_name: str, calib: dict | None):
    """``data``: a :class:`RefineInput` already opened (for this set and calibration), or a dataset folder to
    open one from."""
    if isinstance(data, RefineInput):
        if data.ps.name != pred_name or data.calib is not calib:
            raise ValueError(f"the opened refiner input holds {data.ps.name!r}, not {pred_name!r}")
        return data.ds, data.ps
    src = open_input(data, pred_name, calib)
    return src.ds, src.ps


def view_groups(data, split: str, pred_name: str, pairs: int = 1, size=(224, 168), calib: dict | None = None,
                camera_set=None, tree=None, entries=None, full: bool = False):
    """Yield groups as dicts of stacked numpy arrays (views first), shard by shard in manifest order.
    ``entries``: these shards (manifest entries) instead of those of ``split``, ``camera_set`` and ``tree``;
    ``full``: the target view's full-resolution ``gt_full`` and ``masks_full`` too."""
    if pairs < 1:
        raise ValueError("pairs must be >= 1")
    ds, ps = _open(data, pred_name, calib)
    if entries is None:
        entries = ds.select(split=split, camera_set=camera_set, tree=tree)
    for entry in entries:
        plan = shard_plan(ds, ps, entry, pairs)
        if plan:
            yield from _build(ds, ps, entry, plan, size, calib, full)


def shuffle_order(n: int, rng: np.random.Generator, buffer: int = SHUFFLE_BUFFER) -> list[int]:
    """The order in which a shuffle buffer of ``buffer`` items, fed items 0..n−1 and drawing from ``rng``,
    gives them out (the same draws as feeding the items themselves)."""
    buf: list[int] = []
    out = []
    for i in range(n):
        buf.append(i)
        if len(buf) >= buffer:
            out.append(buf.pop(int(rng.integers(len(buf)))))
    while buf:
        out.append(buf.pop(int(rng.integers(len(buf)))))
    return out


class GroupPlan:
    """The groups of a split, decided without decoding an image; :meth:`stream` gives them in a seeded
    training order, resuming after any number of consumed groups."""

    def __init__(self, data, split: str, pred_name: str, pairs: int = 1, size=(224, 168),
                 calib: dict | None = None, full: bool = False, entries=None):
        """``data``: a :class:`RefineInput` or a dataset folder; ``entries``: these shards (selected manifest
        entries) instead of those of ``split``."""
        if pairs < 1:
            raise ValueError("pairs must be >= 1")
        self.ds, self.ps = _open(data, pred_name, calib)
        self.size, self.calib, self.full = size, calib, full
        entries = self.ds.select(split=split) if entries is None else entries
        self.shards = [(e, p) for e in entries for p in [shard_plan(self.ds, self.ps, e, pairs)] if p]
        self.decoded = 0  # shards decoded by stream(), for tests

    def __len__(self) -> int:
        return sum(len(p) for _, p in self.shards)

    def stream(self, rng: np.random.Generator, skip: int = 0):
        """The groups through the shuffle buffer, the first ``skip`` of that order left out: a shard is
        decoded only when a group still to come is in it, and a group is dropped once given out."""
        where = [(s, k) for s, (_, p) in enumerate(self.shards) for k in range(len(p))]
        rest = shuffle_order(len(where), rng)[skip:]
        wanted: dict[int, set[int]] = {}
        for i in rest:
            s, k = where[i]
            wanted.setdefault(s, set()).add(k)
        start = [0]
        for _, p in self.shards:
            start.append(start[-1] + len(p))
        ready: dict[int, dict] = {}
        pending = sorted(wanted)  # shards still to decode, in order
        for i in rest:
            while i not in ready:
                s = pending.pop(0)
                entry, plan = self.shards[s]
                keep = sorted(wanted[s])
                groups = _build(self.ds, self.ps, entry, [plan[k] for k in keep], self.size, self.calib, self.full)
                self.decoded += 1
                ready.update((start[s] + k, g) for k, g in zip(keep, groups))
            yield ready.pop(i)
