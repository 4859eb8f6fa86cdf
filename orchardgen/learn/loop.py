"""The one training loop: epochs of optimizer steps, validation, selection, early stopping, checkpoints.

A stage hands :func:`fit` a :class:`Learner`: its model and optimizer, its batches, its training step and its
validation. The loop owns everything else, the same for every stage:

* one :class:`State` (epoch, step in epoch, step, best, best epoch, epochs without improvement, history, stop
  reason), saved in ``latest/`` with the optimizer, the torch RNG and the stage's own state
  (:meth:`Learner.state_dict`);
* ``latest/`` at every epoch's end, every ``checkpoint_every`` steps (0 = off) and when the run stops; on
  SIGTERM at the end of the current step (the run stops with ``"sigterm"``; the command exits with
  :data:`orchardgen.vocab.EXIT_RESUMABLE`). ``--resume`` continues exactly where it stopped,
  mid-epoch included: the learner is asked for the epoch's batches after the consumed ones, which it leaves
  out without decoding them;
* selection on the configured metric (lower is better; the first epoch always counts as an improvement, a
  non-finite value never does after it): ``best/`` holds the best epoch's weights; early stopping after
  ``patience`` epochs without a better value. A learner without validation data keeps its last epoch;
* the run folder (:mod:`orchardgen.learn.run`), the progress line and the logs (:mod:`orchardgen.learn.logs`).

DDP: every rank steps; rank 0 validates and writes; the ranks agree on SIGTERM and early stopping.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import torch

from orchardgen.signals import StopOnSignal
from orchardgen.learn import checkpoint, logs, run as runs

log = logging.getLogger("orchardgen.learn")


@dataclasses.dataclass
class State:
    """What the loop knows of a run (``latest/train_state.json``, beside the stage's own state)."""

    epoch: int = 0
    step_in_epoch: int = 0
    step: int = 0
    best: float | None = None
    best_epoch: int | None = None
    bad_epochs: int = 0
    history: list = dataclasses.field(default_factory=list)
    stopped: str | None = None  # "early_stopping" once decided; transient stops are never saved as final
    loss_sum: float = 0.0  # the epoch's training loss so far


class Learner:
    """A stage's part of a training run (override what the stage has; the loop calls nothing else)."""

    stage = ""
    log = log
    resumable: tuple[str, ...] = ("epochs", "patience", "checkpoint_every")
    """The settings that may change on ``--resume`` (anything else is refused, naming the setting)."""
    rank, world, device = 0, 1, "cpu"

    def __init__(self, model, opt, cfg):
        self.model, self.opt, self.cfg = model, opt, cfg
        self.epochs, self.patience = cfg.epochs, cfg.patience
        self.checkpoint_every = cfg.checkpoint_every
        self.select, self.select_key = cfg.select, cfg.select

    # --- the stage's own
    def steps_in_epoch(self, epoch: int) -> int:
        raise NotImplementedError

    def batches(self, epoch: int, skip: int):
        """The batches of ``epoch`` after the first ``skip`` (which are never decoded)."""
        raise NotImplementedError

    def train_step(self, batch, state: State) -> float:
        """One optimizer step on ``batch``; returns its loss."""
        raise NotImplementedError

    def validate(self, epoch: int) -> dict:
        """The epoch's validation metrics ({} without validation data)."""
        return {}

    def save_best(self, directory: Path, epoch: int, metrics: dict) -> None:
        runs.save_weights(self.model, directory)

    def begin_epoch(self, epoch: int) -> None:
        pass

    def save_latest(self, directory: Path) -> None:
        """Files the stage adds to ``latest/`` (the state is written by the loop)."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, doc: dict) -> None:
        pass

    def step_scalars(self) -> dict:
        return {f"lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(self.opt.param_groups)}

    def epoch_scalars(self) -> dict:
        return {}

    def describe(self, row: dict) -> str:
        return f"train loss {row['train_loss']:.4f}, val {self.select} {row['val_selected']}"

    def all_agree(self, flag: bool) -> bool:
        """True on every rank when any rank says so (DDP ranks stop at the same step)."""
        if self.world == 1:
            return flag
        t = torch.tensor([1 if flag else 0], device=self.device)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return bool(int(t))


def load_latest(run: Path, learner: Learner) -> State:
    doc = checkpoint.load_state(checkpoint.latest_dir(run), learner.model, learner.opt)
    doc.pop("optimizer", None)
    learner.load_state_dict(doc.pop("stage"))
    return State(**doc)


def _improved(state: State, value) -> bool:
    if state.best_epoch is None:
        return True
    if value is None or not math.isfinite(value):
        return False
    return state.best is None or not math.isfinite(state.best) or value < state.best


def fit(learner: Learner, run_dir, *, resume: bool = False, max_steps: int | None = None,
        progress: bool = True) -> tuple[State, str]:
    """Train ``learner`` in ``run_dir`` (see the module notes); returns the final state and why it stopped:
    ``epochs``, ``early_stopping``, ``max_steps`` (after that many steps of this call) or ``sigterm``."""
    run = Path(run_dir)
    writes = learner.rank == 0
    state = load_latest(run, learner) if resume else State()
    saved_at = None  # the (epoch, step in epoch, step) latest/ holds, so nothing is saved twice

    def checkpoint_now():
        nonlocal saved_at
        here = (state.epoch, state.step_in_epoch, state.step)
        if writes and saved_at != here:
            tmp = checkpoint.fresh_dir(run / ".tmp-latest")
            learner.save_latest(tmp)
            checkpoint.save_state(tmp, learner.model, learner.opt,
                                  {**dataclasses.asdict(state), "stage": learner.state_dict()})
            checkpoint.swap_dir(tmp, run / "latest")
        saved_at = here

    halt = None  # a stop that a resumed run continues from: sigterm, max_steps
    steps_now = 0
    record = logs.Logs(run, state.step, state.history, writes)
    try:
        with StopOnSignal() as signals:
            while state.epoch < learner.epochs and state.stopped is None and halt is None:
                epoch = state.epoch
                learner.begin_epoch(epoch)
                n = learner.steps_in_epoch(epoch)
                if state.step_in_epoch < n:
                    bar = logs.Progress(learner.log, epoch, learner.epochs, n, state.step_in_epoch,
                                        progress and writes)
                    for batch in learner.batches(epoch, state.step_in_epoch):
                        loss = float(learner.train_step(batch, state))
                        state.step_in_epoch += 1
                        state.step += 1
                        state.loss_sum += loss
                        steps_now += 1
                        bar.update(loss)
                        record.step(epoch, state.step, loss, learner.step_scalars())
                        if learner.checkpoint_every and state.step % learner.checkpoint_every == 0:
                            checkpoint_now()
                        if learner.all_agree(signals.requested is not None):
                            halt = "sigterm"
                            break
                        if max_steps is not None and steps_now >= max_steps:
                            halt = "max_steps"
                            break
                        if state.step_in_epoch >= n:
                            break
                    bar.close()
                if halt == "sigterm" or (halt is not None and state.step_in_epoch < n):
                    break  # the epoch's validation is left to the resumed run
                stop_early = False
                if writes:
                    v = learner.validate(epoch)
                    value = v.get(learner.select_key) if v else None
                    better = _improved(state, value) if v else True
                    if better:
                        state.best, state.best_epoch, state.bad_epochs = value, epoch, 0
                        tmp = checkpoint.fresh_dir(run / ".tmp-best")
                        learner.save_best(tmp, epoch, {**v, "select": learner.select, "val_selected": value})
                        checkpoint.swap_dir(tmp, run / "best")
                    else:
                        state.bad_epochs += 1
                    row = {"epoch": epoch, "steps": state.step,
                           "train_loss": state.loss_sum / max(state.step_in_epoch, 1), **learner.epoch_scalars(),
                           **v, "select": learner.select, "val_selected": value, "best_epoch": state.best_epoch}
                    state.history.append(row)
                    record.epoch(row, state.history)
                    learner.log.info(f"epoch {epoch}: {learner.describe(row)}" + (" (best)" if better and v else ""))
                    stop_early = bool(v) and state.bad_epochs >= learner.patience
                state.epoch += 1
                state.step_in_epoch = 0
                state.loss_sum = 0.0
                if learner.world > 1:  # every rank stops together
                    flag = torch.tensor([1 if stop_early else 0], device=learner.device)
                    torch.distributed.broadcast(flag, 0)
                    stop_early = bool(int(flag))
                if stop_early:
                    state.stopped = "early_stopping"
                checkpoint_now()
                if halt is None and learner.all_agree(signals.requested is not None):
                    halt = "sigterm"
        checkpoint_now()
    finally:
        record.close()
    reason = halt or state.stopped or "epochs"
    if reason == "sigterm" and writes:
        learner.log.warning(f"SIGTERM: saved {run / 'latest'} at step {state.step}; continue with --resume")
    return state, reason


def summary(learner: Learner, state: State, reason: str, trainable: int, parameters: int,
            record: dict | None = None) -> runs.RunSummary:
    """The run's :class:`RunSummary` (the caller writes it: rank 0)."""
    best_row = next((h for h in state.history if h["epoch"] == state.best_epoch), None)
    return runs.RunSummary(stage=learner.stage, stopped=reason, step=state.step, epoch=state.epoch,
                           select=learner.select, best_epoch=state.best_epoch, best_value=runs.finite(state.best),
                           best_val=runs.finite(best_row), history=runs.finite(state.history),
                           trainable_parameters=trainable, parameters=parameters,
                           record=runs.finite(record or {}))


def start(run_dir, learner: Learner, config: dict, data, record: dict, resume: bool) -> None:
    """Before :func:`fit`: a resumed run's configuration checked against its own (the stage's resume
    policy; a stage also checks it before its first work, so that a refusal is the only output), and
    ``run_config.json`` written (rank 0)."""
    run = Path(run_dir)
    if resume:
        runs.check_resume(run, learner.stage, config, learner.resumable)
    elif learner.rank == 0:
        run.mkdir(parents=True, exist_ok=True)
    if learner.rank == 0:
        runs.RunConfig(stage=learner.stage, config=runs.finite(config), data=str(Path(data).resolve()),
                       record=runs.finite(record)).write(run / runs.CONFIG)
