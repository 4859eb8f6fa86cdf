"""The ``calibrate anchors`` result (``anchor.json``): each box-anchor strategy's line and validation RMSE.

Written by :func:`orchardgen.calib.run.anchor`; read through :meth:`AnchorSweep.read` (the study's anchor table).
"""

from __future__ import annotations

import dataclasses

from orchardgen.document import Document
from orchardgen.documents.parts import FitSettings, one_of


@dataclasses.dataclass
class Strategy(Document):
    """One strategy: a line (``alpha``) or per-shot slopes (``alpha_per_shot``), scored on validation frames."""

    OPTIONAL = ("alpha", "alpha_per_shot")

    val_rmse_per_image: float | None
    val_rmse_pooled: float | None
    val_pixels: int
    val_invalid_pixels: int
    val_invalid_fraction: float
    beta: float
    val_cut_point_depth_error: dict | None
    alpha: float | None = None
    alpha_per_shot: dict[str, float] | None = None


@dataclasses.dataclass
class AnchorSweep(FitSettings):
    SCHEMA = "orchardgen.anchor/1"
    OPTIONAL = ("best_from",)

    selected_by: str
    box_depth: str
    lambdas: list[float]
    frames_with_prediction: int
    frames_missing_prediction: int
    strategies: dict[str, Strategy]
    best_lambda: float | None
    train: dict
    val_frames: int
    per_shot_fallbacks: int
    cut_points: dict
    split_draw: dict | None
    provenance: dict
    best_from: str | None = None  # the sweep's best.json it took its preprocessing from

    def validate(self, where: str) -> None:
        super().validate(where)
        one_of(self.box_depth, ("gt", "geometry"), f"{where}: box_depth")
