"""``orchardgen predictions``, ``calibrate``, ``anchor`` and ``eval``: the calibration study."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import click

from orchardgen.commands.sensors import sensor_options
from orchardgen.commands.types import FiniteFloat, count, finite, number_list, split_options
from orchardgen import vocab
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.calib")
MASK_NAMES = tuple(vocab.MASKS)
MASKS = click.Choice(list(MASK_NAMES))
SPACES = ("depth", "inverse")
#: Largest mask erosion radius (px): the disc kernel is (2r+1)² and a larger one erases any mask anyway.
MAX_EROSION = 255


def _draw(split_seed, split_trees, val_fraction) -> dict:
    """The --split-seed options as :func:`orchardgen.dataset.select.split_entries` takes them."""
    return {"split_seed": split_seed, "split_trees": split_trees, "val_fraction": val_fraction}


def _write_json(path, doc) -> None:
    from orchardgen import atomic

    atomic.write_json(path, doc)


def _pairs(text: str, what: str):
    """'0,100;1,99' → ((0, 100), (1, 99))."""
    try:
        out = tuple(tuple(float(v) for v in part.split(",")) for part in text.split(";") if part.strip())
    except ValueError:
        raise InputError(f"{what}: must look like '0,100;1,99', got {text!r}") from None
    if not out or any(len(p) != 2 or not (0 <= p[0] < p[1] <= 100) for p in out):
        raise InputError(f"{what}: each pair must be LO,HI with 0 <= LO < HI <= 100, got {text!r}")
    return out


def _numbers(text: str, what: str, cast=float, hi=None):
    """Comma-separated finite numbers >= 0 (and <= ``hi``)."""
    return number_list(text, what, cast, lo=0, hi=hi)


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


def _spec(mask, space, winsor, erosion, min_gt_std, train_split, floor=1e-3, depth_kind=None):
    from orchardgen.calib.data import Preprocess
    from orchardgen.calib.fit import FitSpec

    return FitSpec(mask=mask, space=space, pre=Preprocess(_pairs(winsor, "--winsor")[0], erosion, min_gt_std),
                   train_split=train_split, floor=floor, depth_kind=depth_kind)


# ---------------------------------------------------------------------------------------- files we read

def _read_json(option: str, path):
    from orchardgen.errors import read_json

    try:
        return read_json(path, "a JSON file")
    except InputError as exc:
        raise InputError(f"{option}: {exc}") from None


def _choice(doc: dict, key: str, choices, where: str, required: bool = True):
    v = doc.get(key)
    if v is None and not required:
        return None
    if not isinstance(v, str) or v not in choices:
        raise InputError(f"{where}: {key}: must be one of {', '.join(choices)}, got {v!r}")
    return v


def _fit_pair(doc, where: str) -> tuple[float, float]:
    if not isinstance(doc, dict):
        raise InputError(f"{where}: must be an object with alpha and beta")
    return finite(doc.get("alpha"), f"{where}.alpha"), finite(doc.get("beta"), f"{where}.beta")


def check_calib(doc, path, granularity: str = "global") -> dict:
    """A calib.json from ``calibrate fit``, checked before use: known schema, space, kind and mask, finite α and
    β (every per-shot fit too when they are used), preprocessing in range. One-line errors name the field."""
    from orchardgen.depth.predictions import KINDS

    where = f"--calib: {path}"
    if not isinstance(doc, dict):
        raise InputError(f"{where}: must be a JSON object")
    if doc.get("schema") != "orchardgen.calib/1":
        raise InputError(f"{where}: schema: expected 'orchardgen.calib/1', got {doc.get('schema')!r}")
    _choice(doc, "space", SPACES, where)
    _choice(doc, "kind", KINDS, where, required=False)
    _choice(doc, "mask", MASK_NAMES, where)
    check_config(doc.get("config"), f"{where}: config")
    _fit_pair(doc.get("global"), f"{where}: global")
    shots = doc.get("per_shot", {})
    if not isinstance(shots, dict) or not isinstance(shots.get("shots", {}), dict):
        raise InputError(f"{where}: per_shot.shots: must be an object")
    if granularity == "per_shot":
        for k, v in shots.get("shots", {}).items():
            _fit_pair(v, f"{where}: per_shot.shots.{k}")
    return doc


def check_config(cfg, where: str) -> dict:
    """The preprocessing ``{"winsor": [lo, hi], "erosion": r, "min_gt_std": s}`` of a calib.json."""
    if not isinstance(cfg, dict):
        raise InputError(f"{where}: must be an object")
    w = cfg.get("winsor")
    if not isinstance(w, list) or len(w) != 2:
        raise InputError(f"{where}.winsor: must be [lo, hi], got {w!r}")
    lo, hi = finite(w[0], f"{where}.winsor[0]", 0, 100), finite(w[1], f"{where}.winsor[1]", 0, 100)
    if not lo < hi:
        raise InputError(f"{where}.winsor: lo must be < hi, got {w!r}")
    _erosion(cfg.get("erosion"), f"{where}.erosion")
    finite(cfg.get("min_gt_std"), f"{where}.min_gt_std", lo=0)
    return cfg


def _erosion(v, where: str) -> int:
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_EROSION:
        raise InputError(f"{where}: must be an integer in 0..{MAX_EROSION}, got {v!r}")
    return v


def check_best(doc, path) -> dict:
    """``best`` of a best.json written by ``calibrate sweep``, checked (space, winsor, erosion, min_gt_std)."""
    where = f"--best: {path}"
    b = doc.get("best") if isinstance(doc, dict) else None
    if not isinstance(b, dict):
        raise InputError(f"{where}: not a best.json written by calibrate sweep (no 'best' object)")
    where += ": best"
    _choice(b, "space", SPACES, where)
    lo = finite(b.get("winsor_lo"), f"{where}.winsor_lo", 0, 100)
    hi = finite(b.get("winsor_hi"), f"{where}.winsor_hi", 0, 100)
    if not lo < hi:
        raise InputError(f"{where}: winsor_lo must be < winsor_hi, got {lo:g}, {hi:g}")
    return {"space": b["space"], "winsor_lo": lo, "winsor_hi": hi, "erosion": _erosion(b.get("erosion"), f"{where}.erosion"),
            "min_gt_std": finite(b.get("min_gt_std"), f"{where}.min_gt_std", lo=0)}


# ---------------------------------------------------------------------------------------- predictions

@click.group("predictions")
def predictions_group() -> None:
    """Prediction sets of any depth model, stored beside a dataset (DATA/predictions/NAME/)."""


@predictions_group.command("import")
@click.argument("data")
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


@predictions_group.command("from-sensor")
@click.argument("data")
@click.option("--name", required=True, help="Name of the new prediction set.")
@sensor_options
def from_sensor_cmd(data, name, sensor, params, split, camera_sets, seed) -> None:
    """A stereo or ToF camera's depth of the frames (as `orchardgen dataset sensors`); NaN = no measurement."""
    from orchardgen.commands.sensors import run

    run(data, sensor, name, params, split, camera_sets, seed)


@predictions_group.command("list")
@click.argument("data")
def list_cmd(data) -> None:
    """Prediction sets of a dataset."""
    from orchardgen.depth.predictions import list_sets

    for name, doc in list_sets(data):
        click.echo(f"{name:24s} {doc['kind']:10s} {doc['frames']:6d} frames  {json.dumps(doc.get('source'))[:80]}")


# ---------------------------------------------------------------------------------------- calibrate

@click.group("calibrate")
def calibrate_group() -> None:
    """Streaming least-squares calibration D_gt ≈ α·D_pred + β (or in inverse depth)."""


@calibrate_group.command("fit")
@click.argument("data")
@click.option("--pred", required=True, help="Prediction set name.")
@click.option("--mask", type=MASKS, default="trunk", show_default=True)
@click.option("--space", type=click.Choice(["depth", "inverse"]), default="depth", show_default=True)
@preprocessing_options
@scoring_options
@click.option("--train-split", default="train", show_default=True)
@click.option("--val-split", default="val", show_default=True)
@click.option("--jobs", type=count(1, 1024), default=1, show_default=True, help="Processes reducing shards.")
@split_options("calib.json (split_draw)")
@click.option("--out", required=True, help="calib.json to write.")
def fit_cmd(data, pred, mask, space, winsor, erosion, min_gt_std, floor, depth_kind, train_split, val_split, jobs,
            split_seed, split_trees, val_fraction, out) -> None:
    """Fit global, per-shot and per-tree α, β on train trees; score on validation trees."""
    from orchardgen.calib.fit import fit
    from orchardgen.depth import by_part

    doc = fit(data, pred, _spec(mask, space, winsor, erosion, min_gt_std, train_split, floor, depth_kind), jobs,
              val_split, split_draw=_draw(split_seed, split_trees, val_fraction))
    _write_json(out, doc)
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


@calibrate_group.command("apply")
@click.argument("data")
@click.option("--calib", "calib_path", required=True, help="calib.json from calibrate fit.")
@click.option("--pred", required=True, help="Prediction set to calibrate.")
@click.option("--name", required=True, help="Name of the new (metric) prediction set.")
@click.option("--granularity", type=click.Choice(["global", "per_shot"]), default="global", show_default=True)
@click.option("--force", is_flag=True, help="Use the calibration even if it was fitted on another dataset or"
                                            " prediction set (a warning instead of an error).")
def apply_cmd(data, calib_path, pred, name, granularity, force) -> None:
    """Write a calibrated copy of a prediction set (its provenance checked first)."""
    from orchardgen.calib.fit import apply

    calib = check_calib(_read_json("--calib", calib_path), calib_path, granularity)
    doc = apply(data, calib, pred, name, granularity, force=force, where=f"--calib: {calib_path}")
    c = doc["calibration"]
    click.echo(f"wrote prediction set {name} ({doc['frames']} frames, metric); invalid: {c['invalid_pixels']} of"
               f" {c['pixels']} pixels ({100 * c['invalid_fraction']:.3g} %) have no positive calibrated depth"
               " (stored as NaN; eval scores them at its floor)")


@calibrate_group.command("sweep")
@click.argument("data")
@click.option("--pred", required=True)
@click.option("--mask", type=MASKS, default="trunk", show_default=True)
@click.option("--winsor", "winsors", default="0,100;1,99;2,98;3,97;5,95;10,90", show_default=True)
@click.option("--erosion", "erosions", default="0,1,2,3,5,10", show_default=True)
@click.option("--min-gt-std", "stds", default="0,0.02,0.05,0.10,0.25", show_default=True)
@click.option("--spaces", default="depth,inverse", show_default=True)
@scoring_options
@click.option("--train-split", default="train", show_default=True)
@click.option("--val-split", default="val", show_default=True)
@click.option("--jobs", type=count(1, 1024), default=1, show_default=True)
@split_options("best.json (split_draw)")
@click.option("--out", required=True, help="Output directory: sweep.csv, best.json, summary.txt.")
def sweep_cmd(data, pred, mask, winsors, erosions, stds, spaces, floor, depth_kind, train_split, val_split, jobs,
              split_seed, split_trees, val_fraction, out) -> None:
    """The preprocessing grid (paper §2.3): validation RMSE of every configuration, in one read of the data."""
    from orchardgen import atomic
    from orchardgen.calib import sweep as sw

    sp = tuple(s.strip() for s in spaces.split(",") if s.strip())
    if not sp or any(s not in ("depth", "inverse") for s in sp):
        raise InputError(f"--spaces: must be depth and/or inverse, got {spaces!r}")
    grid = sw.Grid(winsor=_pairs(winsors, "--winsor"), erosion=_numbers(erosions, "--erosion", int, MAX_EROSION),
                   min_gt_std=_numbers(stds, "--min-gt-std"), spaces=sp)
    res = sw.sweep(data, pred, mask, grid, jobs, train_split, val_split, floor, depth_kind,
                   split_draw=_draw(split_seed, split_trees, val_fraction))
    o = Path(out)
    atomic.write_text(o / "sweep.csv", sw.to_csv(res["rows"]))
    _write_json(o / "best.json", res["summary"])
    text = sw.table2(res["summary"])
    atomic.write_text(o / "summary.txt", text)
    click.echo(text, nl=False)
    click.echo(f"wrote {o / 'sweep.csv'} ({len(res['rows'])} configurations), {o / 'best.json'}, {o / 'summary.txt'}")


# ---------------------------------------------------------------------------------------- anchor

@click.group("anchor")
def anchor_group() -> None:
    """Box-anchor calibration strategies (paper §2.4)."""


@anchor_group.command("sweep")
@click.argument("data")
@click.option("--pred", required=True)
@click.option("--mask", type=MASKS, default=None, help="Mask to fit and score on  [default: the --best sweep's, else trunk]")
@click.option("--space", type=click.Choice(["depth", "inverse"]), default="depth", show_default=True)
@preprocessing_options
@scoring_options
@click.option("--best", "best_path", help="best.json of a calibrate sweep: use its configuration and mask (its"
                                          " provenance checked).")
@click.option("--force", is_flag=True, help="Use --best even if it was made from another dataset or prediction set.")
@click.option("--box-depth", type=click.Choice(["gt", "geometry"]), default="gt", show_default=True,
              help="Box depth from ground truth, or from its known size and pose (no ground truth).")
@click.option("--lambdas", default="0,1e-5,1e-4,0.005,0.05,0.1,0.25,1,2", show_default=True)
@click.option("--camera-set", "camera_sets", multiple=True, help="Only these camera sets (repeatable), with"
              " position ranges too (cam[0:4]).")
@click.option("--train-split", default="train", show_default=True)
@click.option("--val-split", default="val", show_default=True)
@click.option("--jobs", type=count(1, 1024), default=1, show_default=True)
@split_options("the output JSON (split_draw)")
@click.option("--out", required=True, help="Output JSON; a Table-3-like summary goes beside it (.txt).")
def anchor_cmd(data, pred, mask, space, winsor, erosion, min_gt_std, floor, depth_kind, best_path, force, box_depth,
               lambdas, camera_sets, train_split, val_split, jobs, split_seed, split_trees, val_fraction, out) -> None:
    """Base, fix β, fix α, per-shot α and the λ-merged sweep, scored on validation trunk pixels."""
    from orchardgen import atomic
    from orchardgen.calib.anchor import anchor_sweep, table3
    from orchardgen.depth.provenance import check_provenance

    if Path(out).suffix.lower() == ".txt":
        raise InputError(f"--out: {out}: the summary goes beside it as .txt; name the JSON output *.json")
    spec = _spec(mask or "trunk", space, winsor, erosion, min_gt_std, train_split, floor, depth_kind)
    if best_path and Path(best_path).exists() and Path(out).exists() and Path(best_path).samefile(out):
        raise InputError(f"--out: {out} is the --best file it reads; choose another --out")
    if best_path:
        best_doc = _read_json("--best", best_path)
        b = check_best(best_doc, best_path)
        check_provenance(best_doc, data, pred, force, where=f"--best: {best_path}")
        if mask is None:
            mask = _choice(best_doc, "mask", MASK_NAMES, f"--best: {best_path}", required=False) or "trunk"
        spec = _spec(mask, b["space"], f"{b['winsor_lo']},{b['winsor_hi']}", b["erosion"], b["min_gt_std"],
                     train_split, floor, depth_kind)
    lams = _numbers(lambdas, "--lambdas")
    doc = anchor_sweep(data, pred, spec, box_depth, lams, set(camera_sets) or None, jobs, val_split,
                       split_draw=_draw(split_seed, split_trees, val_fraction))
    if best_path:
        doc["best_from"] = str(best_path)
    _write_json(out, doc)
    text = table3(doc)
    atomic.write_text(Path(out).with_suffix(".txt"), text)
    click.echo(text, nl=False)
    click.echo(f"wrote {out}")


# ---------------------------------------------------------------------------------------- eval

@click.command("eval")
@click.argument("data")
@click.option("--pred", required=True, help="A metric prediction set.")
@click.option("--against", help="A second metric set: both are scored on the frames they share only.")
@click.option("--mask", type=MASKS, default="trunk", show_default=True)
@click.option("--range", "depth_range", nargs=2, type=FiniteFloat(lo=0, hi=1000), default=(0.01, 20.0), show_default=True,
              help="GT depth range MIN MAX (m).")
@scoring_options
@click.option("--split", default="val", show_default=True)
@click.option("--jobs", type=count(1, 1024), default=1, show_default=True)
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
    from orchardgen.depth.evaluate import evaluate, table, write_plots
    from orchardgen.depth.predictions import set_dir

    from orchardgen import ids

    # The default output is named after --split: a split name (a-z 0-9 _) cannot leave the set's folder.
    if out:
        path = Path(out)
    else:
        stem = f"eval_{ids.check('split', split, '--split')}" + ("" if split_seed is None else f"_s{split_seed}")
        stem += f"_{mask}"
        if against:
            stem += f"_vs_{ids.check('set', against, '--against')}"
        path = set_dir(data, pred, "--pred") / f"{stem}.json"
    draw = _draw(split_seed, split_trees, val_fraction)
    doc, pl = evaluate(data, pred, mask, tuple(depth_range), split, jobs, floor, depth_kind, against, split_draw=draw)
    click.echo(table(doc), nl=False)
    if by:
        from orchardgen.depth import by_part

        from orchardgen.dataset.select import seeded, split_entries

        entries = split_entries(data, (split,), draw)[0][split] if seeded(draw) else None
        doc["pruning"] = by_part.score(data, pred, split, by, tuple(depth_range), floor, depth_kind, entries)
        click.echo(by_part.table(doc["pruning"]), nl=False)
    if plots:
        doc["plots"] = write_plots(pl, str(path.with_suffix("")))
    _write_json(path, doc)
    click.echo(f"wrote {path}" + (f" and {', '.join(doc['plots'])}" if plots else ""))
