"""Holes are part of what a sensor is: coverage and the RMSE over measured pixels, beside ``predictions eval``'s figures.

``predictions eval`` scores every masked GT pixel, a hole (NaN) at the floor like any invalid depth; for a sensor's set
(a prediction set whose manifest has a ``sensor`` block, :mod:`orchardgen.sensors.run`) it adds
:func:`score`'s block:

* ``coverage``: the share of the scored pixels (mask, GT > 0, within the depth range) with a measurement
  (finite and > 0), and ``coverage_by_class`` for trunk, branch and spur pixels whatever the mask (thin spurs
  drop out first);
* ``measured``: RMSE per image then averaged, and pooled, over the measured pixels only (frames with none are
  counted in ``frames_without_measurement``), to read beside the all-pixel figures.

Same frames as the metrics: the GT ⋈ prediction join, restricted to ``only`` (``eval --against``).
"""

from __future__ import annotations

import numpy as np

from orchardgen import frames
from orchardgen.dataset.select import rows_of
from orchardgen.depth import metrics
from orchardgen.depth import pairs as dpairs
from orchardgen.parallel import Workers
from orchardgen.vocab import TREE_KINDS

CLASSES = TREE_KINDS


def is_sensor_set(pred_set) -> bool:
    return isinstance(pred_set.manifest.get("sensor"), dict)


def _pass(args):
    from orchardgen.depth.predictions import PredictionSet

    data_dir, name, entry, mask, lo, hi, floor, depth_kind, only = args
    ps = PredictionSet(data_dir, name)
    rm = metrics.RMSE(floor)
    counts = {"pixels": 0, "measured": 0, "frames_without_measurement": 0,
              **{c: [0, 0] for c in CLASSES}}
    for f in dpairs.iter_pairs(data_dir, ps, [entry], depth_kind=depth_kind, stage="eval"):
        if only is not None and f.frame_id not in only:
            continue
        scored = (f.gt > 0) & (f.gt >= lo) & (f.gt <= hi)
        ok = np.isfinite(f.pred) & (f.pred > 0)
        for c in CLASSES:
            m = frames.mask(f.labels, c) & scored
            counts[c][0] += int(np.count_nonzero(m))
            counts[c][1] += int(np.count_nonzero(m & ok))
        m = frames.mask(f.labels, mask) & scored
        if not m.any():
            continue
        got = m & ok
        counts["pixels"] += int(np.count_nonzero(m))
        counts["measured"] += int(np.count_nonzero(got))
        if not got.any():
            counts["frames_without_measurement"] += 1
            continue
        rm.add(f.pred[got].astype(np.float64), f.gt[got].astype(np.float64))
    return rm, counts


def score(data_dir, pred_set, entries, mask: str, lo: float, hi: float, floor: float, depth_kind=None,
          only: dict | None = None, pool: Workers | None = None) -> dict:
    """The sensor block of ``predictions eval`` (see the module docstring); ``only``: task id → frame ids to score;
    ``pool``: the caller's worker processes (None: this process)."""
    parts = (pool or Workers(1)).map(_pass, [(str(data_dir), pred_set.name, e, mask, lo, hi, floor, depth_kind,
                                              None if only is None else only.get(e["task_id"], set()))
                                             for e in entries], rows_of(entries))
    rm = metrics.RMSE(floor)
    tot = {"pixels": 0, "measured": 0, "frames_without_measurement": 0, **{c: [0, 0] for c in CLASSES}}
    for r, c in parts:
        rm.merge(r)
        for k, v in c.items():
            if isinstance(v, list):
                tot[k] = [tot[k][0] + v[0], tot[k][1] + v[1]]
            else:
                tot[k] += v
    sensor = pred_set.manifest["sensor"]
    n, got = tot["pixels"], tot["measured"]
    return {
        "sensor": sensor.get("name"), "type": sensor.get("type"), "mask": mask,
        "coverage": got / n if n else 0.0, "pixels": n, "measured_pixels": got, "holes": n - got,
        "measured": rm.to_dict(), "frames_without_measurement": tot["frames_without_measurement"],
        "coverage_by_class": {c: {"pixels": tot[c][0], "measured": tot[c][1],
                                  "coverage": tot[c][1] / tot[c][0] if tot[c][0] else None} for c in CLASSES},
        "note": "coverage: share of the scored pixels (mask, GT > 0, in range) with a measurement; measured: RMSE"
                " over those pixels only; the all-pixel metrics score holes at the floor",
    }


def line(block: dict, all_pixels: dict, floor_m: float) -> str:
    """One table line: coverage, RMSE over measured pixels beside the all-pixel RMSE, coverage by class."""
    m = block["measured"]

    def mm(v):
        return "n/a" if v is None or v != v else f"{v:.4f} m"

    by = ", ".join(f"{c} {100 * v['coverage']:.1f} %" for c, v in block["coverage_by_class"].items()
                   if v["coverage"] is not None)
    return (f"sensor {block['sensor']}: coverage {100 * block['coverage']:.1f} % of {block['mask']} pixels"
            f" ({block['measured_pixels']} of {block['pixels']}); RMSE over measured pixels {mm(m['rmse_per_image'])}"
            f" per image (pooled {mm(m['rmse_pooled'])}), over all pixels with holes at the {1000 * floor_m:g} mm floor"
            f" {mm(all_pixels['per_image']['rmse'])} (pooled {mm(all_pixels['pooled']['rmse'])})"
            + (f"; coverage by class: {by}" if by else ""))
