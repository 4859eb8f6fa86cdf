"""View groups for multi-view refinement, from the shards.

For every frame of a stereo rig (a group of two views, l and r), a group is: the target view, its stereo
partner, then the views of the ``pairs − 1`` other rigs whose centres are nearest to the target's rig
centre — all from the same shard, so a group never mixes trees, splits or camera sets. Each view carries
RGB (bilinear resize, ImageNet-normalised), the input depth from a named prediction set (bilinear; an
optional calibration α, β is applied), GT depth and masks (nearest neighbour only), K (scaled to the new
size) and cam2world; with ``full=True`` the target view also keeps its full-resolution GT and masks (for
scoring at full resolution).

Which groups a shard holds is decided from cheap columns (frame id, view, group id, pose) and the
prediction set's frame list, before any image is decoded (:func:`shard_plan`): a shard without a group is
never decoded, and :meth:`GroupPlan.stream` (the training order: a seeded shuffle buffer) resumes after the
groups a run already consumed without decoding the shards whose groups were all among them.
"""

from __future__ import annotations

import cv2
import numpy as np

from orchardgen.dataset.select import require_pinhole_planar
from orchardgen.frames import MASKS

MASK_NAMES = ("trunk", "tree", "spur", "box")
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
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
    v = {"rgb": ((rgb - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1), "depth_in": dep[None],
         "gt": gt, "masks": np.stack([np.isin(labels, MASKS[m]) for m in MASK_NAMES]), "K": K,
         "cam2world": f["cam2world"], "frame_id": f["frame_id"], "view": f["view"]}
    if full:
        v["gt_full"] = f["depth"]
        v["masks_full"] = np.stack([np.isin(f["labels"], MASKS[m]) for m in MASK_NAMES])
    return v


#: What a view needs of its frame (stored or decoded names).
VIEW_COLUMNS = ("frame_id", "view", "group_id", "rgb", "depth", "labels", "K", "cam2world")
#: What deciding a shard's groups needs (no image).
PLAN_COLUMNS = ("frame_id", "view", "group_id", "cam2world", "depth_kind", "camera_model")


def _orders(views: list[dict], pairs: int) -> list[list[int]]:
    """The groups of one shard's views (dicts with group_id, view, cam2world) as lists of view indices."""
    rigs: dict[str, list[int]] = {}
    for i, v in enumerate(views):
        rigs.setdefault(v["group_id"], []).append(i)
    stereo = {g: sorted(m, key=lambda k: views[k]["view"]) for g, m in rigs.items() if len(m) == 2}
    centres = {g: np.mean([views[k]["cam2world"][:3, 3] for k in m], axis=0) for g, m in stereo.items()}
    out = []
    for g, members in stereo.items():
        others = sorted((o for o in stereo if o != g), key=lambda o: np.linalg.norm(centres[o] - centres[g]))
        if len(others) < pairs - 1:
            continue
        for t in members:
            out.append([t] + [k for k in members if k != t] + [k for o in others[:pairs - 1] for k in stereo[o]])
    return out


def shard_plan(ds, ps, entry: dict, pairs: int) -> list[list[str]]:
    """The groups of one shard as lists of frame ids (target first), from cheap columns only."""
    have = set(ps.frame_ids(entry["task_id"]))
    if not have:
        return []
    metas = [f for f in ds.rows(entry, columns=PLAN_COLUMNS) if f["frame_id"] in have]
    require_pinhole_planar(metas, "refine")  # the refiners warp with K and planar z
    return [[metas[k]["frame_id"] for k in order] for order in _orders(metas, pairs)]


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


def _open(data_dir, pred_name: str):
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet

    return dataset.open(data_dir), PredictionSet(data_dir, pred_name)


def view_groups(data_dir, split: str, pred_name: str, pairs: int = 1, size=(224, 168), calib: dict | None = None,
                camera_set=None, tree=None, entries=None, full: bool = False):
    """Yield groups as dicts of stacked numpy arrays (views first), shard by shard in manifest order.
    ``entries``: these shards (manifest entries) instead of those of ``split``, ``camera_set`` and ``tree``;
    ``full``: the target view's full-resolution ``gt_full`` and ``masks_full`` too."""
    if pairs < 1:
        raise ValueError("pairs must be >= 1")
    ds, ps = _open(data_dir, pred_name)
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

    def __init__(self, data_dir, split: str, pred_name: str, pairs: int = 1, size=(224, 168),
                 calib: dict | None = None, full: bool = False, entries=None):
        """``entries``: these shards (selected manifest entries) instead of those of ``split``."""
        if pairs < 1:
            raise ValueError("pairs must be >= 1")
        self.ds, self.ps = _open(data_dir, pred_name)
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
