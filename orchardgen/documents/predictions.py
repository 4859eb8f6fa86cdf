"""A prediction set's manifest (``DATA/predictions/<name>/predictions.json``, :mod:`orchardgen.depth.predictions`).

Written by :meth:`orchardgen.depth.predictions.Writer.finish`, read by
:class:`orchardgen.depth.predictions.PredictionSet` through :meth:`PredictionManifest.read`. The optional
parts are the reports of the command that made the set (a calibration's invalid pixels, a refiner's scores,
a sensor's settings, ...).
"""

from __future__ import annotations

import dataclasses

from orchardgen import ids
from orchardgen.document import Document
from orchardgen.documents.parts import one_of
from orchardgen.errors import InputError

KINDS = ("metric", "relative", "disparity")


@dataclasses.dataclass
class SetFile(Document):
    task_id: str
    path: str
    rows: int

    def validate(self, where: str) -> None:
        tid = ids.check("task", self.task_id, f"{where}.task_id")
        if self.path != f"{tid}.parquet":
            raise InputError(f"{where}.path: must be {tid + '.parquet'!r}, got {self.path!r}")
        if self.rows < 0:
            raise InputError(f"{where}.rows: must be a non-negative integer, got {self.rows!r}")


@dataclasses.dataclass
class PredictionManifest(Document):
    SCHEMA = "orchardgen.predictions/2"
    OPTIONAL = ("calibration", "seconds_per_frame", "predictor_calls", "refine_score", "sensor", "pose_error")

    name: str
    kind: str
    source: dict
    resize_rule: str
    frames: int
    files: list[SetFile]
    missing: list[str]
    extra: list[str]
    generation: str
    calibration: dict | None = None  # predictions calibrate: pixels without a positive calibrated depth
    seconds_per_frame: float | None = None  # predict, tile
    predictor_calls: int | None = None  # predict, tile
    refine_score: dict | None = None  # refine predict: each split's RMSE
    sensor: dict | None = None  # predictions sensor: the simulated sensor
    pose_error: dict | None = None  # selfsup predict with predicted poses

    def validate(self, where: str) -> None:
        one_of(self.kind, KINDS, f"{where}: kind")
        if self.frames < 0:
            raise InputError(f"{where}: frames: must be a non-negative integer, got {self.frames!r}")
        seen = set()
        for i, f in enumerate(self.files):
            if f.task_id in seen:
                raise InputError(f"{where}: files[{i}].task_id: {f.task_id!r} comes twice")
            seen.add(f.task_id)
