"""Calibration frames (ground truth ⋈ predictions, through :mod:`orchardgen.depth.join`) and the per-frame
preprocessing of the study.

**Pixels.** A frame's *scored* pixels are the mask's pixels with GT depth > 0 (:func:`scored_pixels`):
every one of them is scored, a calibrated depth that is ≤ 0 or non-finite at the floor
(:func:`orchardgen.depth.metrics.clamp_scored`), counted as invalid. Its *fit* pixels
(:func:`valid_pixels`) are the (eroded) mask's pixels with GT > 0 and a finite prediction: a non-finite
prediction is left out of the fit, counted, and scored at the floor.

**Preprocessing** (all off by default, and applied to the *fit* only, never to scoring):

* **erosion** ``r`` px: the mask is eroded with a disc of radius r; pixels beyond the image border count
  as inside the mask, so the image border itself does not erode the mask;
* **winsorisation** ``(lo, hi)`` percent: the prediction is clipped to the lo-th and hi-th percentiles
  of the frame's valid (eroded) masked pixels;
* **minimum GT std** (metres): frames whose GT depth over those pixels varies less are left out of the fit.

Fit spaces: ``depth`` fits ``D_gt ≈ α·x + β`` with x the predicted depth (1/pred for disparity sets);
``inverse`` fits ``1/D_gt ≈ α·x + β`` with x = 1/pred (pred itself for disparity sets).

**Depth kinds.** The study compares planar depth of pinhole frames. Frames whose depth is a range (fisheye
cameras) or whose camera is not a pinhole are refused with a one-line error (:func:`check_depth_kinds`)
unless a ``depth_kind`` is given: ``planar`` converts range to planar z through the reader, ``range``
converts planar z to range; either way every frame of a fit or a metric then holds the same kind.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from orchardgen import frames
from orchardgen.depth import join
from orchardgen.errors import InputError
from orchardgen.vocab import MASKS

SPACES = ("depth", "inverse")
DEPTH_KINDS = ("planar", "range")


@dataclass(frozen=True)
class Preprocess:
    winsor: tuple[float, float] = (0.0, 100.0)
    erosion: int = 0
    min_gt_std: float = 0.0

    def to_dict(self) -> dict:
        return {"winsor": list(self.winsor), "erosion": self.erosion, "min_gt_std": self.min_gt_std}


@dataclass
class FramePair:
    frame_id: str
    tree_id: str
    split: str
    camera_set: str
    shot: int
    gt: np.ndarray  # (H, W) float32 depth of ``depth_kind``, 0 = none
    labels: np.ndarray  # (H, W) uint8
    pred: np.ndarray  # (H, W) float32, non-finite = none
    K: np.ndarray | None = None
    cam2world: np.ndarray | None = None
    box_to_world: np.ndarray | None = None
    box_size: tuple | None = None
    depth_kind: str = "planar"
    camera_model: str = "pinhole"
    camera_params: dict | None = None
    parts: list | None = None  # the pruning ground truth's parts table (``with_parts``; None: not read or none)

    @property
    def shot_key(self) -> str:
        return f"{self.camera_set}/{self.shot}"

    @property
    def lens(self):
        """The frame's own lens (:func:`orchardgen.camera.lens_from`), or None for a pinhole frame without
        camera parameters (its K is the lens)."""
        from orchardgen import camera

        if self.camera_params is None:
            if self.camera_model != "pinhole":
                raise InputError(f"frame {self.frame_id}: a {self.camera_model} camera without camera_params")
            return None
        return camera.lens_from(self.camera_model, self.camera_params)


_disc_cache: dict[int, np.ndarray] = {}


def disc(radius: int) -> np.ndarray:
    """The erosion's structuring element: OpenCV's elliptic disc of radius ``radius`` (cached)."""
    k = _disc_cache.get(radius)
    if k is None:
        k = _disc_cache[radius] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return k


def eroded(mask: np.ndarray, radius: int) -> np.ndarray:
    if radius <= 0:
        return mask
    m = mask.view(np.uint8) if mask.dtype == bool and mask.flags.c_contiguous else mask.astype(np.uint8)
    return cv2.erode(m, disc(radius), borderType=cv2.BORDER_CONSTANT, borderValue=1).view(bool)


_widths_cache: dict[int, np.ndarray] = {}


def _half_widths(radius: int) -> np.ndarray:
    """The half-width of each row (dy = -r..r) of :func:`disc`, whose rows are runs centred on the middle
    column (checked; cached)."""
    if radius not in _widths_cache:
        k = disc(radius).astype(bool)
        h = k.sum(axis=1) // 2
        c = k.shape[1] // 2
        for row, hw in zip(k, h):
            if not (row[c - hw:c + hw + 1].all() and row.sum() == 2 * hw + 1):
                raise AssertionError(f"the erosion disc of radius {radius} has a row that is not a centred run")
        _widths_cache[radius] = h
    return _widths_cache[radius]


def eroded_at(mask: np.ndarray, radii, idx: np.ndarray) -> list:
    """``[eroded(mask, r).ravel()[idx] for r in radii]`` (None for r ≤ 0), exactly, from one bit-packed copy
    of the mask: each row of the disc is a centred run of half-width h, so the erosion is the AND, over the
    disc's rows dy, of the mask eroded along its rows by h (h = 1, 2, …: one AND of two shifted copies each)
    and shifted by dy. Pixels beyond the border count as inside, as for :func:`eroded`. Several times faster
    than one OpenCV erosion per radius for the sweep's radii at 1080p."""
    H, W = mask.shape
    R = max([0, *radii])
    if R == 0 or idx.size == 0:
        return [None if r <= 0 else np.zeros(idx.size, bool) for r in radii]
    if R >= 64:  # a shift of a whole word or more: one OpenCV erosion per radius
        return [None if r <= 0 else eroded(np.ascontiguousarray(mask), r).ravel()[idx] for r in radii]
    words = -(-(W + 2 * R) // 64)
    m = mask.view(np.uint8) if mask.dtype == bool else (mask != 0).view(np.uint8)
    pad = cv2.copyMakeBorder(np.ascontiguousarray(m), R, R, R, words * 64 - W - R, cv2.BORDER_CONSTANT, value=1)
    M = np.packbits(pad, axis=1, bitorder="little").view("<u8")  # bit j of word k: padded column 64k + j
    edge = np.full((M.shape[0], 1), np.uint64(0xFFFFFFFFFFFFFFFF))
    after = np.concatenate([M[:, 1:], edge], axis=1)  # each word's right-hand neighbour
    before = np.concatenate([edge, M[:, :-1]], axis=1)
    widths = {r: _half_widths(r) for r in radii if r > 0}
    rows = [M]  # rows[h]: the mask eroded along its rows by half-width h
    for h in range(1, max(int(w.max()) for w in widths.values()) + 1):
        s, t = np.uint64(h), np.uint64(64 - h)  # pixel x holds the mask at x + h, then at x - h
        rows.append(rows[-1] & ((M >> s) | (after << t)) & ((M << s) | (before >> t)))
    # Each pixel is looked up as one byte of the little-endian words (byte 8k + j // 8 of a row holds padded
    # columns 64k + 8(j // 8) ... + 7): a gather of bytes, not of words.
    y = idx // W
    x = idx - y * W + R
    at = y * (words * 8) + (x >> 3)
    bit = (x & 7).astype(np.uint8)
    out = []
    for r in radii:
        if r <= 0:
            out.append(None)
            continue
        acc = None
        for dy, h in zip(range(-r, r + 1), widths[r]):
            part = rows[h][R + dy:R + dy + H]
            acc = part.copy() if acc is None else np.bitwise_and(acc, part, out=acc)
        v = np.take(acc.view(np.uint8).reshape(-1), at)
        np.right_shift(v, bit, out=v)
        out.append(np.bitwise_and(v, np.uint8(1), out=v).view(bool))
    return out


def label_mask(labels: np.ndarray, mask_name: str) -> np.ndarray:
    """:func:`orchardgen.frames.mask` (the same pixels), fast for uint8 labels: every named mask is a
    contiguous run of ids ``lo..hi``, so one wrapping uint8 comparison ``labels - lo <= hi - lo`` replaces
    ``np.isin`` (about 50x faster at 1080p)."""
    if mask_name not in MASKS:
        return frames.mask(labels, mask_name)  # its one-line error
    ids = sorted(MASKS[mask_name])
    lo, hi = ids[0], ids[-1]
    if labels.dtype != np.uint8 or ids != list(range(lo, hi + 1)):
        return frames.mask(labels, mask_name)
    return np.less_equal(labels - np.uint8(lo), np.uint8(hi - lo))


_scratch: dict = {}


def _label_mask_scratch(labels: np.ndarray, mask_name: str) -> np.ndarray:
    """:func:`label_mask` into a buffer of this module, reused from frame to frame (valid until the next
    call; fresh frame-sized arrays cost page faults every frame): one pass for a single id, two for a run."""
    ids = sorted(MASKS.get(mask_name, ()))
    if labels.dtype != np.uint8 or not ids or ids != list(range(ids[0], ids[-1] + 1)):
        return label_mask(labels, mask_name)
    key = labels.shape
    if _scratch.get("shape") != key:
        _scratch.clear()
        _scratch.update(shape=key, u8=np.empty(key, np.uint8), mask=np.empty(key, bool))
    out = _scratch["mask"]
    if ids[0] == ids[-1]:
        return np.equal(labels, np.uint8(ids[0]), out=out)
    tmp = _scratch["u8"]
    np.subtract(labels, np.uint8(ids[0]), out=tmp)
    return np.less_equal(tmp, np.uint8(ids[-1] - ids[0]), out=out)


def scored_pixels(f: FramePair, mask_name: str) -> np.ndarray:
    """The pixels a frame is scored on: the mask with GT > 0, whatever the prediction there."""
    return label_mask(f.labels, mask_name) & (f.gt > 0)


def scored_index(f: FramePair, mask_name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(flat indices, GT there)`` of :func:`scored_pixels`, row-major (the pixels and order boolean indexing
    gives: ``f.gt[m]`` is the GT returned, ``f.pred.reshape(-1)[idx]`` is ``f.pred[m]``), without a frame-sized
    GT comparison or boolean gather: the mask's pixels are listed once and their GT checked there."""
    idx = np.flatnonzero(_label_mask_scratch(f.labels, mask_name))
    g = f.gt.reshape(-1)[idx]
    pos = g > 0
    if not pos.all():
        idx, g = idx[pos], g[pos]
    return idx, g


def fit_region(f: FramePair, mask_name: str, erosion: int = 0) -> np.ndarray:
    """The (eroded) mask with GT > 0: where a fit looks (its non-finite predictions are left out, counted)."""
    return eroded(label_mask(f.labels, mask_name), erosion) & (f.gt > 0)


def valid_pixels(f: FramePair, mask_name: str, erosion: int = 0) -> np.ndarray:
    """The pixels a fit may use: the (eroded) mask with GT > 0 and a finite prediction."""
    return fit_region(f, mask_name, erosion) & np.isfinite(f.pred)


def to_space(pred: np.ndarray, gt: np.ndarray, space: str, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of the fit in ``space`` from native predictions and GT depth (float64; float64 inputs are not
    copied: x or y may be the input itself, never to be written to)."""
    p = pred.astype(np.float64, copy=False)
    g = gt.astype(np.float64, copy=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        if space == "depth":
            x = 1.0 / p if kind == "disparity" else p
            return x, g
        x = p if kind == "disparity" else 1.0 / p
        return x, 1.0 / g


def calibrated_depth(pred: np.ndarray, alpha: float, beta: float, space: str, kind: str) -> np.ndarray:
    """Metric depth from native predictions and a fit; NaN where the fit gives no positive depth (scored at
    the floor and counted as invalid by :class:`orchardgen.depth.metrics.RMSE`)."""
    x, _ = to_space(pred, np.ones_like(pred), space, kind)
    v = alpha * x + beta
    with np.errstate(divide="ignore", invalid="ignore"):
        d = v if space == "depth" else 1.0 / v
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def _order_stats(x: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """The ks-th smallest values of x (ks sorted, unique, in range): one partition at the largest k of the
    lower half and the smallest of the upper half, then one of each outer part at its own ks (a partition
    at every k at once rescans most of the array for each: about 3x slower for the winsorisation's tails)."""
    n = x.size
    lower, upper = ks[ks < n // 2], ks[ks >= n // 2]
    split = [int(k) for k in (lower[-1:].tolist() + upper[:1].tolist())]
    part = np.partition(x, split)
    if lower.size > 1:
        part[:lower[-1]].partition(lower[:-1])
    if upper.size > 1:
        part[upper[0] + 1:].partition(upper[1:] - (upper[0] + 1))
    return part[ks]


def percentiles(x: np.ndarray, qs) -> np.ndarray:
    """``np.percentile(x, qs)`` (the linear method) of a finite float64 array, bit for bit (its virtual
    indices and its two-sided interpolation), from :func:`_order_stats`. A float32 array gives the
    percentiles of its float64 values (its order statistics are found in float32: the same values, half the
    memory to move)."""
    n = x.size
    q = np.true_divide(np.asarray(qs, dtype=np.float64), 100)
    virtual = (n - 1) * q
    prev = np.floor(virtual)
    nxt = prev + 1
    above, below = virtual >= n - 1, virtual < 0
    prev[above] = nxt[above] = -1
    prev[below] = nxt[below] = 0
    prev_i, next_i = prev.astype(np.intp) % n, nxt.astype(np.intp) % n
    ks = np.unique(np.concatenate([prev_i, next_i]))
    values = _order_stats(x, ks).astype(np.float64)
    a, b = values[np.searchsorted(ks, prev_i)], values[np.searchsorted(ks, next_i)]
    t = virtual - prev
    diff = b - a
    out = a + diff * t
    np.subtract(b, diff * (1 - t), out=out, where=t >= 0.5)
    return out


def winsorize(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    if lo <= 0 and hi >= 100 or x.size == 0:
        return x
    a, b = percentiles(x, [lo, hi])
    return np.clip(x, a, b)


PAIR_COLUMNS = ("tree_id", "split", "camera_set", "shot", "depth", "labels", "depth_kind", "camera_model")
#: What the reader's depth conversion needs (planar → range: K; range → planar: the lens).
CONVERT_COLUMNS = ("K", "camera_params")
GEOMETRY_COLUMNS = ("K", "cam2world", "box_to_world", "box_present", "meta", "camera_params")
#: What the cut-point error needs (:func:`orchardgen.depth.by_part.cut_samples`): the parts table and the pose.
PARTS_COLUMNS = ("parts", "cam2world")


def _not_planar(stage: str, fid: str, kind: str, model: str, mixed: bool = False) -> InputError:
    return InputError(
        f"{stage}: frame {fid} holds {kind} depth from a {model} camera, and {stage} compares planar pinhole"
        f" depth{' (this data mixes planar and range depth)' if mixed else ''}: pass --depth-kind planar"
        " (range converted to planar z) or --depth-kind range (planar z converted to range)")


def check_depth_kinds(data_dir, pred_set, entries, depth_kind: str | None, stage: str) -> dict:
    """Refuse range or non-pinhole frames (those with a prediction in ``pred_set``) unless ``depth_kind``
    says how to treat them; returns what was found: ``{"depth_kind", "camera_models", "frames_converted"}``.
    Reads two string columns of each shard, nothing else."""
    from orchardgen import dataset

    if depth_kind not in (None, *DEPTH_KINDS):
        raise InputError(f"--depth-kind: must be planar or range, got {depth_kind!r}")
    ds = dataset.open(data_dir)
    models, kinds, first_other, converted = set(), set(), None, 0
    for e in entries:
        have = set(pred_set.frame_ids(e["task_id"]))
        if not have:
            continue
        for row in ds.rows(e, columns=["frame_id", "depth_kind", "camera_model"], decode=False):
            if row["frame_id"] not in have:
                continue
            kind, model = row.get("depth_kind") or "planar", row.get("camera_model") or "pinhole"
            models.add(model)
            kinds.add(kind)
            if (kind, model) != ("planar", "pinhole") and first_other is None:
                first_other = (row["frame_id"], kind, model)
            if depth_kind is not None and kind != depth_kind:
                converted += 1
    if depth_kind is None and first_other is not None:
        raise _not_planar(stage, *first_other, mixed=len(kinds) > 1)
    source = (getattr(pred_set, "manifest", None) or {}).get("source")
    model_info = source.get("model") if isinstance(source, dict) else None  # a refiner's source names its run
    if isinstance(model_info, dict) and model_info.get("depth_kind") == "frame" and depth_kind is not None \
            and converted:
        # The maps are in each frame's own depth kind (a camera-aware model): converting only the ground
        # truth would score range predictions against planar z.
        raise InputError(f"{stage}: --pred {pred_set.name} holds each frame's own depth kind"
                         f" ({', '.join(sorted(kinds))}), so --depth-kind {depth_kind} would compare it with converted"
                         " ground truth: pass the frames' own kind (--depth-kind range for fisheye frames) and select"
                         " camera sets of one kind")
    return {"depth_kind": depth_kind or "planar", "camera_models": sorted(models), "frames_converted": converted}


def iter_pairs(data_dir, pred_set, entries, with_geometry: bool = False, depth_kind: str | None = None,
               stage: str = "calibrate", with_parts: bool = False) -> Iterator[FramePair]:
    """Frames of the given shard entries that have a prediction, in shard order (the one GT ⋈ prediction
    join, :func:`orchardgen.depth.join.pairs`). Frames without one are counted by
    :func:`orchardgen.depth.join.coverage` and reported, never silently dropped. ``depth_kind``: convert
    every frame's depth to it (None: every frame must hold planar pinhole depth, else a one-line error).
    ``with_parts``: also the parts table and pose (``parts``, ``cam2world``: the cut-point error; ``parts``
    stays None in shards without pruning ground truth)."""
    cols = PAIR_COLUMNS + (GEOMETRY_COLUMNS if with_geometry else ()) + (CONVERT_COLUMNS if depth_kind else ()) \
        + (PARTS_COLUMNS if with_parts else ())
    for row, p in join.pairs(data_dir, pred_set, entries, tuple(dict.fromkeys(cols)), depth_kind=depth_kind):
        kind, model = row.get("depth_kind", "planar"), row.get("camera_model", "pinhole")
        if depth_kind is None and (kind, model) != ("planar", "pinhole"):
            raise _not_planar(stage, row["frame_id"], kind, model)
        fp = FramePair(frame_id=row["frame_id"], tree_id=row["tree_id"], split=row["split"],
                       camera_set=row["camera_set"], shot=int(row["shot"]), gt=row["depth"],
                       labels=row["labels"], pred=p, depth_kind=kind, camera_model=model,
                       camera_params=row.get("camera_params"))
        if with_geometry:
            fp.K, fp.cam2world, fp.box_to_world = row["K"], row["cam2world"], row["box_to_world"]
            fp.box_size = tuple(row["meta"].get("box_size") or ()) or None
        if with_parts:
            fp.parts, fp.cam2world = row.get("parts"), row.get("cam2world")
        yield fp
