"""The per-frame preprocessing of the study's calibration, on the frame pairs of :mod:`orchardgen.depth.pairs`.

**Pixels.** A frame's *scored* pixels are the mask's pixels with GT depth > 0
(:func:`orchardgen.depth.pairs.scored_pixels`): every one of them is scored, a calibrated depth that is ≤ 0 or
non-finite at the floor (:func:`orchardgen.depth.metrics.clamp_scored`), counted as invalid. Its *fit* pixels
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
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from orchardgen.depth.pairs import FramePair, label_mask

SPACES = ("depth", "inverse")


@dataclass(frozen=True)
class Preprocess:
    winsor: tuple[float, float] = (0.0, 100.0)
    erosion: int = 0
    min_gt_std: float = 0.0

    def to_dict(self) -> dict:
        return {"winsor": list(self.winsor), "erosion": self.erosion, "min_gt_std": self.min_gt_std}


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


