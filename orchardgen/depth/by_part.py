"""Depth error by tree part and by branch diameter, and the cut-point depth error (``eval --by part|diameter``).

From a metric prediction set and the frames' pruning ground truth (``part_ids``, ``radius``, ``parts``:
:mod:`orchardgen.trees.parts`), streamed over frames:

* **by part**: RMSE (per image then averaged, and pixel-pooled) over the pixels of each class (trunk, branch,
  spur: a pixel's part kind, which is its label);
* **by diameter**: the same over the tree pixels whose cylinder diameter (2 × ``radius``) falls in each bin of
  :data:`DIAMETER_BINS_MM` (``<5``, ``5-10``, ``10-20``, ``>20`` mm);
* **cut points**: over the visible cut points of spurs (``cut_visible``), the depth error at each cut point's
  pixel (its nearest pixel): ``error = prediction − GT depth`` there (RMSE, mean absolute, mean, median
  absolute, count), and the same against the cut point's own depth (``to_point``: planar z, or range for a
  range-depth frame), which also holds the spur's thickness in front of it.

Pixels scored are those with GT > 0 inside the depth range; a prediction ≤ 0 or non-finite is scored at the
floor and counted (:func:`orchardgen.depth.metrics.clamp_scored`). Frames without pruning ground truth
(shards before ``orchardgen.shard/3``) still count by part (from their labels) and are counted as
``frames_without_parts``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orchardgen.depth import metrics
from orchardgen.lsq import dot
from orchardgen.vocab import KIND_LABELS

#: Diameter bin edges in millimetres: < 5, 5–10, 10–20, > 20 mm.
DIAMETER_BINS_MM = (5.0, 10.0, 20.0)
#: GT depth range of the pixels scored (metres), as ``eval --range`` by default.
DEPTH_RANGE = (0.01, 20.0)
CLASSES = KIND_LABELS
BY = ("part", "diameter")
#: What the scorer reads of each frame.
COLUMNS = ("depth", "labels", "part_ids", "radius", "parts", "cam2world", "depth_kind")


def bin_names(edges=DIAMETER_BINS_MM) -> list[str]:
    def mm(x):
        return f"{x:g}"

    return [f"<{mm(edges[0])}"] + [f"{mm(a)}-{mm(b)}" for a, b in zip(edges[:-1], edges[1:])] + [f">{mm(edges[-1])}"]


class _Errors:
    """Signed errors of single points: RMSE, mean absolute, mean, median absolute, count."""

    def __init__(self):
        self.values: list[float] = []

    def add(self, e) -> None:
        self.values += [float(x) for x in np.atleast_1d(e)]

    def merge(self, o: "_Errors") -> "_Errors":
        self.values += o.values
        return self

    def to_dict(self) -> dict:
        e = np.asarray(self.values, dtype=np.float64)
        if e.size == 0:
            return {"count": 0, "rmse": None, "mean_abs": None, "mean": None, "median_abs": None}
        return {"count": int(e.size), "rmse": math.sqrt(dot(e, e) / e.size), "mean_abs": float(np.abs(e).mean()),
                "mean": float(e.mean()), "median_abs": float(np.median(np.abs(e)))}


def _rmse_dict(r: metrics.RMSE) -> dict:
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in r.to_dict().items()}


@dataclass
class CutSamples:
    """A frame's visible spur cut points that are scored: the flat pixel index of each (its nearest pixel),
    the GT depth there and the cut point's own depth (planar z, or range for a range-depth frame)."""

    index: np.ndarray  # int64 flat indices into the (H, W) maps
    gt: np.ndarray  # float64
    point: np.ndarray  # float64

    def values(self, depth: np.ndarray) -> np.ndarray:
        """A full (H, W) depth or prediction map at the cut points."""
        return depth.reshape(-1)[self.index]


def cut_samples(f, depth_range=DEPTH_RANGE) -> CutSamples | None:
    """The :class:`CutSamples` of a decoded frame (``depth``, ``parts``, ``cam2world``, ``depth_kind``; a
    :class:`orchardgen.depth.pairs.FramePair` too): the spurs' visible cut points whose pixel is inside the
    frame with a GT depth > 0 in ``depth_range``. None when the frame has no pruning ground truth (shards
    before ``orchardgen.shard/3``). Reads only the parts table and the GT at the cut pixels."""
    if isinstance(f, dict):
        parts, gt, pose, kind = f.get("parts"), f.get("depth"), f.get("cam2world"), f.get("depth_kind")
    else:
        parts, gt, pose, kind = f.parts, f.gt, f.cam2world, f.depth_kind
    if parts is None:
        return None
    lo, hi = float(depth_range[0]), float(depth_range[1])
    H, W = gt.shape
    c2w = None
    rng = (kind or "planar") == "range"
    idx, g, pt = [], [], []
    for p in parts:
        if p["kind"] != "spur" or not p["cut_visible"] or p["cut_point_px"] is None:
            continue
        u, v = (int(math.floor(x + 0.5)) for x in p["cut_point_px"])
        if not (0 <= u < W and 0 <= v < H) or not (lo <= gt[v, u] <= hi) or gt[v, u] <= 0:
            continue
        if c2w is None:
            c2w = np.asarray(pose, dtype=np.float64)
        pc = (np.asarray(p["cut_point_world"]) - c2w[:3, 3]) @ c2w[:3, :3]
        idx.append(v * W + u)
        g.append(float(gt[v, u]))
        pt.append(float(np.linalg.norm(pc)) if rng else float(pc[2]))
    return CutSamples(np.array(idx, dtype=np.int64), np.array(g, dtype=np.float64), np.array(pt, dtype=np.float64))


class CutErrors:
    """The cut-point depth error, streamed over frames and mergeable: the error at each visible spur cut
    point's pixel (``depth − GT`` there; an invalid depth scored at the floor) and the same against the cut
    point's own depth (``to_point``); frames without pruning ground truth are counted."""

    def __init__(self, floor: float = metrics.FLOOR_M):
        self.floor = floor
        self.at_pixel = _Errors()
        self.to_point = _Errors()
        self.frames = 0
        self.frames_without_parts = 0

    def add(self, samples: CutSamples | None, depth_at) -> "CutErrors":
        """One frame: its :func:`cut_samples` (None: no pruning ground truth) and the predicted or calibrated
        depth at them (an array of the samples' length, or a callable that gives it from the samples)."""
        self.frames += 1
        if samples is None:
            self.frames_without_parts += 1
            return self
        if samples.index.size:
            d, _ = metrics.clamp_scored(depth_at(samples) if callable(depth_at) else depth_at, self.floor)
            self.at_pixel.add(d - samples.gt)
            self.to_point.add(d - samples.point)
        return self

    def merge(self, o: "CutErrors") -> "CutErrors":
        self.at_pixel.merge(o.at_pixel)
        self.to_point.merge(o.to_point)
        self.frames += o.frames
        self.frames_without_parts += o.frames_without_parts
        return self

    @property
    def has_parts(self) -> bool:
        return self.frames > self.frames_without_parts

    def to_dict(self) -> dict:
        """``{count, rmse, mean_abs, mean, median_abs, to_point: {...}}`` (as ``eval --by``)."""
        return {**self.at_pixel.to_dict(), "to_point": self.to_point.to_dict()}

    def report(self) -> dict | None:
        """:meth:`to_dict`, or None when no frame has pruning ground truth (say so: not a zero count)."""
        return self.to_dict() if self.has_parts else None


def line(d: dict | None) -> str:
    """A cut-point report (:meth:`CutErrors.report`) in a few words."""
    if d is None:
        return "n/a (no pruning ground truth: shards before orchardgen.shard/3)"
    if not d["count"]:
        return "no visible spur cut point"
    return (f"rmse {d['rmse']:.4f} m, mean {d['mean']:+.4f} m, median |e| {d['median_abs']:.4f} m over {d['count']}"
            " visible spur cut points")


class ByPart:
    """Streamed accumulator of the by-part, by-diameter and cut-point errors; mergeable."""

    def __init__(self, depth_range=DEPTH_RANGE, floor: float = metrics.FLOOR_M, edges=DIAMETER_BINS_MM):
        self.lo, self.hi = float(depth_range[0]), float(depth_range[1])
        self.floor = floor
        self.edges = tuple(float(e) for e in edges)
        self.parts = {k: metrics.RMSE(floor) for k in CLASSES}
        self.diameter = {b: metrics.RMSE(floor) for b in bin_names(self.edges)}
        self.cuts = CutErrors(floor)
        self.frames = 0
        self.frames_without_parts = 0

    @property
    def cut(self) -> _Errors:
        return self.cuts.at_pixel

    @property
    def cut_to_point(self) -> _Errors:
        return self.cuts.to_point

    def add(self, f: dict, pred: np.ndarray) -> "ByPart":
        """One frame (decoded, with :data:`COLUMNS`) and its metric prediction (H, W)."""
        gt = f["depth"]
        ok = (gt > 0) & (gt >= self.lo) & (gt <= self.hi)
        labels = f["labels"]
        self.frames += 1
        for k, c in CLASSES.items():
            m = ok & (labels == c)
            if m.any():
                self.parts[k].add(pred[m], gt[m])
        if f.get("radius") is None or f.get("parts") is None:
            self.frames_without_parts += 1
            return self
        diam_mm = 2000.0 * f["radius"].astype(np.float64)
        tree = ok & (f["part_ids"] > 0)
        which = np.searchsorted(self.edges, diam_mm, side="right")
        for i, b in enumerate(self.diameter):
            m = tree & (which == i)
            if m.any():
                self.diameter[b].add(pred[m], gt[m])
        self.cuts.add(cut_samples(f, (self.lo, self.hi)), lambda s: s.values(pred))
        return self

    def merge(self, o: "ByPart") -> "ByPart":
        for k in self.parts:
            self.parts[k].merge(o.parts[k])
        for b in self.diameter:
            self.diameter[b].merge(o.diameter[b])
        self.cuts.merge(o.cuts)
        self.frames += o.frames
        self.frames_without_parts += o.frames_without_parts
        return self

    def to_dict(self, by=BY) -> dict:
        out: dict = {"frames": self.frames, "frames_without_parts": self.frames_without_parts,
                     "depth_range": [self.lo, self.hi]}
        if "part" in by:
            out["by_part"] = {k: _rmse_dict(v) for k, v in self.parts.items()}
        if "diameter" in by:
            out["by_diameter_mm"] = {b: _rmse_dict(v) for b, v in self.diameter.items()}
        out["cut_point_depth_error"] = self.cuts.to_dict()
        return out


def score(data_dir, pred_name: str, split: str | None = "val", by=BY, depth_range=DEPTH_RANGE,
          floor: float = metrics.FLOOR_M, depth_kind: str | None = None, entries=None) -> dict:
    """The by-part / by-diameter / cut-point document of a metric prediction set on a split (None: all);
    ``entries``: these shard entries instead of the split's (a split re-drawn at read time)."""
    from orchardgen import dataset
    from orchardgen.depth import join
    from orchardgen.depth.predictions import PredictionSet
    from orchardgen.errors import InputError

    bad = [b for b in by if b not in BY]
    if bad:
        raise InputError(f"--by: must be part or diameter, got {bad[0]!r}")
    ps = PredictionSet(data_dir, pred_name)
    if ps.kind != "metric":
        raise InputError(f"--pred: {pred_name} holds {ps.kind} predictions; calibrate them first")
    ds = dataset.open(data_dir)
    entries = ds.select(split=split) if entries is None else entries
    if split is not None and not entries:
        raise InputError(f"--split: no shards in split {split!r} of {data_dir}")
    cov = join.coverage(ps, entries)
    cov.warn()
    acc = ByPart(depth_range, floor)
    for f, pred in join.pairs(ds, ps, entries, columns=COLUMNS, depth_kind=depth_kind):
        acc.add(f, pred)
    return {"pred": pred_name, "split": split, **acc.to_dict(tuple(by)), **cov.to_dict()}


def table(doc: dict) -> str:
    """The document as a small text table (RMSE per image / pooled, metres)."""
    def fmt(x):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"

    lines = []
    for key, title in (("by_part", "part"), ("by_diameter_mm", "diameter mm")):
        if key in doc:
            lines.append(f"{title:14s} {'rmse/img':>10s} {'rmse pooled':>12s} {'pixels':>10s}")
            for k, v in doc[key].items():
                lines.append(f"{k:14s} {fmt(v['rmse_per_image']):>10s} {fmt(v['rmse_pooled']):>12s} {v['pixels']:>10d}")
    c = doc["cut_point_depth_error"]
    lines.append(f"cut points (visible spurs): {c['count']}, depth error at the pixel rmse {fmt(c['rmse'])} m,"
                 f" mean {fmt(c['mean'])} m, median |e| {fmt(c['median_abs'])} m;"
                 f" to the cut point rmse {fmt(c['to_point']['rmse'])} m")
    return "\n".join(lines) + "\n"
