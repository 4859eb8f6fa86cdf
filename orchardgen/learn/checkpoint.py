"""Training checkpoints without pickle: the model's weights, the optimizer's tensors and the torch RNG
in safetensors, everything else (counters, history, optimizer hyper-parameters) in JSON. Written by the one
training loop (:mod:`orchardgen.learn.loop`), so every learner resumes the same way.

A killed job: checkpoints are written to a temporary directory and swapped in by renames, so a SIGKILL at
any moment leaves a complete ``latest/`` (or, between the two renames, ``.old-latest/``, which
:func:`latest_dir` finds). :class:`StopOnSignal` turns SIGTERM (what SLURM sends before it kills a job)
into a request the loop honours at its next safe point: it saves ``latest/`` and the command exits with
:data:`orchardgen.vocab.EXIT_RESUMABLE`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import torch

from orchardgen import atomic
from orchardgen.learn.run import finite
from orchardgen.errors import InputError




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
    atomic.write_text(directory / "train_state.json", atomic.dumps(finite(doc), directory / "train_state.json", indent=1))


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
