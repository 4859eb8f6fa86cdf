"""An ``predictions eval`` report (``eval_<split>_<mask>.json``): a metric prediction set scored against ground truth.

Written by :func:`orchardgen.calib.run.evaluate_to` (the ``predictions eval`` command); read through :meth:`EvalReport.read`
(the study's tables).
"""

from __future__ import annotations

import dataclasses

from orchardgen.document import Document
from orchardgen.documents.parts import mask_names, one_of


@dataclasses.dataclass
class Metrics(Document):
    """:data:`orchardgen.depth.metrics.NAMES` (None: undefined, e.g. R² of a constant ground truth)."""

    abs_rel: float | None
    sq_rel: float | None
    rmse: float | None
    rmse_log: float | None
    log10: float | None
    silog: float | None
    silog100: float | None
    delta1: float | None
    delta2: float | None
    delta3: float | None
    r2: float | None


@dataclasses.dataclass
class ImageMetrics(Metrics):
    """One frame's metrics."""

    frame_id: str
    pixels: int
    invalid_pixels: int


@dataclasses.dataclass
class EvalReport(Document):
    SCHEMA = "orchardgen.eval/1"
    OPTIONAL = ("shared", "against", "sensor", "pruning", "plots")

    pred: str
    mask: str
    split: str
    range_m: list[float]
    depth_kind: str
    frames_with_prediction: int
    frames_missing_prediction: int
    pooled: Metrics
    per_image: Metrics
    median_scaled: dict
    pixels: int
    frames: int
    invalid_pixels: int
    invalid_fraction: float
    floor_m: float
    fitted_line: dict
    images: list[ImageMetrics]
    cut_point_depth_error: dict | None
    frames_without_parts: int
    split_draw: dict | None
    provenance: dict
    shared: dict | None = None  # with --against: the frames both sets have
    against: dict | None = None  # with --against: the second set's metrics
    sensor: dict | None = None  # a sensor's set: coverage and RMSE over measured pixels
    pruning: dict | None = None  # with --by: per part class or diameter bin
    plots: list[str] | None = None  # with --plots: the files written beside it

    def validate(self, where: str) -> None:
        one_of(self.mask, mask_names(), f"{where}: mask")

    def cut_point(self, key: str):
        """A key of the cut-point report (None: no pruning ground truth, or no cut point visible)."""
        return None if not self.cut_point_depth_error else self.cut_point_depth_error.get(key)
