"""``orchardgen da2``: fine-tune Depth Anything V2 on a dataset (``train``) and predict with a run (``predict``)."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import click

from orchardgen.commands import group as command_group
from orchardgen.commands.infer import predict, run_options
from orchardgen.commands.types import count, data_argument, from_field, torch_device, torch_device_option
from orchardgen.errors import InputError
from orchardgen.vocab import EXIT_RESUMABLE
from orchardgen.train.config import TrainConfig

log = logging.getLogger("orchardgen.train")


@command_group("da2")
def group() -> None:
    """Depth Anything V2: fine-tune, predict.

    `da2 train` fine-tunes DA2 (or a tiny random model) on a dataset; `da2 predict` writes a training
    run's depth as a prediction set."""


@group.command("train")
@data_argument
@click.option("--config", "config_path", help="A training configuration (configs/train_default.toml documents every"
              " key) [default: the built-in values, those of that file]")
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
@torch_device_option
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
    cfg = configs.with_split(configs.load(config_path) if config_path else TrainConfig(), split_seed, split_trees,
                             val_fraction)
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

    device = torch_device(device)  # before anything is written to RUN/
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


@group.command("predict")
@data_argument
@click.option("--run", "run_dir", metavar="RUN", required=True, help="A da2 train run directory (its best checkpoint).")
@run_options
def predict_cmd(data, run_dir, name, input_size, split, device, split_seed, split_trees, val_fraction) -> None:
    """Whole-frame inference of a DA2 training run into a prediction set (for calibrate and eval)."""
    predict(data, name, None, None, run_dir, input_size, None, None, split, device, split_seed, split_trees,
            val_fraction)
