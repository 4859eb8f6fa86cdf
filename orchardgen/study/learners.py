"""The study's calls into the learners and its one reader of their outputs.

The jobs call the learners' own library functions (:func:`orchardgen.train.loop.train`,
:func:`orchardgen.refine.train.train` and :func:`~orchardgen.refine.train.predict`), the functions their
commands call, with typed configurations (no configuration file written). :func:`finetune_result`,
:func:`refiner_result` and :func:`refiner_encoder` are the only places the study reads a run's
``summary.json`` or ``run_config.json`` (the run folder's typed documents, :mod:`orchardgen.learn.run`): a
renamed or missing key is a one-line error naming the file and the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from orchardgen.errors import InputError
from orchardgen.splits import SplitDraw
from orchardgen.vocab import EXIT_RESUMABLE


def _stopped(summary: dict) -> dict:
    if summary.get("stopped") == "sigterm":
        raise SystemExit(EXIT_RESUMABLE)
    return summary


# ---------------------------------------------------------------------------------------- DA2 fine-tuning

def finetune_config(path, *, seed: int, box_mode: str, select, target: str, init_tiny: bool, split: SplitDraw,
                    overrides: dict):
    """The training configuration ``path`` (None: the built-in values) with the study's settings: box mode, the frames (``select``: its
    camera sets, materials and rig views replace the file's, empty = all), training ``target``, seed, tree split,
    ``overrides`` (field → value; None: the file's)."""
    from orchardgen.config import override
    from orchardgen.train import config as configs

    cfg = configs.load(path) if path else configs.TrainConfig()
    given = {"box_mode": ("finetune.box_modes", box_mode), "seed": ("seeds", seed),
             "camera_sets": ("select.camera_sets", list(select.camera_sets)),
             "materials": ("select.materials", list(select.materials)),
             "rig_views": ("select.views", list(select.views)), "target": ("datasets.target", target)}
    given.update({k: (f"finetune.{k}", v) for k, v in overrides.items()})
    cfg = replace(override(cfg, given), split_seed=None)  # the study's seed draws the trees
    cfg = configs.with_split(cfg, split.split_seed, split.split_trees, split.val_fraction)
    return replace(cfg, init="tiny") if init_tiny else cfg


@dataclass(frozen=True)
class FineTuneJob:
    """``orchardgen da2 train``: fine-tune DA2 into ``out`` (from ``weights``, else the config's ``init``)."""

    data: str
    out: str
    config: object  # orchardgen.train.config.TrainConfig
    weights: str | None = None

    def run(self, resume: bool = False) -> dict:
        from orchardgen.dataset import manifest
        from orchardgen.train.loop import train

        manifest.load(self.data)
        if self.weights and not Path(self.weights).exists():
            raise InputError(f"--weights: {self.weights}: no such file or directory")
        return _stopped(train(self.data, self.config, self.out, weights=self.weights, resume=resume))


# ---------------------------------------------------------------------------------------- refiners

def refiner_config(path: str | None, pred: str, values: dict):
    """The refiner configuration (``path``, else the defaults) for the set ``pred`` with ``values``
    (field → value; None: the file's), checked."""
    from orchardgen.config import override
    from orchardgen.refine import config as configs
    from orchardgen.refine.config import RefineConfig

    cfg = configs.load(path, pred, None) if path else RefineConfig(pred=pred)
    size = values.pop("size", None)
    if size is not None:
        try:
            values["width"], values["height"] = (int(x) for x in size.lower().split("x"))
        except ValueError:
            raise InputError(f"refine.size: must be WIDTHxHEIGHT like 224x168, got {size!r}") from None
    cfg = override(cfg, {k: (f"refine.{k}", v) for k, v in values.items()})
    cfg.check()
    return cfg


@dataclass(frozen=True)
class RefineJob:
    """``orchardgen refine train``."""

    data: str
    out: str
    config: object  # orchardgen.refine.config.RefineConfig
    split: SplitDraw = field(default_factory=SplitDraw)

    def run(self, resume: bool = False) -> dict:
        from orchardgen.dataset import manifest
        from orchardgen.depth.predictions import PredictionSet
        from orchardgen.refine import train as refine_train

        manifest.load(self.data)
        PredictionSet(self.data, self.config.pred)
        return _stopped(refine_train.train(self.data, self.config, self.out, resume=resume,
                                           split_draw=self.split.to_dict()))


@dataclass(frozen=True)
class RefinePredictJob:
    """``orchardgen refine predict``: the run's refined depth as the prediction set ``name``."""

    run_dir: str
    data: str
    name: str
    split: str | None = None
    split_draw: SplitDraw = field(default_factory=SplitDraw)

    def run(self) -> dict:
        from orchardgen.refine.train import predict

        return predict(self.run_dir, self.data, self.name, self.split, None, self.split_draw.to_dict())


# ---------------------------------------------------------------------------------------- their outputs

@dataclass(frozen=True)
class LearnerResult:
    """A learner run's selected epoch, as the study's tables show it."""

    rmse: float | None  # per image (DA2) or per view (refiners), then averaged
    rmse_pooled: float | None
    abs_rel: float | None
    frames: int
    pixels: int
    invalid: int
    best_epoch: int | None
    curve: tuple[tuple[int, float | None], ...]  # (epoch, validation RMSE) of every epoch
    score_at: str = "working"


def _get(doc: dict, path: str, where: str):
    v = doc
    for key in path.split("."):
        if not isinstance(v, dict) or key not in v:
            raise InputError(f"{where}: {path}: missing")
        v = v[key]
    return v


def _result(run, stage: str, per: str, invalid_key: str | None) -> LearnerResult:
    from orchardgen.learn import run as runs

    p = Path(run) / runs.SUMMARY
    s = runs.RunSummary.read(p)
    where = str(p)
    if s.stage != stage:
        raise InputError(f"{where}: stage: a {s.stage} run, not a {stage} run")
    if s.best_val is None:
        raise InputError(f"{where}: best_val: missing (the run validated no epoch)")
    g = lambda k: _get(s.best_val, k, f"{where}: best_val")  # noqa: E731
    key = f"val_rmse_per_{per}"
    curve = tuple((_get(e, "epoch", f"{where}: history"), e.get(key)) for e in s.history)
    score_at = _get(s.record, "score_at", f"{where}: record") if stage == "refine" else "working"
    return LearnerResult(g(key), g("val_rmse_pooled"), g(f"val_abs_rel_per_{per}"), g("val_frames"),
                         g("val_pixels"), g(invalid_key) if invalid_key else 0, s.best_epoch, curve, score_at)


def finetune_result(run) -> LearnerResult:
    """A DA2 fine-tuning run's ``summary.json``."""
    return _result(run, "da2", "image", "invalid_pixels")


def refiner_result(run) -> LearnerResult:
    """A refiner run's ``summary.json``."""
    return _result(run, "refine", "view", None)


def refiner_encoder(run) -> str | None:
    """The DINOv2 a refiner run used, from its own ``run_config.json`` (a config file may name one the recipe
    does not): None for a CNN or a depth-only DINO refiner, ``tiny`` for the random one."""
    from orchardgen.learn import run as runs

    doc = runs.read_config(Path(run), "refine", "study")
    c, where = doc.config, f"{Path(run) / runs.CONFIG}: config"
    if _get(c, "model", where) != "dino" or _get(c, "inputs", where) == "depth":
        return None
    return c.get("dino") or "tiny"
