"""``best.json``: the best preprocessing of a ``calibrate sweep`` and its Table-2 numbers.

Written by :func:`orchardgen.calib.run.sweep`; read through :meth:`SweepBest.read` by ``calibrate fit --best``,
``calibrate anchors --best`` and the study's calibration table.
"""

from __future__ import annotations

import dataclasses

from orchardgen.document import Document
from orchardgen.documents.parts import SPACES, check_erosion, check_nonnegative, check_winsor, mask_names, one_of


@dataclasses.dataclass
class SweepRow(Document):
    """One configuration of the grid, fitted on train and scored on validation frames."""

    winsor_lo: float
    winsor_hi: float
    erosion: int
    min_gt_std: float
    space: str
    alpha: float
    beta: float
    fit_pixels: int
    fit_pixels_left_out: int
    fit_frames: int
    val_rmse_per_image: float
    val_rmse_pooled: float
    val_pixels: int
    val_invalid_pixels: int
    val_invalid_fraction: float

    def validate(self, where: str) -> None:
        one_of(self.space, SPACES, f"{where}.space")
        check_winsor(self.winsor_lo, self.winsor_hi, f"{where}.winsor_lo, winsor_hi")
        check_erosion(self.erosion, f"{where}.erosion")
        check_nonnegative(self.min_gt_std, f"{where}.min_gt_std")


@dataclasses.dataclass
class SweepBest(Document):
    SCHEMA = "orchardgen.sweep-best/1"

    pred: str
    kind: str
    mask: str
    configurations: int
    depth_kind: str
    floor_m: float
    selected_by: str
    averaging: str
    frames_with_prediction: int
    frames_missing_prediction: int
    train_frames: int
    val_frames: int
    uncalibrated_val_rmse_per_image: float | None
    uncalibrated_val_rmse_pooled: float | None
    uncalibrated_val_invalid_pixels: int
    uncalibrated_val_invalid_fraction: float
    calibrated_val_rmse_per_image: float | None
    calibrated_val_rmse_pooled: float | None
    best_preprocessing_val_rmse_per_image: float
    best_preprocessing_val_rmse_pooled: float
    best: SweepRow
    split_draw: dict | None
    provenance: dict

    def validate(self, where: str) -> None:
        one_of(self.mask, mask_names(), f"{where}: mask")

    @property
    def winsor(self) -> str:
        """The best winsorisation as the options write it (``LO,HI``)."""
        return f"{self.best.winsor_lo:g},{self.best.winsor_hi:g}"

