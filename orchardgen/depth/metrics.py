"""Depth metrics, streamed: pixel-pooled sums and per-image means, mergeable across frames and shards.

For valid pixels (mask, GT > 0, finite positive prediction, optional depth range) with ``g`` = GT and
``p`` = prediction in metres:

* ``abs_rel`` mean |p−g|/g, ``sq_rel`` mean (p−g)²/g, ``rmse`` √mean (p−g)², ``rmse_log`` √mean (ln p − ln g)²,
  ``log10`` mean |log10 p − log10 g|;
* ``silog`` √(mean d² − 0.5·(mean d)²) with d = ln g − ln p (λ = 0.5, the training loss), and ``silog100``
  100·√(mean d² − (mean d)²) (λ = 1, ×100, the KITTI benchmark's variant);
* ``delta1..3``: share of pixels with max(p/g, g/p) < 1.25, 1.25², 1.25³;
* ``r2``: 1 − Σ(g−p)² / Σ(g−ḡ)².

``pooled`` computes them over all pixels at once; ``per_image`` is the mean of each image's value (the
paper's headline, as in the seed's code). ``median_scaled`` is a diagnostic: each image's prediction multiplied
by median(g)/median(p) first.

**Invalid pixels are scored, never dropped.** A depth being scored that is ≤ 0 or non-finite (a calibrated
α·x + β ≤ 0, a metric prediction, a refined map) is clamped to a floor (:data:`FLOOR_M`, 1 mm by default) by
:func:`clamp_scored`, scored there and counted: every report carries ``invalid_pixels`` and
``invalid_fraction``. :class:`RMSE` is the small mergeable accumulator that calibration, anchors, training
validation and refiners score with; :class:`MetricAccumulator` holds every metric for ``predictions eval``.
"""

from __future__ import annotations

import math

import numpy as np

from orchardgen.errors import InputError
from orchardgen.lsq import Accumulator, dot

NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog", "silog100", "delta1", "delta2", "delta3", "r2")
_SUMS = ("n", "abs_rel", "sq_rel", "sq", "sq_log", "log10", "d", "d2", "delta1", "delta2", "delta3")


FLOOR_M = 1e-3


def check_floor(floor: float) -> float:
    """``--floor`` (metres, the depth an invalid prediction is scored at) as a float, or a one-line error."""
    if not (isinstance(floor, (int, float)) and math.isfinite(floor) and floor > 0):
        raise InputError(f"--floor: must be a positive number of metres, got {floor!r}")
    return float(floor)


def clamp_scored(depth: np.ndarray, floor: float = FLOOR_M) -> tuple[np.ndarray, int]:
    """The depth as scored (float64): values ≤ 0 or non-finite replaced by ``floor``; and how many were."""
    if not (math.isfinite(floor) and floor > 0):
        raise ValueError(f"floor must be a positive number of metres, got {floor!r}")
    d = np.asarray(depth, dtype=np.float64)
    bad = ~(np.isfinite(d) & (d > 0))
    n = int(np.count_nonzero(bad))
    return (np.where(bad, floor, d) if n else d), n


class RMSE:
    """Streamed RMSE in metres over frames: pixel-pooled and per image (then averaged), with the count of
    invalid pixels scored at the floor. Mergeable in any order."""

    __slots__ = ("sse", "n", "invalid", "image_rmse_sum", "images", "floor")

    def __init__(self, floor: float = FLOOR_M):
        self.sse, self.n, self.invalid, self.image_rmse_sum, self.images = 0.0, 0, 0, 0.0, 0
        self.floor = floor

    def add(self, depth: np.ndarray, gt: np.ndarray) -> "RMSE":
        """One frame's scored pixels (the caller selects them: mask, GT > 0, range)."""
        if gt.size == 0:
            return self
        d, bad = clamp_scored(depth, self.floor)
        r = d - gt.astype(np.float64)
        e = dot(r, r)
        self.sse += e
        self.n += int(r.size)
        self.invalid += bad
        self.image_rmse_sum += math.sqrt(e / r.size)
        self.images += 1
        return self

    def add_sums(self, sse: float, n: int, invalid: int = 0) -> "RMSE":
        """One frame given by its squared-error sum (for vectorised scorers)."""
        if n > 0:
            self.sse += sse
            self.n += int(n)
            self.invalid += int(invalid)
            self.image_rmse_sum += math.sqrt(max(sse, 0.0) / n)
            self.images += 1
        return self

    def merge(self, o: "RMSE") -> "RMSE":
        self.sse += o.sse
        self.n += o.n
        self.invalid += o.invalid
        self.image_rmse_sum += o.image_rmse_sum
        self.images += o.images
        return self

    @property
    def pooled(self) -> float:
        return math.sqrt(self.sse / self.n) if self.n else float("nan")

    @property
    def per_image(self) -> float:
        return self.image_rmse_sum / self.images if self.images else float("nan")

    @property
    def invalid_fraction(self) -> float:
        return self.invalid / self.n if self.n else 0.0

    def to_dict(self) -> dict:
        return {"rmse_per_image": self.per_image, "rmse_pooled": self.pooled, "pixels": self.n,
                "frames": self.images, "invalid_pixels": self.invalid, "invalid_fraction": self.invalid_fraction}

    def report(self, prefix: str) -> dict:
        """:meth:`to_dict` with every key prefixed (``val`` → ``val_rmse_per_image``, ``val_rmse_pooled``,
        ``val_pixels``, ``val_frames``, ``val_invalid_pixels``, ``val_invalid_fraction``)."""
        return {f"{prefix}_{k}": v for k, v in self.to_dict().items()}

    @staticmethod
    def empty_report(prefix: str) -> dict:
        """:meth:`report` of nothing scored (RMSEs None, counts 0)."""
        return {f"{prefix}_rmse_per_image": None, f"{prefix}_rmse_pooled": None, f"{prefix}_pixels": 0,
                f"{prefix}_frames": 0, f"{prefix}_invalid_pixels": 0, f"{prefix}_invalid_fraction": 0.0}


def pixel_sums(pred: np.ndarray, gt: np.ndarray) -> dict:
    p = pred.astype(np.float64)
    g = gt.astype(np.float64)
    diff = p - g
    lp, lg = np.log(p), np.log(g)
    d = lg - lp
    ratio = np.maximum(p / g, g / p)
    return {
        "n": float(p.size), "abs_rel": float(np.sum(np.abs(diff) / g)), "sq_rel": float(np.sum(diff * diff / g)),
        "sq": dot(diff, diff), "sq_log": dot(d, d), "log10": float(np.sum(np.abs(d)) / math.log(10)),
        "d": float(d.sum()), "d2": dot(d, d), "delta1": float(np.count_nonzero(ratio < 1.25)),
        "delta2": float(np.count_nonzero(ratio < 1.25 ** 2)), "delta3": float(np.count_nonzero(ratio < 1.25 ** 3)),
    }


def from_sums(s: dict, gt_stats: Accumulator) -> dict:
    n = s["n"]
    if n <= 0:
        return {k: float("nan") for k in NAMES}
    md, md2 = s["d"] / n, s["d2"] / n
    sst = gt_stats.cyy
    return {
        "abs_rel": s["abs_rel"] / n, "sq_rel": s["sq_rel"] / n, "rmse": math.sqrt(s["sq"] / n),
        "rmse_log": math.sqrt(s["sq_log"] / n), "log10": s["log10"] / n,
        "silog": math.sqrt(max(md2 - 0.5 * md * md, 0.0)), "silog100": 100 * math.sqrt(max(md2 - md * md, 0.0)),
        "delta1": s["delta1"] / n, "delta2": s["delta2"] / n, "delta3": s["delta3"] / n,
        "r2": 1.0 - s["sq"] / sst if sst > 0 else float("nan"),
    }


def image_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    return from_sums(pixel_sums(pred, gt), Accumulator.of(gt, gt))


class MetricAccumulator:
    """Feed (pred, gt) pixel arrays frame by frame; merge; read pooled, per-image and median-scaled."""

    def __init__(self, floor: float = FLOOR_M):
        self.floor = floor
        self.sums = {k: 0.0 for k in _SUMS}
        self.gt = Accumulator()
        self.fit = Accumulator()  # gt against pred, for the fitted line in plots
        self.images: list[dict] = []
        self.scaled_sums = {k: 0.0 for k in _SUMS}
        self.scaled_gt = Accumulator()
        self.invalid = 0

    def add_frame(self, pred: np.ndarray, gt: np.ndarray, frame_id: str = "") -> None:
        """One frame's scored pixels; predictions ≤ 0 or non-finite are clamped to the floor and counted."""
        if pred.size == 0:
            return
        pred, bad = clamp_scored(pred, self.floor)
        self.invalid += bad
        s = pixel_sums(pred, gt)
        for k in _SUMS:
            self.sums[k] += s[k]
        g = Accumulator.of(gt, gt)
        self.gt.merge(g)
        self.fit.merge(Accumulator.of(pred, gt))
        m = from_sums(s, g)
        m["frame_id"], m["pixels"], m["invalid_pixels"] = frame_id, int(pred.size), bad
        self.images.append(m)
        scale = float(np.median(gt) / np.median(pred))
        ss = pixel_sums(pred * scale, gt)
        for k in _SUMS:
            self.scaled_sums[k] += ss[k]
        self.scaled_gt.merge(g)

    def merge(self, other: "MetricAccumulator") -> "MetricAccumulator":
        for k in _SUMS:
            self.sums[k] += other.sums[k]
            self.scaled_sums[k] += other.scaled_sums[k]
        self.gt.merge(other.gt)
        self.fit.merge(other.fit)
        self.scaled_gt.merge(other.scaled_gt)
        self.images += other.images
        self.invalid += other.invalid
        return self

    def result(self) -> dict:
        per_image = {k: float(np.mean([m[k] for m in self.images])) if self.images else float("nan") for k in NAMES}
        return {"pooled": from_sums(self.sums, self.gt), "per_image": per_image,
                "median_scaled": {"pooled": from_sums(self.scaled_sums, self.scaled_gt)},
                "pixels": int(self.sums["n"]), "frames": len(self.images), "invalid_pixels": self.invalid,
                "invalid_fraction": self.invalid / self.sums["n"] if self.sums["n"] else 0.0, "floor_m": self.floor}
