"""The calibration study's numbers (issue 14): invalid pixels scored at the floor and counted in calibrate
fit/sweep/apply, anchor and eval; RMSE per image and pooled; depth kinds and lenses checked; provenance
checked; eval of two sets on the frames they share. Rendered data (the session's tiny dataset) where the
numbers matter, synthetic shards (tests/unit/test_columns.py) for the checks.

Here: the tests of it that render with Blender or need a rendered dataset (some through the CLI in a
process); the rest is in tests/unit/test_calib_numbers.py.
"""

import json
import math
import shutil

import numpy as np
import pytest

from orchardgen import dataset, fisheye, frames
from orchardgen.calib import anchor, data as cdata, sweep as sw
from orchardgen.depth.predictions import PredictionSet
from tests.helpers import DATA, run_process
from tests.helpers.render import render_jobs

ALPHA, BETA = 1.5, 0.1
FLOOR = 1e-3


def _scored(f, mask="trunk"):
    return frames.mask(f["labels"], mask) & (f["depth"] > 0)


# ------------------------------------------------------------------ rendered data: the numbers themselves

@pytest.fixture(scope="module")
def rdata(ref, tmp_path_factory):
    d = tmp_path_factory.mktemp("calib_numbers") / "data"
    shutil.copytree(ref, d, ignore=shutil.ignore_patterns("predictions"))
    return d


def _import(d, tmp, name, value, kind="metric"):
    """Import one .npy per frame, value(frame) → the map."""
    src = tmp / name
    src.mkdir(parents=True)
    for f in dataset.open(d).frames():
        np.save(src / f"{f['frame_id']}.npy", value(f).astype(np.float32))
    res = run_process("predictions", "import", d, "--name", name, "--from", src, "--kind", kind)
    assert res.returncode == 0, res.stderr


def _nan_every_third(f):
    """An exact (α, β) prediction with every third scored trunk pixel NaN: 1 NaN pixel in 3."""
    g = f["depth"].astype(np.float64)
    p = np.where(g > 0, (g - BETA) / ALPHA, 7.0)
    v, u = np.nonzero(_scored(f))
    p[v[::3], u[::3]] = np.nan
    return p


def _expected(d, split, camera_set=None):
    """Invalid count, pixels, pooled and per-image RMSE of the NaN-every-third prediction scored at the floor."""
    bad = n = 0
    sse_all, per = 0.0, []
    for f in dataset.open(d).frames(split=split, camera_set=camera_set):
        g = f["depth"][_scored(f)].astype(np.float64)
        miss = g[::3] - FLOOR  # the NaN pixels, scored at the floor; the others are exact
        bad += miss.size
        n += g.size
        sse_all += float(miss @ miss)
        per.append(math.sqrt(float(miss @ miss) / g.size))
    return bad, n, math.sqrt(sse_all / n), float(np.mean(per))


def test_one_nan_pixel_in_three_is_counted_and_scored_at_the_floor(rdata, tmp_path):
    d = rdata
    _import(d, tmp_path, "nan3", _nan_every_third)
    bad, n, pooled, per_image = _expected(d, "val")
    assert bad / n == pytest.approx(1 / 3, abs=0.01)
    tbad, tn, tpooled, tper = _expected(d, "train")

    # calibrate fit: the NaNs are left out of the fit (still exact), counted, and scored at the floor.
    out = tmp_path / "calib.json"
    res = run_process("calibrate", "fit", d, "--pred", "nan3", "--out", out)
    assert res.returncode == 0, res.stderr
    assert f"invalid: {bad} of {n} validation pixels" in res.stdout
    doc = json.loads(out.read_text())
    g = doc["global"]
    assert g["alpha"] == pytest.approx(ALPHA, rel=1e-4) and g["beta"] == pytest.approx(BETA, abs=1e-4)
    assert doc["fit_pixels"]["left_out_non_finite"] == tbad
    assert (g["val_invalid_pixels"], g["val_pixels"]) == (bad, n)
    assert g["val_invalid_fraction"] == pytest.approx(bad / n, rel=1e-12)
    assert g["val_rmse_pooled"] == pytest.approx(pooled, rel=1e-5)
    assert g["val_rmse_per_image"] == pytest.approx(per_image, rel=1e-5)
    assert g["train_invalid_pixels"] == tbad and g["train_rmse_pooled"] == pytest.approx(tpooled, rel=1e-5)
    assert g["train_rmse_per_image"] == pytest.approx(tper, rel=1e-5)
    assert doc["uncalibrated"]["val_invalid_pixels"] == bad and doc["floor_m"] == FLOOR

    # calibrate sweep: the same pixels, the same numbers.
    grid = sw.Grid(winsor=((0, 100),), erosion=(0,), min_gt_std=(0.0,), spaces=("depth",))
    row = sw.sweep(d, "nan3", "trunk", grid)["rows"][0]
    assert (row["val_invalid_pixels"], row["val_pixels"], row["fit_pixels_left_out"]) == (bad, n, tbad)
    assert row["val_rmse_pooled"] == pytest.approx(pooled, rel=1e-5)
    assert row["val_rmse_per_image"] == pytest.approx(per_image, rel=1e-5)

    # predictions calibrate keeps them non-finite and counts them; predictions eval scores them at the floor.
    res = run_process("predictions", "calibrate", d, "--calib", out, "--pred", "nan3", "--name", "nan3_cal")
    assert res.returncode == 0, res.stderr
    man = json.loads((d / "predictions" / "nan3_cal" / "predictions.json").read_text())
    all_bad = sum(int(_scored(f).sum() + 2) // 3 for f in dataset.open(d).frames())
    assert man["calibration"]["invalid_pixels"] == all_bad and f"invalid: {all_bad} of" in res.stdout
    res = run_process("predictions", "eval", d, "--pred", "nan3_cal", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert (e["invalid_pixels"], e["pixels"]) == (bad, n) and e["invalid_fraction"] == pytest.approx(bad / n)
    assert e["pooled"]["rmse"] == pytest.approx(pooled, rel=1e-5)
    assert e["per_image"]["rmse"] == pytest.approx(per_image, rel=1e-5)

    # calibrate anchors: the strategies are scored the same way.
    res = run_process("calibrate", "anchors", d, "--pred", "nan3", "--camera-set", "box_stereo", "--out",
                      tmp_path / "a.json")
    assert res.returncode == 0, res.stderr
    a = json.loads((tmp_path / "a.json").read_text())["strategies"]["base"]
    bbad, bn, bpooled, bper = _expected(d, "val", "box_stereo")
    assert (a["val_invalid_pixels"], a["val_pixels"]) == (bbad, bn)
    assert a["val_rmse_pooled"] == pytest.approx(bpooled, rel=1e-5)
    assert a["val_rmse_per_image"] == pytest.approx(bper, rel=1e-5)
    assert "invalid pixels scored at the 1 mm floor" in res.stdout and "pooled" in res.stdout


def test_a_sweep_configuration_that_wins_by_dropping_pixels_loses(rdata, tmp_path):
    """Train: exact on the eroded trunk, nonsense (0) on its 1-px border. Erosion 1 fits the identity (B);
    erosion 0 a nearly flat line (A). Validation: where A is exact and B gives no positive depth, the
    prediction makes it so; elsewhere B is exact. Scored without the invalid pixels B would be perfect;
    with them at the floor A wins."""
    d = rdata
    grid = sw.Grid(winsor=((0, 100),), erosion=(0, 1), min_gt_std=(0.0,), spaces=("depth",))

    def train_value(f):
        g = f["depth"].astype(np.float64)
        border = _scored(f) & ~cdata.eroded(frames.mask(f["labels"], "trunk"), 1)
        return np.where(border & (f["split"] == "train"), 0.0, g)

    _import(d, tmp_path / "a", "drop", train_value, kind="relative")
    rows = sw.sweep(d, "drop", "trunk", grid)["rows"]
    A = next(r for r in rows if r["erosion"] == 0)
    B = next(r for r in rows if r["erosion"] == 1)
    assert B["alpha"] == pytest.approx(1.0, abs=1e-9) and B["beta"] == pytest.approx(0.0, abs=1e-8)
    a0, b0 = A["alpha"], A["beta"]

    def value(f):
        p = train_value(f)
        if f["split"] == "val":
            g = f["depth"].astype(np.float64)
            weird = _scored(f) & ((g - b0) / a0 <= 0)
            p = np.where(weird, (g - b0) / a0, p)
        return p

    shutil.rmtree(d / "predictions" / "drop")
    _import(d, tmp_path / "b", "drop", value, kind="relative")
    res = sw.sweep(d, "drop", "trunk", grid)
    A = next(r for r in res["rows"] if r["erosion"] == 0)
    B = next(r for r in res["rows"] if r["erosion"] == 1)
    ps = PredictionSet(d, "drop")
    ds = dataset.open(d)
    n_bad, floor_sse, n = 0, 0.0, 0
    for e in ds.select(split="val"):
        for (fid, p), f in zip(ps.iter_task(e["task_id"]), ds.rows(e, columns=["frame_id", "depth", "labels"])):
            m = _scored(f)
            x, g = p[m].astype(np.float64), f["depth"][m].astype(np.float64)
            bad = B["alpha"] * x + B["beta"] <= 0
            n_bad += int(bad.sum())
            floor_sse += float(((g[bad] - FLOOR) ** 2).sum())
            n += g.size
    assert n_bad > 0 and B["val_invalid_pixels"] == n_bad and A["val_invalid_pixels"] == 0
    # All of B's error is its invalid pixels at the floor: without them it would score 0 and beat A ...
    assert B["val_rmse_pooled"] ** 2 * n == pytest.approx(floor_sse, rel=1e-6)
    assert A["val_rmse_pooled"] > 1e-3
    # ... with them it loses, on the selection metric and pooled.
    assert res["summary"]["selected_by"] == "val_rmse_per_image"
    assert A["val_rmse_per_image"] < B["val_rmse_per_image"] and A["val_rmse_pooled"] < B["val_rmse_pooled"]
    assert res["summary"]["best"]["erosion"] == 0
    csv_head = sw.to_csv(res["rows"]).splitlines()[0].split(",")
    assert {"val_rmse_per_image", "val_rmse_pooled", "val_invalid_pixels", "val_invalid_fraction"} <= set(csv_head)
    assert "val_rmse" not in csv_head
    assert "per image, then averaged" in sw.table2(res["summary"])


@pytest.mark.blender
def test_box_geometry_of_a_fisheye_frame_matches_its_rendered_box(tmp_path):
    recipe = tmp_path / "fish_box.toml"
    recipe.write_text((DATA / "fisheye_scene.toml").read_text().replace(
        "[camera_sets.equisolid]\n", "[camera_sets.equisolid]\nbox = true\n", 1))
    out = render_jobs(tmp_path / "r", recipe, sets=["equisolid"])
    f = frames.read(out, frames.list_ids(out)[0])
    meta = f["meta"]
    lens = fisheye.FisheyeLens(**{**meta["camera_params"], "k": tuple(meta["camera_params"]["k"])})
    args = (f["K"], f["cam2world"], np.asarray(meta["box_to_world"]), meta["box_size"], *f["depth"].shape)
    rng = anchor.box_depth_map(*args, lens=lens, depth_kind="range")
    box = f["labels"] == 4
    both = box & (rng > 0)
    assert box.sum() > 50 and both.sum() > 0.97 * box.sum() and (rng > 0).sum() < 1.03 * box.sum()
    assert np.abs(rng[both] - f["depth"][both]).max() < 1e-5  # the rendered range
    planar = anchor.box_depth_map(*args, lens=lens, depth_kind="planar")
    assert np.allclose(planar[both], fisheye.range_to_planar(lens, f["depth"])[both], atol=2e-4)
    # The pinhole rays of its linearised K miss most of it: the lens matters.
    flat = anchor.box_depth_map(*args)
    assert ((flat > 0) & box).sum() < 0.9 * box.sum() or np.abs(flat[both] - planar[both]).max() > 1e-2


# ------------------------------------------------------------------ synthetic shards: the checks


