"""The calibration study on the tiny dataset: import, fit, apply, sweep, anchor, eval."""

import json
import shutil

import cv2
import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.calib import anchor, data as cdata, fit as cfit, sweep as sw
from orchardgen.errors import InputError
from tests.helpers import run_process

pytestmark = pytest.mark.blender
ALPHA, BETA = 1.5, 0.1


@pytest.fixture(scope="session")
def data(ref, tmp_path_factory):
    """A copy of the tiny dataset with prediction files of known calibration in several formats."""
    d = tmp_path_factory.mktemp("calib") / "data"
    shutil.copytree(ref, d)
    ds = dataset.open(d)
    files = tmp_path_factory.mktemp("predfiles")
    rng = np.random.default_rng(0)
    ids = []
    for sub in ("inv", "png", "half"):
        (files / sub).mkdir()
    for f in ds.frames():
        g = f["depth"].astype(np.float64)
        p = np.where(g > 0, (g - BETA) / ALPHA, 7.0) + rng.normal(0, 1e-4, g.shape)
        inv = np.where(g > 0, ALPHA / (1.0 / np.maximum(g, 1e-6) - BETA), 3.0)
        fid = f["frame_id"]
        ids.append(fid)
        np.save(files / f"{fid}.npy", p.astype(np.float32))
        np.save(files / "inv" / f"{fid}.npy", inv.astype(np.float32))
        cv2.imwrite(str(files / "png" / f"{fid}.png"), np.clip(np.rint(p * 1000), 0, 65535).astype(np.uint16))
        np.save(files / "half" / f"{fid}.npy", np.full((60, 80), 2.0, np.float32))  # the resize rule
    np.save(files / "stray_frame.npy", np.zeros((4, 4), np.float32))
    (files / f"{ids[1]}.npy").unlink()
    return d, files, ids


def test_import_reports_missing_and_extra(data):
    d, files, ids = data
    res = run_process("predictions", "import", d, "--name", "synth", "--from", files, "--pattern", "{frame_id}.npy")
    assert res.returncode == 0, res.stderr
    assert "11 frames" in res.stdout and "1 dataset frames without a file" in res.stdout and "1 files without" in res.stdout
    assert "warning" in res.stderr
    doc = json.loads((d / "predictions" / "synth" / "predictions.json").read_text())
    assert doc["missing"] == [ids[1]] and "stray_frame.npy" in doc["extra"] and doc["kind"] == "metric"
    # Half-resolution predictions are resized to the ground truth's size.
    from orchardgen.depth.predictions import PredictionSet

    assert run_process("predictions", "import", d, "--name", "half", "--from", files / "half").returncode == 0
    ps = PredictionSet(d, "half")
    first = dataset.open(d).shards[0]["task_id"]
    arrays = [a for _, a in ps.iter_task(first)]
    assert {a.shape for a in arrays} == {(120, 160)} and all(np.allclose(a, 2.0) for a in arrays)


def test_import_png_needs_scale_and_bad_inputs(data):
    d, files, _ = data
    res = run_process("predictions", "import", d, "--name", "png", "--from", files / "png", "--pattern", "{frame_id}.png")
    assert res.returncode == 2 and "--scale: required for PNG" in res.stderr
    res = run_process("predictions", "import", d, "--name", "png", "--from", files / "png", "--pattern", "{frame_id}.png",
                      "--scale", "0.001")
    assert res.returncode == 0, res.stderr
    doc = cfit.fit(d, "png", cfit.FitSpec())
    assert doc["global"]["alpha"] == pytest.approx(ALPHA, rel=5e-3)  # millimetre PNGs keep the calibration
    res = run_process("predictions", "import", d, "--name", "x", "--from", files / "nope")
    assert res.returncode == 2 and "no such directory" in res.stderr
    res = run_process("predictions", "import", d, "--name", "x", "--from", files, "--pattern", "{frame}.npy")
    assert res.returncode == 2 and "--pattern" in res.stderr


def _synth(data):
    d, files, _ = data
    if not (d / "predictions" / "synth" / "predictions.json").exists():
        assert run_process("predictions", "import", d, "--name", "synth", "--from", files).returncode == 0
    if not (d / "predictions" / "synth_inv" / "predictions.json").exists():
        assert run_process("predictions", "import", d, "--name", "synth_inv", "--from", files / "inv").returncode == 0
    return d


def test_fit_recovers_known_alpha_beta_in_both_spaces(data, tmp_path):
    d = _synth(data)
    out = tmp_path / "calib.json"
    res = run_process("calibrate", "fit", d, "--pred", "synth", "--mask", "trunk", "--out", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["space"] == "depth" and doc["mask"] == "trunk"
    assert doc["config"] == {"winsor": [0.0, 100.0], "erosion": 0, "min_gt_std": 0.0}
    g = doc["global"]
    assert g["alpha"] == pytest.approx(ALPHA, rel=2e-3) and g["beta"] == pytest.approx(BETA, abs=5e-3)
    assert g["val_rmse_per_image"] < 2e-3 and g["train_rmse_per_image"] < 2e-3
    assert doc["frames"]["missing_prediction"] == 1
    assert doc["per_shot"]["shots"] and "cannot transfer" in doc["per_tree"]["note"]
    assert {t["split"] for t in doc["per_tree"]["trees"].values()} == {"train", "val"}
    doc = cfit.fit(d, "synth_inv", cfit.FitSpec(space="inverse"))
    assert doc["global"]["alpha"] == pytest.approx(ALPHA, rel=1e-3)
    assert doc["global"]["beta"] == pytest.approx(BETA, abs=1e-3)


def test_apply_then_eval(data, tmp_path):
    d = _synth(data)
    calib = tmp_path / "c.json"
    assert run_process("calibrate", "fit", d, "--pred", "synth", "--out", calib).returncode == 0
    res = run_process("predictions", "calibrate", d, "--calib", calib, "--pred", "synth", "--name", "synth_cal")
    assert res.returncode == 0, res.stderr
    res = run_process("predictions", "eval", d, "--pred", "synth_cal", "--mask", "trunk", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    c = json.loads(calib.read_text())
    assert e["pooled"]["rmse"] == pytest.approx(c["global"]["val_rmse_pooled"], rel=1e-4)  # float32 storage
    assert e["pooled"]["delta1"] == 1.0 and set(e["per_image"]) >= {"abs_rel", "silog", "silog100", "r2"}
    assert (tmp_path / "e_density.png").stat().st_size > 1000 and (tmp_path / "e_residual.png").exists()
    res = run_process("predictions", "eval", d, "--pred", "synth", "--mask", "trunk", "--no-plots", "--out", tmp_path / "raw.json")
    assert json.loads((tmp_path / "raw.json").read_text())["pooled"]["rmse"] > 0.5  # uncalibrated


def test_eval_rejects_relative_predictions(data, tmp_path):
    d, files, _ = data
    assert run_process("predictions", "import", d, "--name", "rel", "--from", files, "--kind", "relative").returncode == 0
    res = run_process("predictions", "eval", d, "--pred", "rel")
    assert res.returncode == 2 and "calibrate them first" in res.stderr


def test_sweep_matches_single_fits_and_writes_tables(data, tmp_path):
    d = _synth(data)
    res = run_process("calibrate", "sweep", d, "--pred", "synth_inv", "--out", tmp_path / "sw", "--jobs", "2")
    assert res.returncode == 0, res.stderr
    rows = (tmp_path / "sw" / "sweep.csv").read_text().splitlines()
    assert len(rows) == 1 + 6 * 6 * 5 * 2
    best = json.loads((tmp_path / "sw" / "best.json").read_text())
    assert best["best"]["space"] == "inverse"  # the predictions are exactly affine in inverse depth
    assert "uncal. RMSE" in (tmp_path / "sw" / "summary.txt").read_text()
    grid = sw.Grid(winsor=((0, 100), (5, 95)), erosion=(0, 1), min_gt_std=(0.0, 0.05), spaces=("depth", "inverse"))
    result = sw.sweep(d, "synth", "trunk", grid)
    for r in result["rows"]:
        spec = cfit.FitSpec(space=r["space"], pre=cdata.Preprocess((r["winsor_lo"], r["winsor_hi"]), r["erosion"],
                                                                   r["min_gt_std"]))
        if not np.isfinite(r["alpha"]):  # nothing left to fit (e.g. every frame below the GT-std threshold)
            with pytest.raises(InputError):
                cfit.fit(d, "synth", spec)
            continue
        one = cfit.fit(d, "synth", spec)["global"]
        assert r["alpha"] == pytest.approx(one["alpha"], rel=1e-9) and r["beta"] == pytest.approx(one["beta"], rel=1e-7)
        assert r["val_rmse_pooled"] == pytest.approx(one["val_rmse_pooled"], rel=1e-9)
        assert r["val_rmse_per_image"] == pytest.approx(one["val_rmse_per_image"], rel=1e-9)


def test_box_depth_from_geometry_matches_rendered_box(data):
    d, _, _ = data
    n = 0
    for f in dataset.open(d).frames(camera_set="box_stereo"):
        geo = anchor.box_depth_map(f["K"], f["cam2world"], f["box_to_world"], f["meta"]["box_size"], *f["depth"].shape)
        gt_box = f["labels"] == 4
        both = gt_box & (geo > 0)
        assert both.sum() > 0.97 * gt_box.sum() and (geo > 0).sum() < 1.03 * gt_box.sum()
        assert np.abs(geo[both] - f["depth"][both]).max() < 1e-4
        n += 1
    assert n == 6


def test_anchor_sweep_cli(data, tmp_path):
    d = _synth(data)
    for mode in ("gt", "geometry"):
        out = tmp_path / f"anchor_{mode}.json"
        res = run_process("calibrate", "anchors", d, "--pred", "synth", "--box-depth", mode, "--camera-set", "box_stereo",
                          "--out", out)
        assert res.returncode == 0, res.stderr
        doc = json.loads(out.read_text())
        s = doc["strategies"]
        assert set(s) >= {"base", "fix_beta", "fix_alpha", "per_shot_alpha", "lambda_0", "lambda_2"}
        assert s["base"]["val_rmse_per_image"] < 2e-3 and s["lambda_0"]["alpha"] == pytest.approx(s["base"]["alpha"])
        assert "fix β" in out.with_suffix(".txt").read_text()
