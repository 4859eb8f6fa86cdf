"""What a run shows while it trains: a progress line within each epoch (steps, loss, rate, ETA), and the same
scalars in ``steps.jsonl`` / ``epochs.jsonl`` and TensorBoard event files (``RUN/tb``).

On a terminal the progress line is a tqdm bar; elsewhere (a batch job's log) a line is logged about every
tenth of an epoch. A resumed run first cuts ``steps.jsonl`` back to the steps its ``latest/`` holds and opens
TensorBoard with ``purge_step`` at that step, so steps redone after a kill are never shown twice.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path

from orchardgen import atomic
from orchardgen.learn import run as runs


class Progress:
    """The progress line of one epoch."""

    def __init__(self, log: logging.Logger, epoch: int, epochs: int, total: int, done: int, show: bool):
        self.log, self.epoch, self.epochs, self.total, self.done = log, epoch, epochs, total, done
        self.start, self.t0 = done, time.perf_counter()
        self.bar = None
        self.every = max(1, total // 10)
        self.show = show
        if show and os.isatty(2):
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="step", dynamic_ncols=True, leave=False,
                            desc=f"epoch {epoch + 1}/{epochs}")

    def update(self, loss: float) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{loss:.4f}")
        elif self.show and (self.done % self.every == 0 or self.done == self.total):
            rate = (self.done - self.start) / max(time.perf_counter() - self.t0, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            self.log.info(f"epoch {self.epoch + 1}/{self.epochs}: step {self.done}/{self.total}, loss {loss:.4f},"
                          f" {rate:.2f} steps/s, ETA {eta:.0f} s")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Logs:
    """``steps.jsonl``, ``epochs.jsonl`` and TensorBoard for one process of a run (rank 0 only writes)."""

    def __init__(self, run: Path, step: int, history: list[dict], write: bool):
        self.run, self.write = Path(run), write
        self.tb = None
        self._steps = None
        self.t0 = time.perf_counter()
        if not write:
            return
        self.run.mkdir(parents=True, exist_ok=True)
        p = self.run / runs.STEPS
        kept = []
        if p.is_file():  # a resumed run: the steps after its latest/ are redone
            for line in p.read_text().splitlines():
                try:
                    doc = json.loads(line)
                except ValueError:
                    break  # a line cut by a kill
                if doc.get("step", step + 1) > step:
                    break
                kept.append(line)
        atomic.write_text(p, "".join(f"{x}\n" for x in kept))
        self._write_epochs(history)
        self._steps = p.open("a")
        if not step:  # a new run: no curves of an attempt killed before its first checkpoint
            shutil.rmtree(self.run / runs.TENSORBOARD, ignore_errors=True)
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run / runs.TENSORBOARD), purge_step=step if step else None)

    def step(self, epoch: int, step: int, loss: float, scalars: dict) -> None:
        if not self.write:
            return
        doc = {"epoch": epoch, "step": step, "loss": loss, **scalars,
               "seconds": round(time.perf_counter() - self.t0, 3)}
        self._steps.write(atomic.dumps(runs.finite(doc), self.run / runs.STEPS) + "\n")
        self._steps.flush()
        self.tb.add_scalar("train/loss", loss, step)
        for k, v in scalars.items():
            self.tb.add_scalar(f"train/{k}", v, step)

    def epoch(self, row: dict, history: list[dict]) -> None:
        if not self.write:
            return
        self._write_epochs(history)
        for k, v in row.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("epoch", "steps"):
                self.tb.add_scalar(f"epoch/{k}", v, row["steps"])
        self.tb.flush()

    def _write_epochs(self, history: list[dict]) -> None:
        atomic.write_text(self.run / runs.EPOCHS, "".join(atomic.dumps(runs.finite(h), self.run / runs.EPOCHS) + "\n"
                                                          for h in history))

    def close(self) -> None:
        if self._steps is not None:
            self._steps.close()
        if self.tb is not None:
            self.tb.close()


def read_epochs(run: Path) -> list[dict]:
    """``epochs.jsonl`` as a list of rows."""
    p = Path(run) / runs.EPOCHS
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.is_file() else []
