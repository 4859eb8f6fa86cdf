"""``orchardgen refine``: multi-view depth refinement over stereo groups."""

from __future__ import annotations

import click

from orchardgen.commands import group as command_group
from orchardgen.commands.types import count, data_argument, from_field, parse_size, split_options, torch_device, \
    torch_device_option
from orchardgen.config import choices_of, override
from orchardgen.errors import InputError
from orchardgen.refine.config import RefineConfig
from orchardgen.vocab import EXIT_RESUMABLE

SCORE_AT_HELP = ("working: at the working size against nearest-resized ground truth (the seed's protocol); full:"
                 " at the frame's resolution, the refined map upsampled by nearest neighbour.")


@command_group("refine")
def group() -> None:
    """Multi-view refiners: train, predict, sweep.

    Refine a prediction set with stereo / multi-view groups (shared-CNN U-Net or frozen-DINOv2 RGB-D)."""


def _default(name: str) -> str:
    return f"[default: {getattr(RefineConfig, name)}, or --config's]"


def _config(config_path, pred, calib=None) -> RefineConfig:
    """The configuration file (every key optional), or the defaults."""
    if config_path is None:
        return RefineConfig(pred=pred, calib=calib)
    from orchardgen.refine import config as configs

    return configs.load(config_path, pred, calib)


def _draw(split_seed, split_trees, val_fraction) -> dict:
    return {"split_seed": split_seed, "split_trees": split_trees, "val_fraction": val_fraction}


def _size(text):
    return parse_size(text, "224x168")


ARCH_HELP = ("compact: the small U-Nets; paper: the seed's (BatchNorm, bilinear up, fusion V·C → C, tapped DINOv2"
             " layers and a depth side branch; the paper's base 64, levels 4).")
CONFIG_HELP = "A refiner configuration (configs/refine_default.toml documents every key); options override it."


@group.command("train")
@data_argument
@click.option("--pred", required=True, help="Input depth: a (metric) prediction set.")
@click.option("--out", required=True, help="Run directory.")
@click.option("--config", "config_path", help=CONFIG_HELP)
@click.option("--model", type=click.Choice(choices_of(RefineConfig, "model")), help=_default("model"))
@click.option("--arch", type=click.Choice(choices_of(RefineConfig, "arch")), help=ARCH_HELP + " " + _default("arch"))
@click.option("--inputs", type=click.Choice(choices_of(RefineConfig, "inputs")), help=_default("inputs"))
@click.option("--pairs", type=from_field(RefineConfig, "pairs"), help=_default("pairs"))
@click.option("--fusion/--no-fusion", default=None, help=_default("fusion"))
@click.option("--residual", type=from_field(RefineConfig, "residual"), help="0: positive output; r: input + r·tanh. " + _default("residual"))
@click.option("--size", help="Working size WxH (multiples of 2**levels: 8 by default, 16 for the paper's four"
              " levels; and of 14 for dino). [default: "
              f"{RefineConfig.width}x{RefineConfig.height}, or --config's]")
@click.option("--dino", help="tiny (random) or a local Dinov2 model directory. " + _default("dino"))
@click.option("--target", type=click.Choice(choices_of(RefineConfig, "target")), help=_default("target"))
@click.option("--epochs", type=from_field(RefineConfig, "epochs"), help=_default("epochs"))
@click.option("--patience", type=from_field(RefineConfig, "patience"), help=_default("patience"))
@click.option("--lr", type=from_field(RefineConfig, "lr"), help=_default("lr"))
@click.option("--seed", type=from_field(RefineConfig, "seed"), help=_default("seed"))
@click.option("--calib", help="calib.json (calibrate fit) to apply to the input depth first; its provenance (dataset,"
              " prediction set) is checked.")
@click.option("--force", is_flag=True, help="Use a --calib made from another dataset or prediction set (warning).")
@click.option("--score-at", type=click.Choice(choices_of(RefineConfig, "score_at")),
              help=SCORE_AT_HELP + " " + _default("score_at"))
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest/ exactly.")
@click.option("--overwrite", is_flag=True, help="Replace the run in --out (its files are removed first).")
@click.option("--max-steps", type=count(1))
@split_options("RUN/run_config.json and RUN/summary.json (split_draw); --resume keeps the run's")
@torch_device_option
def train_cmd(data, pred, out, config_path, model, arch, inputs, pairs, fusion, residual, size, dino, target, epochs,
              patience, lr, seed, calib, force, score_at, resume, overwrite, max_steps, split_seed, split_trees,
              val_fraction, device) -> None:
    """Train a refiner (SiLog summed over the views; Adam or AdamW with warm-up, clipping, early stopping).
    The trainable and frozen parameter counts are printed when it starts and kept in RUN/run_config.json.

    best/ is the epoch with the lowest validation `select` (default rmse: RMSE over the target
    mask, per view then averaged, scored as --score-at says). latest/ is saved at every epoch's end and every
    checkpoint_every steps. On SIGTERM (SLURM's warning before a kill) the run saves latest/ at the end of
    the current step and exits with status 75 (EX_TEMPFAIL): rerun with --resume. An --out that already
    holds a run is refused unless --resume or --overwrite.
    """
    from orchardgen.dataset import manifest
    from orchardgen.depth.predictions import PredictionSet
    from orchardgen.refine import train as refine_train

    if resume and overwrite:
        raise InputError("--overwrite: not with --resume")
    w, h = _size(size)
    cfg = override(_config(config_path, pred, calib), {
        "model": ("--model", model), "arch": ("--arch", arch), "inputs": ("--inputs", inputs), "pairs": ("--pairs", pairs),
        "fusion": ("--fusion", fusion), "residual": ("--residual", residual), "width": ("--size", w),
        "height": ("--size", h), "dino": ("--dino", dino), "target": ("--target", target),
        "epochs": ("--epochs", epochs), "patience": ("--patience", patience), "lr": ("--lr", lr),
        "seed": ("--seed", seed), "score_at": ("--score-at", score_at)})
    manifest.load(data)
    PredictionSet(data, pred)
    cfg.check()
    if cfg.calibration() is not None:  # checked before an old run is removed
        from orchardgen.depth.provenance import check_provenance

        check_provenance(cfg.calib_doc(), data, pred, force, where=f"--calib: {cfg.calib}")
    device = torch_device(device)  # before an old run is removed
    if overwrite:
        refine_train.clear_run(out)
    s = refine_train.train(data, cfg, out, resume=resume, max_steps=max_steps,
                           split_draw=_draw(split_seed, split_trees, val_fraction), device=device)
    best = s["best_value"]
    best = "none" if best is None else f"{best:.4f} (epoch {s['best_epoch']})"
    click.echo(f"{s['stopped']}: {s['step']} steps; best validation {s['select']} {best}"
               f" ({s['record']['score_at']} size); {s['trainable_parameters']:,} trainable parameters"
               f" ({s['record']['frozen_parameters']:,} frozen); wrote {out}")
    if s["stopped"] == "sigterm":
        raise SystemExit(EXIT_RESUMABLE)


@group.command("predict")
@data_argument
@click.option("--run", "run_dir", metavar="RUN", required=True)
@click.option("--name", required=True, help="Name of the new prediction set.")
@click.option("--split", help="Only this split.")
@click.option("--score-at", type=click.Choice(choices_of(RefineConfig, "score_at")),
              help=SCORE_AT_HELP + " [default: the run's]")
@click.option("--force", is_flag=True, help="Use the run's calib.json even if made from another dataset or"
              " prediction set (warning).")
@split_options("the set's source (split_draw); default: the run's own split")
@torch_device_option
def predict_cmd(data, run_dir, name, split, score_at, force, split_seed, split_trees, val_fraction, device) -> None:
    """Refined depth of every view that has a stereo group, as a prediction set (for eval), at the frames'
    size (nearest upsampling); reports each split's RMSE on the run's target mask (--score-at). A run
    trained with --calib applies it again, its provenance checked against DATA."""
    from orchardgen.refine.train import predict, run_config

    cfg = run_config(run_dir)
    if cfg.calibration() is not None:
        from orchardgen.depth.provenance import check_provenance

        check_provenance(cfg.calib_doc(), data, cfg.pred, force, where=f"--run: {run_dir}: calib {cfg.calib}")
    doc = predict(run_dir, data, name, split, score_at, _draw(split_seed, split_trees, val_fraction),
                  torch_device(device))
    click.echo(f"wrote prediction set {name}: {doc['frames']} frames")
    for sp, r in doc["refine_score"].items():
        if not r["frames"]:
            continue
        click.echo(f"{sp}: RMSE {r['mask']} per view {r['rmse_per_view']:.4f} m, pooled {r['rmse_pooled']:.4f} m"
                   f" ({r['frames']} views at {'working size' if r['score_at'] == 'working' else 'full resolution'});"
                   f" invalid {r['invalid_pixels']}/{r['pixels']} ({r['invalid_fraction']:.2%})")


def _list(text, cast, what):
    if text is None:
        return None
    try:
        return tuple(cast(v.strip()) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"{what}: must be a comma-separated list, got {text!r}") from None


@group.command("sweep")
@data_argument
@click.option("--pred", required=True)
@click.option("--out", required=True, help="Directory for runs, sweep.csv, sweep.json and table.md.")
@click.option("--config", "config_path", help=CONFIG_HELP + " The grid's axes replace its values.")
@click.option("--models", help="e.g. cnn,dino " + _default("model"))
@click.option("--arch", type=click.Choice(choices_of(RefineConfig, "arch")), help=ARCH_HELP + " " + _default("arch"))
@click.option("--inputs", help="e.g. rgbd,depth " + _default("inputs"))
@click.option("--pairs", help="e.g. 1,2 " + _default("pairs"))
@click.option("--fusion", "fusions", help="on, off or on,off [default: on, or --config's]")
@click.option("--seeds", help="e.g. 0,1,2 " + _default("seed"))
@click.option("--epochs", type=from_field(RefineConfig, "epochs"), help=_default("epochs"))
@click.option("--patience", type=from_field(RefineConfig, "patience"), help=_default("patience"))
@click.option("--lr", type=from_field(RefineConfig, "lr"), help=_default("lr"))
@click.option("--size", help=f"[default: {RefineConfig.width}x{RefineConfig.height}, or --config's]")
@click.option("--dino", help="tiny (random: the table says NOT PRETRAINED) or a local Dinov2 model directory. "
              + _default("dino"))
@click.option("--calib", help="calib.json (calibrate fit) applied to every run's input depth; its provenance is"
              " checked.")
@click.option("--force", is_flag=True, help="Use a --calib made from another dataset or prediction set (warning).")
@click.option("--target", type=click.Choice(choices_of(RefineConfig, "target")),
              help="Training target and scored mask (as refine train --target). " + _default("target"))
@click.option("--score-at", type=click.Choice(choices_of(RefineConfig, "score_at")),
              help=SCORE_AT_HELP + " " + _default("score_at"))
@click.option("--resume", is_flag=True, help="Continue a killed sweep: runs with a latest/ resume, finished ones"
              " only predict again.")
@click.option("--overwrite", is_flag=True, help="Replace the sweep's runs.")
@split_options("every run and sweep.json's rows (split_draw)")
@torch_device_option
def sweep_cmd(data, pred, out, config_path, models, arch, inputs, pairs, fusions, seeds, epochs, patience, lr, size,
              dino, calib, force, target, score_at, resume, overwrite, split_seed, split_trees, val_fraction,
              device) -> None:
    """The ablation grid over seeds: validation RMSE per view and pooled per configuration (like the paper's
    Table 15). --arch, --lr, --epochs, --patience, --size, --dino and --calib reach every run (its
    run_config.json); a grid with a DINOv2 refiner on the tiny random encoder says NOT PRETRAINED in its table.
    A SIGTERM saves the running run and exits with status 75: rerun with --resume."""
    import logging
    from pathlib import Path

    from orchardgen.refine import sweep as sweeps

    if resume and overwrite:
        raise InputError("--overwrite: not with --resume")
    w, h = _size(size)
    base = override(_config(config_path, pred, calib), {
        "arch": ("--arch", arch), "epochs": ("--epochs", epochs), "patience": ("--patience", patience),
        "lr": ("--lr", lr), "width": ("--size", w), "height": ("--size", h), "dino": ("--dino", dino),
        "target": ("--target", target), "score_at": ("--score-at", score_at)})
    if base.calibration() is not None:  # checked before any run is trained or removed
        from orchardgen.depth.provenance import check_provenance

        check_provenance(base.calib_doc(), data, pred, force, where=f"--calib: {base.calib}")
    fus = None
    if fusions is not None:
        fus = []
        for f in _list(fusions, str, "--fusion"):
            if f not in ("on", "off"):
                raise InputError(f"--fusion: each value must be on or off, got {f!r}")
            fus.append(f == "on")
    axes = {"model": ("--models", _list(models, str, "--models")), "inputs": ("--inputs", _list(inputs, str, "--inputs")),
            "pairs": ("--pairs", _list(pairs, int, "--pairs")), "seed": ("--seeds", _list(seeds, int, "--seeds"))}
    for name, (option, values) in axes.items():  # each value checked like the configuration's own
        for v in values or ():
            override(base, {name: (option, v)})
    from dataclasses import replace

    for m in axes["model"][1] or (base.model,):  # the size rules of every model of the grid, before any run
        replace(base, model=m).check()
    try:
        rows = sweeps.sweep(data, out, base, axes["model"][1], axes["inputs"][1], axes["pairs"][1],
                            tuple(fus) if fus else None, axes["seed"][1], resume=resume, overwrite=overwrite,
                            split_draw=_draw(split_seed, split_trees, val_fraction), device=torch_device(device))
    except sweeps.StoppedBySignal as stop:
        logging.getLogger("orchardgen.refine").warning(str(stop))
        raise SystemExit(EXIT_RESUMABLE) from None
    click.echo((Path(out) / "table.md").read_text(), nl=False)
    click.echo(f"wrote {len(rows)} configurations to {out}")
