"""``orchardgen selfsup``: self-supervised depth from image sequences (depth + pose networks, view synthesis)."""

from __future__ import annotations

from pathlib import Path

import click

from orchardgen.commands import group as command_group
from orchardgen.commands.types import count, data_argument, from_field, parse_size, torch_device, torch_device_option
from orchardgen.config import choices_of, override
from orchardgen.errors import InputError
from orchardgen.selfsup.config import SelfsupConfig
from orchardgen.vocab import EXIT_RESUMABLE



@command_group("selfsup")
def group() -> None:
    """Self-supervised depth: train, predict.

    Depth from image sequences: train on photometric consistency, predict a prediction set."""


def _default(name: str) -> str:
    return f"[default: {getattr(SelfsupConfig, name)}, or --config's]"


def _size(text):
    return parse_size(text, "192x112")


@group.command("train")
@data_argument
@click.option("--out", required=True, help="Run directory.")
@click.option("--config", "config_path",
              help="A configuration (configs/selfsup_default.toml documents every key); options override it.")
@click.option("--poses", type=click.Choice(choices_of(SelfsupConfig, "poses")),
              help="predicted (pose network) or gt (rendered poses, metric). " + _default("poses"))
@click.option("--cmoga/--no-cmoga", default=None, help="CMOGA blocks in the encoder. " + _default("cmoga"))
@click.option("--size", help=f"Working size WxH, multiples of 16. [default: {SelfsupConfig.width}x"
              f"{SelfsupConfig.height}, or --config's]")
@click.option("--camera-set", "camera_sets", multiple=True, help="Camera sets that form sequences (repeat; default:"
              " every set, or --config's).")
@click.option("--epochs", type=from_field(SelfsupConfig, "epochs"), help=_default("epochs"))
@click.option("--batch", type=from_field(SelfsupConfig, "batch"), help=_default("batch"))
@click.option("--lr", type=from_field(SelfsupConfig, "lr"), help=_default("lr"))
@click.option("--seed", type=from_field(SelfsupConfig, "seed"), help=_default("seed"))
@click.option("--resume", is_flag=True, help="Continue from RUN/latest (optimizer, schedule position, RNG).")
@click.option("--max-steps", type=count(1), help="Stop after this many steps (with a latest checkpoint).")
@torch_device_option
def train_cmd(data, out, config_path, poses, cmoga, size, camera_sets, epochs, batch, lr, seed, resume, max_steps,
              device) -> None:
    """Train depth and pose networks by view synthesis (photometric loss with per-pixel minimum and auto-mask,
    edge-aware smoothness; AdamW, cosine schedule); validation scores depth against the rendered ground truth
    (AbsRel unscaled and median-scaled) and poses (ATE/RPE). Writes best/, latest/ (every epoch), summary.json;
    early stopping after `patience` epochs. On SIGTERM it saves latest/ and exits with status 75: rerun with --resume."""
    from orchardgen.dataset import manifest
    from orchardgen.selfsup import config as configs

    manifest.load(data)
    cfg = configs.load(config_path) if config_path else SelfsupConfig()
    w, h = _size(size)
    cfg = override(cfg, {"poses": ("--poses", poses), "cmoga": ("--cmoga", cmoga), "width": ("--size", w),
                         "height": ("--size", h), "camera_sets": ("--camera-set", camera_sets or None),
                         "epochs": ("--epochs", epochs), "batch": ("--batch", batch), "lr": ("--lr", lr),
                         "seed": ("--seed", seed)})
    if cfg.width % 16 or cfg.height % 16:
        raise InputError(f"--size: must be multiples of 16, got {cfg.width}x{cfg.height}")
    cfg.check()
    run = Path(out)
    if not resume and (run / "latest").exists():
        raise InputError(f"--out: {out} already holds a run; use --resume or another --out")
    from orchardgen import dataset
    from orchardgen.selfsup.train import train

    configs.check_dataset(cfg, dataset.open(data), config_path or "selfsup train")

    s = train(data, cfg, out, resume=resume, max_steps=max_steps, device=torch_device(device))
    f, i = s["record"]["final"], s["record"]["initial"]
    if f and i:
        key = "abs_rel" if cfg.poses == "gt" else "abs_rel_median"
        what = "AbsRel" if cfg.poses == "gt" else "median-scaled AbsRel"
        click.echo(f"validation {cfg.score_mask} {what}: {i[key]:.4f} before, {f[key]:.4f} after"
                   f" (unscaled {f['abs_rel']:.4f}, median-scaled {f['abs_rel_median']:.4f})")
        if "pose" in f:
            p = f["pose"]
            click.echo(f"validation poses: ATE {p['ate_m']:.4f} m (scale-aligned), RPE {p['rpe_trans_m']:.4f} m,"
                       f" {p['rpe_rot_deg']:.3f} deg over {p['steps']} steps")
    n = s["record"]["parameters"]
    click.echo(f"{s['stopped']}: {s['step']} steps, depth {n['depth']:,} + pose {n['pose']:,} parameters; wrote {out}")
    if s["stopped"] == "sigterm":
        raise SystemExit(EXIT_RESUMABLE)


@group.command("predict")
@data_argument
@click.option("--run", "run_dir", metavar="RUN", required=True, help="A selfsup training run.")
@click.option("--name", required=True, help="Name of the new prediction set.")
@click.option("--split", help="Only this split.")
@click.option("--scale", type=click.Choice(["none", "median"]), default="none", show_default=True,
              help="median: each frame × median(GT)/median(prediction), the monocular protocol (reads the GT).")
@torch_device_option
def predict_cmd(data, run_dir, name, split, scale, device) -> None:
    """Depth of every frame as a metric prediction set (for eval); with predicted poses the set records the
    sequences' pose error (ATE/RPE) in its predictions.json."""
    from orchardgen.dataset import manifest
    from orchardgen.selfsup.predict import predict

    manifest.load(data)
    doc = predict(run_dir, data, name, split, scale, torch_device(device))
    click.echo(f"wrote prediction set {name}: {doc['frames']} frames")
    p = doc.get("pose_error")
    if p:
        click.echo(f"poses: ATE {p['ate_m']:.4f} m (scale-aligned; rigid {p['ate_unscaled_m']:.4f} m), RPE"
                   f" {p['rpe_trans_m']:.4f} m (unscaled {p['rpe_trans_unscaled_m']:.4f} m), {p['rpe_rot_deg']:.3f}"
                   f" deg, over {p['sequences']} sequences, {p['steps']} steps")
