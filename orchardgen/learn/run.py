"""A learner's run folder: its layout, its two typed documents and the one resume policy.

Every learner (DA2 fine-tuning, the refiners, self-supervised training) writes the same folder::

    RUN/
      run_config.json   RunConfig: the stage, its resolved configuration, the data, what the stage records
      latest/           model.safetensors, train_state.safetensors + train_state.json (optimizer, RNG, counters)
      best/             the stage's best weights (model.safetensors and what the stage's loader needs)
      epochs.jsonl      one line a validated epoch (the history: training loss, validation metrics, selection)
      steps.jsonl       one line an optimizer step (loss, learning rates, seconds)
      tb/               TensorBoard event files of the same scalars (``tensorboard --logdir runs/``)
      summary.json      RunSummary: why and where it stopped, the best epoch and its metrics, the history

Resume policy: a stage declares which settings may change on ``--resume`` (:attr:`Learner.resumable`); any
other difference between the recorded and the given configuration is a one-line error naming the setting.
A folder written by an older release (another ``run_config.json`` schema, or a ``latest/`` without one) is
refused with a one-line error that says so: there is no compatibility path for older layouts.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

from orchardgen.document import Document
from orchardgen.errors import InputError

CONFIG = "run_config.json"
SUMMARY = "summary.json"
EPOCHS = "epochs.jsonl"
STEPS = "steps.jsonl"
TENSORBOARD = "tb"
#: Everything a run folder holds (``--overwrite`` removes these and nothing else).
RUN_FILES = (CONFIG, SUMMARY, EPOCHS, STEPS, TENSORBOARD, "latest", ".old-latest", ".tmp-latest", "best",
             ".old-best", ".tmp-best")


@dataclasses.dataclass
class RunConfig(Document):
    """``run_config.json``: written when a run starts, read by ``--resume`` and by ``da2 predict``."""

    SCHEMA = "orchardgen.run-config/2"
    stage: str
    config: dict
    data: str
    record: dict = dataclasses.field(default_factory=dict)
    """What the stage records beside its configuration (model, parameter counts, split, world size)."""


@dataclasses.dataclass
class RunSummary(Document):
    """``summary.json``: written when a run stops (finished, early-stopped, time-boxed or by SIGTERM)."""

    SCHEMA = "orchardgen.run-summary/2"
    stage: str
    stopped: str
    step: int
    epoch: int
    select: str
    best_epoch: int | None
    best_value: float | None
    best_val: dict | None
    history: list[dict]
    trainable_parameters: int
    parameters: int
    record: dict = dataclasses.field(default_factory=dict)
    """The stage's own results (the DA2 model's description, a refiner's split, self-supervised scores)."""


def finite(v):
    """``v`` with every non-finite float as None (strict JSON: an undefined metric is null)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    if hasattr(v, "item") and callable(v.item):  # a numpy or torch scalar
        return finite(v.item())
    return v


def holds_run(run: Path) -> bool:
    return any((run / name).exists() for name in (CONFIG, "latest", ".old-latest", "best"))


def clear(run: Path) -> None:
    """Remove what a run folder holds (:data:`RUN_FILES`), for ``--overwrite``; other files stay."""
    for name in RUN_FILES:
        p = run / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def read_config(run: Path, stage: str, where: str = "--run") -> RunConfig:
    """The run's :class:`RunConfig`, checked to be one of ``stage``; one-line errors for anything else."""
    p = Path(run) / CONFIG
    if not p.is_file():
        if (Path(run) / "latest").exists() or (Path(run) / "config.json").exists():
            raise InputError(f"{where}: {run}: a run folder from an older release (no {CONFIG}); start a new run")
        raise InputError(f"{where}: {run}: not a {stage} run (no {CONFIG})")
    from orchardgen.errors import read_json

    raw = read_json(p, "a run's run_config.json")
    if not isinstance(raw, dict) or raw.get("schema") != RunConfig.SCHEMA:
        got = raw.get("schema") if isinstance(raw, dict) else None
        raise InputError(f"{where}: {p}: a run folder from an older release (schema {got!r}, this release writes"
                         f" {RunConfig.SCHEMA!r}); start a new run")
    doc = RunConfig.from_json(raw, str(p))
    if doc.stage != stage:
        raise InputError(f"{where}: {p}: a {doc.stage} run, not a {stage} run")
    return doc


def _plain(v):
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def check_resume(run: Path, stage: str, config: dict, resumable: tuple[str, ...]) -> RunConfig:
    """The recorded :class:`RunConfig` when ``config`` may continue it: every setting outside ``resumable``
    equal to the recorded one, else a one-line error naming the first that differs."""
    was = read_config(run, stage, "--resume")
    for key in sorted(set(was.config) | set(config)):
        if key in resumable:
            continue
        old, new = _plain(was.config.get(key)), _plain(finite(config.get(key)))
        if old != new:
            may = ", ".join(resumable) if resumable else "nothing"
            raise InputError(f"--resume: {run} was started with {key} = {old!r}, the configuration gives {new!r};"
                             f" on resume only {may} may change (start a new run to change it)")
    return was


def weights(run: Path, where: str = "--run") -> Path:
    """A run's weights for prediction: ``best/model.safetensors``, else ``latest/model.safetensors``."""
    for w in (Path(run) / "best" / "model.safetensors", Path(run) / "latest" / "model.safetensors"):
        if w.is_file():
            return w
    raise InputError(f"{where}: {run}: no weights (best/model.safetensors or latest/model.safetensors)")


def save_weights(model, directory: Path) -> None:
    """``directory/model.safetensors``: the model's state (the best/ of a learner with nothing else to save)."""
    from safetensors.torch import save_file

    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
              str(Path(directory) / "model.safetensors"))
