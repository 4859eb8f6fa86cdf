"""Parts shared by the calibration documents: the preprocessing, the fit settings, RMSE score blocks, checks of
choices."""

from __future__ import annotations

import dataclasses

from orchardgen.document import Document
from orchardgen.errors import InputError

SPACES = ("depth", "inverse")
#: Largest mask erosion radius (px): the disc kernel is (2r+1)² and a larger one erases any mask anyway.
MAX_EROSION = 255


def mask_names() -> tuple[str, ...]:
    from orchardgen.frames import MASKS

    return tuple(MASKS)


def one_of(v, choices, where: str) -> None:
    if v not in choices:
        raise InputError(f"{where}: must be one of {', '.join(choices)}, got {v!r}")


def check_winsor(lo: float, hi: float, where: str) -> None:
    if not (0 <= lo < hi <= 100):
        raise InputError(f"{where}: must be LO, HI with 0 <= LO < HI <= 100, got {lo:g}, {hi:g}")


def check_erosion(v: int, where: str) -> None:
    if not 0 <= v <= MAX_EROSION:
        raise InputError(f"{where}: must be an integer in 0..{MAX_EROSION}, got {v!r}")


def check_nonnegative(v: float, where: str) -> None:
    if v < 0:
        raise InputError(f"{where}: must be >= 0, got {v!r}")


@dataclasses.dataclass
class Preprocessing(Document):
    """The preprocessing of a fit (:class:`orchardgen.calib.data.Preprocess`)."""

    winsor: list[float]
    erosion: int
    min_gt_std: float

    def validate(self, where: str) -> None:
        if len(self.winsor) != 2:
            raise InputError(f"{where}.winsor: must be [lo, hi], got {self.winsor!r}")
        check_winsor(*self.winsor, f"{where}.winsor")
        check_erosion(self.erosion, f"{where}.erosion")
        check_nonnegative(self.min_gt_std, f"{where}.min_gt_std")


@dataclasses.dataclass
class Scores(Document):
    """Train and validation RMSE of one line (:meth:`orchardgen.depth.metrics.RMSE.report`)."""

    train_rmse_per_image: float | None
    train_rmse_pooled: float | None
    train_pixels: int
    train_frames: int
    train_invalid_pixels: int
    train_invalid_fraction: float
    val_rmse_per_image: float | None
    val_rmse_pooled: float | None
    val_pixels: int
    val_frames: int
    val_invalid_pixels: int
    val_invalid_fraction: float


@dataclasses.dataclass
class FitSettings(Document):
    """What a fit was made from and how it scores: the prediction set, space, mask, preprocessing, depth kind,
    floor and the averaging of its RMSEs (the first keys of a calib.json and of an anchor sweep)."""

    pred: str
    space: str
    mask: str
    config: Preprocessing
    depth_kind: str
    floor_m: float
    averaging: str

    def validate(self, where: str) -> None:
        one_of(self.space, SPACES, f"{where}: space")
        one_of(self.mask, mask_names(), f"{where}: mask")
