"""``orchardgen train``: fine-tune Depth Anything V2 on a dataset."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import click

from orchardgen.commands.types import count, from_field
from orchardgen.errors import InputError
from orchardgen.vocab import EXIT_RESUMABLE
from orchardgen.train.config import TrainConfig

log = logging.getLogger("orchardgen.train")


def check_device(device: str | None) -> None:
    """A torch device this machine has (``cpu``, ``cuda``/``cuda:N`` with CUDA, ``mps`` with MPS), or a one-line
    InputError naming ``--device``; None (cuda when available) passes."""
    if device is None:
        return
    import torch

    try:
        d = torch.device(device)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise InputError(f"--device: {device!r} is not a device string (cpu, cuda, cuda:N, mps):"
                         f" {(str(exc).splitlines() or [''])[0]}") from None
    if d.type == "cpu":
        return
    if d.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise InputError(f"--device {device}: CUDA is not available here (use --device cpu)")
        if d.index is not None and d.index >= n:
            raise InputError(f"--device {device}: this machine has {n} CUDA device(s) (cuda:0..cuda:{n - 1})")
        return
    if d.type == "mps":
        if not torch.backends.mps.is_available():
            raise InputError(f"--device {device}: MPS is not available here (use --device cpu)")
        return
    raise InputError(f"--device: must be cpu, cuda, cuda:N or mps, got {device!r}")


@click.command("train")
@click.option("--data", required=True, help="Dataset directory (orchardgen dataset build).")
@click.option("--config", "config_path", default="configs/train_default.toml", show_default=True)
@click.option("--out", required=True, help="Run directory.")
@click.option("--weights", help="A Depth Anything V2 model directory or official .pth checkpoint to start from"
              " (overrides model.init).")
@click.option("--checkpoint-kind", type=click.Choice(["auto", "metric", "relative"]),
              help="An official .pth: metric loads everything, relative the encoder only (the official metric"
                   " recipe). auto: a training-script checkpoint is metric; a released one (metric and relative"
                   " hold the same tensors) gives its encoder.")
@click.option("--init", type=click.Choice(["tiny"]), help="Start from a small random model (not pretrained).")
@click.option("--resume", is_flag=True, help="Continue from RUN/latest exactly (optimizer, schedule, RNG, epoch).")
@click.option("--max-steps", type=count(1), help="Stop after this many steps (with a latest checkpoint).")
@click.option("--device", help="cpu or cuda (default: cuda when available).")
@click.option("--split-seed", type=from_field(TrainConfig, "split_seed"), help="Re-draw the train/val trees with this seed (data.split_seed; one"
              " render serves every seed); the draw is recorded in RUN/run_config.json.")
@click.option("--split-trees", type=from_field(TrainConfig, "split_trees"), help="With --split-seed: how many trees to draw (default all; 10 = 8 + 2).")
@click.option("--val-fraction", type=from_field(TrainConfig, "val_fraction"), help="With --split-seed: the validation share (default 0.2).")
def train_cmd(data, config_path, out, weights, checkpoint_kind, init, resume, max_steps, device, split_seed,
              split_trees, val_fraction) -> None:
    """Fine-tune DA2 (metric head) with masked SiLog; writes best/ and latest/ checkpoints and metrics.

    best/ is the epoch with the lowest validation [train] select metric (default rmse: RMSE over the
    target mask, per image then averaged). latest/ is saved at every epoch's end and every
    [train] checkpoint_every steps. On SIGTERM (SLURM's warning before a kill) the run saves latest/ at
    the end of the current step and exits with status 75 (EX_TEMPFAIL): rerun with --resume.
    """
    from orchardgen.dataset import manifest
    from orchardgen.train import config as configs

    manifest.load(data)  # a finished dataset, or a one-line error
    cfg = configs.with_split(configs.load(config_path), split_seed, split_trees, val_fraction)
    if init:
        cfg.init = init
    if weights and not Path(weights).exists():
        raise InputError(f"--weights: {weights}: no such file or directory")
    if checkpoint_kind not in (None, "auto") and not (weights and Path(weights).suffix.lower() in (".pth", ".pt")):
        raise InputError("--checkpoint-kind: only with --weights naming an official .pth checkpoint")
    run = Path(out)
    if not resume and (run / "latest").exists():
        raise InputError(f"--out: {out} already holds a run; use --resume or another --out")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    import torch

    check_device(device)  # before anything is written to RUN/
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() and device != "cpu" else "gloo")
    from orchardgen.train.da2 import checkpoint_kind as kind_for_pth
    from orchardgen.train.loop import train

    try:
        with kind_for_pth(checkpoint_kind):
            s = train(data, cfg, run, weights=weights, resume=resume, max_steps=max_steps, device=device)
    finally:
        if world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        m = s["record"]["model_info"]
        best = "none" if s["best_value"] is None else f"{s['best_value']:.4f} (epoch {s['best_epoch']})"
        click.echo(f"{s['stopped']}: {s['step']} steps, {s['epoch']} epochs; best validation"
                   f" {s['select']} {best};"
                   f" {s['trainable_parameters']:,}/{s['parameters']:,} parameters trained; model"
                   f" {'pretrained' if m.get('pretrained') else 'NOT pretrained (random init)'}: {m['source']}")
        wrote = [run / "latest"] if s["stopped"] == "sigterm" else [run / "best", run / "latest", run / "epochs.jsonl"]
        click.echo(f"wrote {', '.join(map(str, wrote))}")
        log.debug(json.dumps(s["history"]))
    if s["stopped"] == "sigterm":
        raise SystemExit(EXIT_RESUMABLE)
