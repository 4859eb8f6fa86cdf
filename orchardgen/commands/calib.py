"""``orchardgen predictions`` (every producer of a prediction set, and ``predictions eval``) and ``calibrate`` (``sweep``,
``fit``, ``anchors``): the calibration study."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import click

from orchardgen.commands import group as command_group
from orchardgen.commands.types import FiniteFloat, data_argument, jobs_option, split_options
from orchardgen.documents.parts import MAX_EROSION, mask_names

log = logging.getLogger("orchardgen.calib")
MASKS = click.Choice(list(mask_names()))


def _scoring(floor, depth_kind, train_split, val_split, jobs, split_seed, split_trees, val_fraction):
    """The options every calibration command shares, as :class:`orchardgen.calib.run.Scoring`."""
    from orchardgen.calib.run import Scoring
    from orchardgen.splits import SplitDraw

    return Scoring(floor=floor, depth_kind=depth_kind, train_split=train_split, val_split=val_split, jobs=jobs,
                   split=SplitDraw(split_seed, split_trees, val_fraction))


def preprocessing_options(f):
    f = click.option("--winsor", default="0,100", show_default=True, help="Per-frame winsorisation LO,HI percent.")(f)
    f = click.option("--erosion", type=click.IntRange(0, MAX_EROSION), default=0, show_default=True,
                     help="Mask erosion radius (px).")(f)
    f = click.option("--min-gt-std", type=FiniteFloat(lo=0, hi=1000), default=0.0, show_default=True,
                     help="Leave out frames whose masked GT depth std (m) is below this.")(f)
    return f


def scoring_options(f):
    """--floor and --depth-kind: how invalid depths are scored and which depth kind is compared."""
    f = click.option("--depth-kind", type=click.Choice(["planar", "range"]), default=None,
                     help="Compare this depth kind: range (fisheye) frames converted to planar z, or planar z to"
                          " range. Default: planar pinhole frames only (others are refused).")(f)
    f = click.option("--floor", type=FiniteFloat(lo=0, lo_open=True, hi=1000), default=1e-3, show_default=True,
                     help="Metres: a calibrated depth <= 0 or non-finite is scored here, and counted.")(f)
    return f


# ---------------------------------------------------------------------------------------- predictions

@click.command("import")
@data_argument
@click.option("--name", required=True, help="Name of the new prediction set.")
@click.option("--from", "from_dir", required=True, help="Folder with one prediction file per frame.")
@click.option("--pattern", default="{frame_id}.npy", show_default=True,
              help="File name per frame (.npy .npz .tif .tiff .png .exr); fields {frame_id} {tree_id} {split}"
                   " {material} {camera_set} {shot} {view}.")
@click.option("--kind", type=click.Choice(["metric", "relative", "disparity"]), default="metric", show_default=True)
@click.option("--scale", type=FiniteFloat(lo=-1e6, hi=1e6, nonzero=True),
              help="Multiply values by this (required for 16-bit PNG, e.g. 0.001 for millimetres).")
@click.option("--key", help="The array of an .npz file (default: its only array, or 'depth') or the channel of an EXR.")
@click.option("--focal-divisor", type=FiniteFloat(lo=1e-6, hi=1e6, nonzero=True),
              help="Multiply each map by fx / D (fx: the frame's focal length in pixels at the map's width);"
                   " 300 for DA3 Metric's output.")
def import_cmd(data, name, from_dir, pattern, kind, scale, key, focal_divisor) -> None:
    """Import depth maps from other models (.npy, .npz, float TIFF, 16-bit PNG, EXR); missing and extra frames are
    reported."""
    from orchardgen.depth.importers import import_dir

    doc = import_dir(data, name, from_dir, pattern, kind, scale, key=key, focal_divisor=focal_divisor)
    click.echo(f"imported {doc['frames']} frames as {name} ({kind}); {len(doc['missing'])} dataset frames without a"
               f" file, {len(doc['extra'])} files without a dataset frame")


@click.command("list")
@data_argument
def list_cmd(data) -> None:
    """Prediction sets of a dataset."""
    from orchardgen.depth.predictions import list_sets

    for name, doc in list_sets(data):
        click.echo(f"{name:24s} {doc['kind']:10s} {doc['frames']:6d} frames  {json.dumps(doc.get('source'))[:80]}")


# ---------------------------------------------------------------------------------------- calibrate

@click.command("fit")
@data_argument
@click.option("--pred", required=True, help="Prediction set name.")
@click.option("--mask", type=MASKS, default="trunk", show_default=True)
@click.option("--space", type=click.Choice(["depth", "inverse"]), default="depth", show_default=True)
@preprocessing_options
@scoring_options
@click.option("--best", "best_path", help="best.json of `calibrate sweep`: fit with its space and preprocessing"
                                          " (in place of --space, --winsor, --erosion, --min-gt-std).")
@click.option("--train-split", default="train", show_default=True)
@click.option("--val-split", default="val", show_default=True)
@jobs_option("each reduces a share of the shards")
@split_options("calib.json (split_draw)")
@click.option("--out", required=True, help="calib.json to write.")
def fit_cmd(data, pred, mask, space, winsor, erosion, min_gt_std, floor, depth_kind, best_path, train_split,
            val_split, jobs, split_seed, split_trees, val_fraction, out) -> None:
    """Fit global, per-shot and per-tree α, β on train trees; score on validation trees. --best takes the space
    and preprocessing of a calibrate sweep's best.json."""
    from orchardgen.calib.run import FitJob, preprocessing
    from orchardgen.depth import by_part

    cal = FitJob(data, pred, out, mask, space, preprocessing(winsor, erosion, min_gt_std), best_path,
                 _scoring(floor, depth_kind, train_split, val_split, jobs, split_seed, split_trees,
                          val_fraction)).run()
    doc = cal.to_json()
    g = doc["global"]
    fr = doc["frames"]
    click.echo(f"global: alpha {g['alpha']:.6g} beta {g['beta']:.6g} (n {g['n']:.0f}); train RMSE {_rm(g, 'train')},"
               f" validation RMSE {_rm(g, 'val')}")
    click.echo(f"per shot: {len(doc['per_shot']['shots'])} fits; train RMSE {_rm(doc['per_shot'], 'train')},"
               f" validation RMSE {_rm(doc['per_shot'], 'val')}")
    click.echo(f"per tree: {len(doc['per_tree']['trees'])} fits (analysis only: {doc['per_tree']['note']})")
    click.echo(f"invalid: {_invalid(g, 'val', doc['floor_m'])} (global fit);"
               f" {doc['fit_pixels']['left_out_non_finite']} train pixels with a non-finite prediction left out of"
               " the fit")
    click.echo(f"cut points ({doc['cut_point_depth_error']['split']}, global fit): "
               + by_part.line(doc["cut_point_depth_error"]["global"]))
    if fr["missing_prediction"]:
        log.warning(f"{fr['missing_prediction']} frames have no prediction in {pred}")
    click.echo(f"wrote {out}")


def _m(v):
    return "n/a" if v is None else f"{v:.4f} m"


def _rm(d: dict, prefix: str) -> str:
    """'0.0123 m per image (pooled 0.0130 m)' of a report's ``prefix_rmse_*`` keys."""
    return f"{_m(d.get(prefix + '_rmse_per_image'))} per image (pooled {_m(d.get(prefix + '_rmse_pooled'))})"


def _invalid(d: dict, prefix: str, floor: float) -> str:
    return (f"{d[prefix + '_invalid_pixels']} of {d[prefix + '_pixels']} {'validation' if prefix == 'val' else prefix}"
            f" pixels ({100 * d[prefix + '_invalid_fraction']:.3g} %) scored at the {1000 * floor:g} mm floor")


@click.command("calibrate")
@data_argument
@click.option("--calib", "calib_path", required=True, help="calib.json from `calibrate fit`.")
@click.option("--pred", required=True, help="Prediction set to calibrate.")
@click.option("--name", required=True, help="Name of the new (metric) prediction set.")
@click.option("--granularity", type=click.Choice(["global", "per_shot"]), default="global", show_default=True)
@click.option("--force", is_flag=True, help="Use the calibration even if it was fitted on another dataset or"
                                            " prediction set (a warning instead of an error).")
def apply_cmd(data, calib_path, pred, name, granularity, force) -> None:
    """Write a calibrated copy of a prediction set (its provenance checked first)."""
    from orchardgen.calib.run import ApplyJob

    doc = ApplyJob(data, calib_path, pred, name, granularity, force).run()
    c = doc["calibration"]
    click.echo(f"wrote prediction set {name} ({doc['frames']} frames, metric); invalid: {c['invalid_pixels']} of"
               f" {c['pixels']} pixels ({100 * c['invalid_fraction']:.3g} %) have no positive calibrated depth"
               " (stored as NaN; eval scores them at its floor)")


@click.command("sweep")
@data_argument
@click.option("--pred", required=True)
@click.option("--mask", type=MASKS, default="trunk", show_default=True)
@click.option("--winsor", "winsors", default="0,100;1,99;2,98;3,97;5,95;10,90", show_default=True)
@click.option("--erosion", "erosions", default="0,1,2,3,5,10", show_default=True)
@click.option("--min-gt-std", "stds", default="0,0.02,0.05,0.10,0.25", show_default=True)
@click.option("--spaces", default="depth,inverse", show_default=True)
@scoring_options
@click.option("--train-split", default="train", show_default=True)
@click.option("--val-split", default="val", show_default=True)
@jobs_option("each reduces a share of the shards")
@split_options("best.json (split_draw)")
@click.option("--out", required=True, help="Output directory: sweep.csv, best.json, summary.txt.")
def sweep_cmd(data, pred, mask, winsors, erosions, stds, spaces, floor, depth_kind, train_split, val_split, jobs,
              split_seed, split_trees, val_fraction, out) -> None:
    """The preprocessing grid (paper §2.3): validation RMSE of every configuration, in one read of the data."""
    from orchardgen.calib import run

    o = Path(out)
    job = run.SweepJob(data, pred, out, mask, run.pairs(winsors, "--winsor"),
                       run.numbers(erosions, "--erosion", int, MAX_EROSION), run.numbers(stds, "--min-gt-std"),
                       run.spaces(spaces), _scoring(floor, depth_kind, train_split, val_split, jobs, split_seed,
                                                    split_trees, val_fraction))
    _, text, n = job.run()
    click.echo(text, nl=False)
    click.echo(f"wrote {o / 'sweep.csv'} ({n} configurations), {o / 'best.json'}, {o / 'summary.txt'}")


@click.command("anchors")
@data_argument
@click.option("--pred", required=True)
@click.option("--mask", type=MASKS, default=None, help="Mask to fit and score on  [default: the --best sweep's, else trunk]")
@click.option("--space", type=click.Choice(["depth", "inverse"]), default="depth", show_default=True)
@preprocessing_options
@scoring_options
@click.option("--best", "best_path", help="best.json of `calibrate sweep`: use its configuration and mask (its"
                                          " provenance checked).")
@click.option("--force", is_flag=True, help="Use --best even if it was made from another dataset or prediction set.")
@click.option("--box-depth", type=click.Choice(["gt", "geometry"]), default="gt", show_default=True,
              help="Box depth from ground truth, or from its known size and pose (no ground truth).")
@click.option("--lambdas", default="0,1e-5,1e-4,0.005,0.05,0.1,0.25,1,2", show_default=True)
@click.option("--camera-set", "camera_sets", multiple=True, help="Only these camera sets (repeatable), with"
              " position ranges too (cam[0:4]).")
@click.option("--train-split", default="train", show_default=True)
@click.option("--val-split", default="val", show_default=True)
@jobs_option("each reduces a share of the shards")
@split_options("the output JSON (split_draw)")
@click.option("--out", required=True, help="Output JSON; a Table-3-like summary goes beside it (.txt).")
def anchors_cmd(data, pred, mask, space, winsor, erosion, min_gt_std, floor, depth_kind, best_path, force, box_depth,
               lambdas, camera_sets, train_split, val_split, jobs, split_seed, split_trees, val_fraction, out) -> None:
    """Base, fix β, fix α, per-shot α and the λ-merged sweep, scored on validation trunk pixels."""
    from orchardgen.calib import run

    _, text = run.AnchorJob(data, pred, out, mask, space, run.preprocessing(winsor, erosion, min_gt_std), best_path,
                            force, box_depth, run.numbers(lambdas, "--lambdas"), tuple(camera_sets),
                            _scoring(floor, depth_kind, train_split, val_split, jobs, split_seed, split_trees,
                                     val_fraction)).run()
    click.echo(text, nl=False)
    click.echo(f"wrote {out}")


# ---------------------------------------------------------------------------------------- eval

@click.command("eval")
@data_argument
@click.option("--pred", required=True, help="A metric prediction set.")
@click.option("--against", help="A second metric set: both are scored on the frames they share only.")
@click.option("--mask", type=MASKS, default="trunk", show_default=True)
@click.option("--range", "depth_range", nargs=2, type=FiniteFloat(lo=0, hi=1000), default=(0.01, 20.0), show_default=True,
              help="GT depth range MIN MAX (m).")
@scoring_options
@click.option("--split", default="val", show_default=True)
@jobs_option("each reduces a share of the shards")
@split_options("the output JSON (split_draw); --split is then train or val")
@click.option("--out", help="JSON to write (default DATA/predictions/PRED/eval_<split>_<mask>.json, with --split-seed"
                            " eval_<split>_s<SEED>_<mask>.json, with --against ..._vs_<AGAINST>.json); plots beside"
                            " it.")
@click.option("--plots/--no-plots", default=True, show_default=True)
@click.option("--by", "by", type=click.Choice(["part", "diameter"]), multiple=True,
              help="Also RMSE per tree part class or per diameter bin, and the cut-point depth error (repeatable).")
def eval_cmd(data, pred, against, mask, depth_range, floor, depth_kind, split, jobs, split_seed, split_trees,
             val_fraction, out, plots, by) -> None:
    """AbsRel, SqRel, RMSE, RMSE log, log10, SiLog, δ1–δ3, R²: pooled, per image, median-scaled."""
    from orchardgen.calib.run import EvalJob

    job = EvalJob(data, pred, out, against, mask, tuple(depth_range), split, plots, tuple(by),
                  _scoring(floor, depth_kind, "train", "val", jobs, split_seed, split_trees, val_fraction))
    rep, text, path = job.run()
    click.echo(text, nl=False)
    click.echo(f"wrote {path}" + (f" and {', '.join(rep.plots)}" if plots else ""))


# ---------------------------------------------------------------------------------------- the groups

@command_group("predictions")
def predictions_group() -> None:
    """Make, calibrate and score prediction sets.

    Prediction sets live beside a dataset (DATA/predictions/NAME/): infer and tile run a model, import
    reads other models' files, sensor simulates a stereo or ToF camera, calibrate applies a calib.json,
    eval scores a set against the ground truth."""


@command_group("calibrate")
def calibrate_group() -> None:
    """Calibration D_gt ≈ α·D_pred + β: sweep, fit, anchors.

    Streaming least squares (or in inverse depth) of a prediction set against the ground truth;
    `predictions calibrate` applies the calib.json that `calibrate fit` writes."""


def _assemble() -> None:
    from orchardgen.commands import infer, sensors

    for cmd in (list_cmd, infer.infer_cmd, infer.tile_cmd, import_cmd, sensors.sensor_cmd, apply_cmd, eval_cmd):
        predictions_group.add_command(cmd)
    for cmd in (sweep_cmd, fit_cmd, anchors_cmd):
        calibrate_group.add_command(cmd)


_assemble()
