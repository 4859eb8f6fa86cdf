"""``calib.json``: the calibration ``calibrate fit`` writes; ``predictions calibrate`` and the refiners' ``--calib`` read it.

Written by :func:`orchardgen.calib.run.fit` (the ``calibrate fit`` command), read only through
:meth:`Calibration.read`: its schema, every key, the types and the ranges (space, kind, mask, finite α and β,
the preprocessing) are checked, so a renamed or missing key is a one-line error naming the file and the key.
"""

from __future__ import annotations

import dataclasses

from orchardgen.document import Document
from orchardgen.documents.parts import FitSettings, Scores, one_of


@dataclasses.dataclass
class LineFit(Scores):
    """One line D_gt ≈ α·D_pred + β (global or of one shot) with its train and validation scores."""

    alpha: float
    beta: float
    n: float


@dataclasses.dataclass
class PerShot(Scores):
    note: str
    shots: dict[str, LineFit]


@dataclasses.dataclass
class FitFrames(Document):
    with_prediction: int
    missing_prediction: int
    fit_frames: int
    left_out_min_gt_std: int
    without_valid_pixels: int
    depth_converted: int


@dataclasses.dataclass
class Calibration(FitSettings):
    SCHEMA = "orchardgen.calib/2"
    OPTIONAL = ("uncalibrated",)

    orchardgen_version: str
    kind: str
    splits: dict[str, str]
    split_draw: dict | None
    frames: FitFrames
    fit_pixels: dict
    global_: LineFit = dataclasses.field(metadata={"key": "global"})
    per_shot: PerShot
    per_tree: dict
    cut_point_depth_error: dict
    provenance: dict
    uncalibrated: dict | None = None  # the uncalibrated scores of a metric set

    def validate(self, where: str) -> None:
        from orchardgen.documents.predictions import KINDS

        super().validate(where)
        one_of(self.kind, KINDS, f"{where}: kind")

    def line(self, granularity: str = "global", shot: str | None = None) -> tuple[float, float]:
        """α, β of the global fit, or of ``shot``'s fit (the global one where the shot has none)."""
        if granularity == "per_shot" and shot in self.per_shot.shots:
            f = self.per_shot.shots[shot]
            return f.alpha, f.beta
        return self.global_.alpha, self.global_.beta

    def refiner_input(self) -> dict:
        """What a refiner applies to its input depth: the global line, its space and the set's kind."""
        return {"alpha": self.global_.alpha, "beta": self.global_.beta, "space": self.space, "kind": self.kind}

