"""Refiner configuration (``orchardgen.refine/1`` TOML, flat); see ``configs/refine_default.toml``.

The defaults, bounds and choices of every setting live here, on :class:`RefineConfig`'s fields: the TOML
file documents them, ``refine train`` and ``refine sweep`` read it (``--config``) and their options
override it. A run's ``config.json`` is this dataclass as a dict. No torch here (the CLI imports it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from orchardgen.config import Table, check_schema, fill, opt
from orchardgen.errors import InputError
from orchardgen.vocab import TARGETS

SCHEMA = "orchardgen.refine/1"
SELECT = {"rmse": "val_rmse_per_view", "silog": "val_loss", "abs_rel": "val_abs_rel_per_view"}
"""``select`` → the validation value (a key of the history's rows) that picks ``best`` and drives early stopping."""
SCORE_AT = ("working", "full")
#: Settings a resumed run may change (the rest must be what the run was started with).
RESUMABLE_CHANGES = ("epochs", "patience", "checkpoint_every")
ARCHS = ("compact", "paper")
"""``compact``: today's small U-Nets (GroupNorm, transposed-conv up, added DINOv2 features); ``paper``: the seed's
(BatchNorm, bilinear up + concat, fusion V·C → C, tapped DINOv2 layers, a depth side branch)."""
OPTIMIZERS = ("adam", "adamw")


@dataclass
class RefineConfig:
    pred: str = opt(toml=False, doc="the input depth: a (metric) prediction set (--pred)")
    model: str = opt("cnn", choices=("cnn", "dino"), doc="shared-CNN stereo U-Net | frozen-DINOv2 RGB-D refiner")
    arch: str = opt("compact", choices=ARCHS, doc="compact (small U-Nets) | paper (the seed's architectures)")
    inputs: str = opt("rgbd", choices=("rgbd", "rgb", "depth"))
    pairs: int = opt(1, lo=1, hi=8, doc="stereo pairs per view group")
    fusion: bool = opt(True, doc="bottleneck fusion across the views of a group")
    residual: float = opt(0.0, lo=0, doc="0: positive output (softplus); r > 0: input + r·tanh")
    base: int = opt(16, lo=1, hi=1024, doc="channels of the first level")
    levels: int = opt(3, lo=1, hi=8, doc="U-Net levels")
    width: int = opt(224, lo=8, hi=4096, doc="working size: multiples of 2**levels (and of 14 for dino)")
    height: int = opt(168, lo=8, hi=4096)
    dino: str = opt("tiny", doc="tiny (random, not pretrained) or a local Dinov2 model directory")
    target: str = opt("tree", choices=TARGETS, doc="supervised mask")
    depth_range: tuple[float, float] = opt((0.05, 20.0), lo=0)
    lr: float = opt(1e-3, lo=0, lo_open=True)
    optimizer: str = opt("adam", choices=OPTIMIZERS, doc="adam (weight decay as an L2 term) | adamw (decoupled)")
    weight_decay: float = opt(0.0, lo=0, doc="the optimizer's weight decay")
    batch_size: int = opt(1, lo=1, hi=4096, doc="view groups per optimizer step")
    warmup_steps: int = opt(10, lo=0, doc="linear warm-up, in optimizer steps")
    warmup_epochs: int = opt(0, lo=0, doc="linear warm-up, in epochs (instead of warmup_steps: one of them 0)")
    clip: float = opt(1.0, lo=0, lo_open=True, doc="gradient-norm clipping")
    epochs: int = opt(5, lo=1, hi=100000)
    patience: int = opt(3, lo=1, doc="early stopping: epochs without a better value of select")
    select: str = opt("rmse", choices=tuple(SELECT), doc="validation metric that picks best and drives early"
                      " stopping (lower is better): rmse (RMSE over the target mask, per view then averaged) |"
                      " silog (the validation loss) | abs_rel (per view then averaged)")
    score_at: str = opt("working", choices=SCORE_AT, doc="validation scored at the working size against"
                        " nearest-resized GT (the seed's protocol) | at full resolution (refined map upsampled"
                        " by nearest neighbour)")
    checkpoint_every: int = opt(0, lo=0, doc="also save latest/ every N optimizer steps (0 = off)")
    seed: int = opt(0, lo=0, hi=2**63 - 1)
    train_split: str = opt("train")
    val_split: str = opt("val")
    calib: str | None = opt(None, toml=False, doc="calib.json (calibrate fit) applied to the input depth (--calib)")

    def calib_doc(self):
        """The calibration (``--calib``, :class:`orchardgen.documents.calibration.Calibration`, read and checked),
        or None."""
        if not self.calib:
            return None
        from orchardgen.documents.calibration import Calibration

        return Calibration.read(self.calib, "--calib")

    def calibration(self) -> dict | None:
        """What the refiner applies to its input depth (:meth:`Calibration.refiner_input`), or None."""
        c = self.calib_doc()
        return None if c is None else c.refiner_input()

    def _size_problem(self) -> str | None:
        mult = 2 ** self.levels
        if self.arch == "paper":  # any size: padded to a multiple of 2**levels inside the model
            if self.width < mult or self.height < mult:
                return (f"width and height must be at least {mult} (2**levels, levels = {self.levels}),"
                        f" got {self.width}x{self.height}")
            return None
        if self.width % mult or self.height % mult or (self.model == "dino" and (self.width % 14 or self.height % 14)):
            return (f"width and height must be multiples of {mult}" + (" and of 14" if self.model == "dino" else "")
                    + f" (2**levels, levels = {self.levels}, arch = {self.arch}), got {self.width}x{self.height}")
        return None

    def _warmup_problem(self) -> str | None:
        if self.warmup_steps and self.warmup_epochs:
            return (f"one warm-up only: warmup_epochs = {self.warmup_epochs} with warmup_steps ="
                    f" {self.warmup_steps} (set warmup_steps = 0)")
        return None

    def warmup_length(self, steps_per_epoch: int) -> int:
        """The warm-up in optimizer steps (``warmup_epochs`` × the steps of an epoch, or ``warmup_steps``)."""
        return self.warmup_epochs * steps_per_epoch if self.warmup_epochs else self.warmup_steps

    def check(self) -> None:
        """The checks of a configuration made in code or from options (a file's are :meth:`config_check`)."""
        if self.model not in ("cnn", "dino"):
            raise InputError(f"--model: must be cnn or dino, got {self.model!r}")
        if self.arch not in ARCHS:
            raise InputError(f"--arch: must be one of {', '.join(ARCHS)}, got {self.arch!r}")
        if self.optimizer not in OPTIMIZERS:
            raise InputError(f"optimizer: must be one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}")
        if self.batch_size < 1:
            raise InputError(f"batch_size: must be an integer >= 1, got {self.batch_size}")
        problem = self._warmup_problem()
        if problem:
            raise InputError(f"warmup_epochs: {problem}")
        problem = self._size_problem()
        if problem:
            raise InputError(f"--size: {problem}")
        if not 1 <= self.pairs <= 8:
            raise InputError(f"--pairs: must be 1..8, got {self.pairs}")
        if self.depth_range[0] >= self.depth_range[1]:
            raise InputError(f"depth_range: must be [min, max] with min < max, got {list(self.depth_range)}")
        if self.select not in SELECT:
            raise InputError(f"select: must be one of {', '.join(SELECT)}, got {self.select!r}")
        if self.score_at not in SCORE_AT:
            raise InputError(f"--score-at: must be one of {', '.join(SCORE_AT)}, got {self.score_at!r}")

    def config_check(self, t: Table):
        """A file's checks; a file that sets ``warmup_epochs`` without ``warmup_steps`` warms up in epochs
        only (the copy returned has ``warmup_steps = 0``)."""
        out = self
        if self.warmup_epochs and not t.has("warmup_steps"):
            out = replace(self, warmup_steps=0)
        problem = out._size_problem()
        if problem:
            t.fail("width" if t.has("width") or not t.has("height") else "height", problem)
        if self.depth_range[0] >= self.depth_range[1]:
            t.fail("depth_range", f"must be [min, max] with min < max, got {list(self.depth_range)}")
        problem = out._warmup_problem()
        if problem:
            t.fail("warmup_epochs", problem)
        return out


def load(path, pred: str, calib: str | None = None) -> RefineConfig:
    """A refiner configuration file (every key optional), for the prediction set ``pred``."""
    t = Table.load(path)
    check_schema(t, SCHEMA)
    cfg = fill(RefineConfig, t, pred=pred, calib=calib)
    t.done()
    return cfg


def from_run(doc: dict, where: str) -> RefineConfig:
    """The configuration recorded in a run's ``config.json``."""
    try:
        cfg = RefineConfig(**doc)
    except TypeError as exc:
        raise InputError(f"{where}: not a refiner configuration ({exc})") from None
    cfg.depth_range = tuple(cfg.depth_range)
    return cfg
