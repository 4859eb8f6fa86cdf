"""``orchardgen predictions infer`` and ``predictions tile``: run a depth predictor over a dataset into a prediction
set (``da2 predict`` shares the frame loop and its options)."""

from __future__ import annotations

import logging

import click

from orchardgen.commands.types import FiniteFloat, data_argument, split_options, torch_device_option
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.infer")
#: Largest model input size (pixels of the shorter side; DA2 uses 518): bounded before a model allocates it.
MAX_INPUT_SIZE = 4096


class BatchSize(click.ParamType):
    """``--batch``: an integer >= 1 or ``auto``."""

    name = "INTEGER|auto"

    def convert(self, value, param, ctx):
        if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            return value
        try:
            v = int(str(value).strip())
        except ValueError:
            v = 0
        if v < 1:
            self.fail(f"must be an integer >= 1 or auto, got {value!r}", param, ctx)
        return v


def _stacked(*decorators):
    """One decorator applying ``decorators`` in the order written (the options in that order in --help)."""
    def deco(f):
        for d in reversed(decorators):
            f = d(f)
        return f
    return deco


#: The model: a built-in predictor or weights (``predictions infer`` and ``tile``).
_model_options = _stacked(
    click.option("--predictor", help="Built-in predictor, da2-tiny, or a path to model weights / a training run."),
    click.option("--weights", help="A Depth Anything V2 model directory or an official .pth checkpoint."),
    click.option("--checkpoint-kind", type=click.Choice(["auto", "metric", "relative"]),
                 help="An official .pth: metric or relative (released checkpoints cannot tell; auto reads a"
                      " training-script checkpoint as metric)."),
    click.option("--max-depth", type=FiniteFloat(lo=0, lo_open=True, hi=1000),
                 help="A metric .pth's max depth in metres (sigmoid × max depth; official default 20, vkitti 80)."))
#: The set it writes, the model's input size, the frames it sees and the device (every inference command).
run_options = _stacked(
    click.option("--name", required=True, help="Name of the new prediction set."),
    click.option("--input-size", type=click.IntRange(min=14, max=MAX_INPUT_SIZE), help="Model input size (DA2: 518)."),
    click.option("--split", help="Only this split (default: every frame)."),
    torch_device_option,
    split_options("the set's source (split_draw); --split is then train or val"))


def report(name: str, doc: dict) -> None:
    """The line an inference command ends with."""
    click.echo(f"wrote prediction set {name}: {doc['frames']} frames ({doc['kind']}),"
               f" {doc['seconds_per_frame']:.2f} s per frame")


def predict(data, name, predictor, weights, run, input_size, checkpoint_kind, max_depth, split, device, split_seed,
            split_trees, val_fraction) -> None:
    """Whole-frame inference into prediction set ``name`` (``predictions infer`` and ``da2 predict``)."""
    from orchardgen.commands.types import torch_device
    from orchardgen.depth.infer import PredictJob
    from orchardgen.splits import SplitDraw
    from orchardgen.train import predictors as da2_predictors

    da2_predictors.register()
    doc = PredictJob(data, name, predictor, weights, run, input_size, checkpoint_kind, max_depth, split,
                     torch_device(device), SplitDraw(split_seed, split_trees, val_fraction)).run()
    report(name, doc)


@click.command("tile")
@data_argument
@_model_options
@click.option("--run", help="A DA2 training run directory (its best checkpoint).")
@click.option("--grids", default="4,8", show_default=True, help="Tile grids, coarse to fine.")
@click.option("--overlap", type=FiniteFloat(lo=0.0, hi=1.0, hi_open=True), default=0.5, show_default=True,
              help="Overlap of neighbouring tiles, a fraction of a tile in [0, 1).")
@click.option("--batch", type=BatchSize(), default="16", show_default=True,
              help="Tiles per model call, or auto: the first tiles timed at batch 1 and at 8 on this device, the"
                   " faster kept (never slower than batch 1).")
@click.option("--match", type=click.Choice(["mean_std", "mean", "none"]), default="mean_std", show_default=True,
              help="Match each tile to the base map (mean only keeps a metric model's scale).")
@click.option("--edge-mask", type=click.Choice(["signed", "abs"]), default="signed", show_default=True,
              help="signed: TilingZoeDepth v3's blur − grey (dark structures on light ground); abs: |grey − blur| (a departure).")
@run_options
def tile_cmd(data, predictor, weights, checkpoint_kind, max_depth, run, grids, overlap, batch, match, edge_mask, name,
             input_size, split, device, split_seed, split_trees, val_fraction) -> None:
    """Tiled high-resolution inference (base + tile grids + edge-mask blend), tiles batched."""
    from orchardgen.depth import tiling

    try:
        g = tuple(int(v) for v in grids.split(",") if v.strip())
    except ValueError:
        raise InputError(f"--grids: must be comma-separated integers like 4,8, got {grids!r}") from None
    opt = tiling.TileOptions(grids=g, overlap=overlap, batch=batch, match=match, edge_mask=edge_mask)
    opt.check()
    from orchardgen.depth.infer import load, run_frames
    from orchardgen.train import predictors as da2_predictors

    da2_predictors.register()

    from orchardgen.commands.types import torch_device

    p = load(predictor, weights, run, torch_device(device), input_size, checkpoint_kind, max_depth)
    doc = run_frames(data, name, p, split, lambda rgb: tiling.tiled_predict(rgb, p, opt)["final"],
               {"tiling": {"grids": list(g), "overlap": overlap, "batch": batch, "match": match,
                           "edge_mask": edge_mask}},
               {"split_seed": split_seed, "split_trees": split_trees, "val_fraction": val_fraction})
    if batch == "auto":
        log.info(f"--batch auto chose batch {tiling.chosen_batch(p, batch)}")
    click.echo(f"wrote prediction set {name}: {doc['frames']} frames, {doc['predictor_calls']} model calls"
               f" ({doc['predictor_calls'] / max(doc['frames'], 1):.0f} per frame),"
               f" {doc['seconds_per_frame']:.2f} s per frame")


@click.command("infer")
@data_argument
@_model_options
@run_options
def infer_cmd(data, predictor, weights, checkpoint_kind, max_depth, name, input_size, split, device, split_seed,
              split_trees, val_fraction) -> None:
    """Whole-frame inference of a pretrained or built-in depth model into a prediction set (for calibrate and
    eval); `da2 predict` does the same for a DA2 training run."""
    if (predictor is None) == (weights is None):
        raise InputError("--predictor / --weights: give exactly one of them")
    predict(data, name, predictor, weights, None, input_size, checkpoint_kind, max_depth, split, device, split_seed,
            split_trees, val_fraction)
