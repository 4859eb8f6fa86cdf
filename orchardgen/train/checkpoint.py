"""Training checkpoints without pickle: the model's weights, the optimizer's tensors and the torch RNG
in safetensors, everything else (counters, history, optimizer hyper-parameters) in JSON. Used by the DA2
training loop and the multi-view refiners, so both resume the same way.

A killed job: checkpoints are written to a temporary directory and swapped in by renames, so a SIGKILL at
any moment leaves a complete ``latest/`` (or, between the two renames, ``.old-latest/``, which
:func:`latest_dir` finds). :class:`StopOnSignal` turns SIGTERM (what SLURM sends before it kills a job)
into a request the loop honours at its next safe point: it saves ``latest/`` and the command exits with
:data:`EXIT_RESUMABLE`.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import signal
from pathlib import Path

import torch

from orchardgen.errors import InputError

from orchardgen.signals import EXIT_RESUMABLE, StopOnSignal  # one definition, torch-free

__all__ = ["EXIT_RESUMABLE", "StopOnSignal"]  # and the names defined below


def ignore_sigterm_in_worker(_worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: workers leave SIGTERM to the main process, which stops cleanly."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def swap_dir(tmp: Path, final: Path) -> None:
    """Put a fully written directory in place of ``final`` by renames (the old one goes last)."""
    old = final.with_name(f".old-{final.name}")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def fresh_dir(path: Path) -> Path:
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


def save_state(directory: Path, model, opt, state: dict) -> None:
    """model.safetensors, train_state.safetensors (optimizer tensors, torch RNG), train_state.json."""
    from safetensors.torch import save_file

    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
              str(directory / "model.safetensors"))
    osd = opt.state_dict()
    tensors = {"torch_rng": torch.get_rng_state()}
    scalars = {}
    for pid, st in osd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    save_file(tensors, str(directory / "train_state.safetensors"))
    doc = {**state, "optimizer": {"param_groups": osd["param_groups"], "scalars": scalars}}
    (directory / "train_state.json").write_text(json.dumps(doc, indent=1, default=float))


def latest_dir(run: Path) -> Path:
    """RUN/latest, or the previous one if a swap was interrupted between its two renames."""
    d = run / "latest"
    if not d.is_dir() and (run / ".old-latest").is_dir():
        d = run / ".old-latest"
    if not (d / "train_state.json").is_file():
        raise InputError(f"--resume: {run} has no latest checkpoint")
    return d


def load_state(directory: Path, model, opt) -> dict:
    """Restore what :func:`save_state` wrote; returns the JSON document."""
    from safetensors.torch import load_file

    model.load_state_dict(load_file(str(directory / "model.safetensors")))
    doc = json.loads((directory / "train_state.json").read_text())
    tensors = load_file(str(directory / "train_state.safetensors"))
    state: dict = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for key, v in doc["optimizer"]["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": doc["optimizer"]["param_groups"]})
    torch.set_rng_state(tensors["torch_rng"])
    return doc


def write_history(run: Path, history: list[dict]) -> None:
    """A run's per-epoch history as ``metrics.csv`` and ``metrics.json`` (atomic), for DA2 training and refiners."""
    from orchardgen import atomic

    if not history:
        return
    keys = list(dict.fromkeys(k for h in history for k in h))  # a resumed older run may lack newer keys
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, restval="", lineterminator="\n")
    w.writeheader()
    w.writerows(history)
    atomic.write_text(run / "metrics.csv", buf.getvalue())
    atomic.write_text(run / "metrics.json", json.dumps(history, indent=1, default=float) + "\n")


def run_weights(run: Path, where: str) -> Path:
    """A refiner or self-supervised run's weights: ``best.safetensors``, else ``latest/model.safetensors``."""
    for w in (run / "best.safetensors", run / "latest" / "model.safetensors"):
        if w.is_file():
            return w
    raise InputError(f"{where}: no weights (best.safetensors or latest/model.safetensors)")
