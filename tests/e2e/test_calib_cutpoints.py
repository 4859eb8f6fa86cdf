"""The cut-point depth error in the calibration reports (calibrate fit per fit, anchor per strategy, eval), on
the shared session renders of the tiny dataset: every figure is checked against a direct computation over
the same frames from the frames' parts tables. Shards without pruning ground truth say so (null, n/a)."""

import json
import math
import shutil

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.calib import anchor, data as cdata, fit as cfit
from orchardgen.depth import by_part, evaluate
from orchardgen.depth.predictions import PredictionSet, Writer
from tests.helpers import run_process

ALPHA, BETA = 1.4, 0.05


@pytest.fixture(scope="module")
def cut_data(ref, tmp_path_factory):
    """A copy of the tiny dataset with a relative set (affine in depth, with noise: the cut-point errors are
    not zero) and a metric one (GT + a per-class offset + noise)."""
    d = tmp_path_factory.mktemp("cutpoints") / "data"
    shutil.copytree(ref, d)
    ds = dataset.open(d)
    rng = np.random.default_rng(7)
    rel = Writer(d, "rel", "relative", {"test": True})
    met = Writer(d, "met", "metric", {"test": True})
    for e in ds.shards:
        fs = list(ds.rows(e, columns=["frame_id", "depth", "labels"]))
        noise = [rng.normal(0, 3e-3, f["depth"].shape) for f in fs]
        rel.write_task(e["task_id"], ((f["frame_id"], ((np.where(f["depth"] > 0, f["depth"], 4.0) - BETA) / ALPHA
                                                        + n).astype(np.float32)) for f, n in zip(fs, noise)))
        met.write_task(e["task_id"], ((f["frame_id"], (np.where(f["depth"] > 0, f["depth"], 4.0)
                                                       + 0.004 * f["labels"] + n).astype(np.float32))
                                      for f, n in zip(fs, noise)))
    rel.finish([], [])
    met.finish([], [])
    return d


def _direct(d, pred, split, depth_of, lo=0.01, hi=20.0, camera_sets=None):
    """Errors at the visible spur cut points of a split's frames, computed here from the parts tables:
    ``depth_of(frame, raw prediction values)`` gives the (calibrated) depth at the points."""
    ds = dataset.open(d)
    ps = PredictionSet(d, pred)
    at_px, to_pt, frames = [], [], 0
    for e in ds.select(split=split):
        preds = dict(ps.iter_task(e["task_id"]))
        for f in ds.rows(e, columns=["frame_id", "camera_set", "shot", "depth", "parts", "cam2world"]):
            if camera_sets and f["camera_set"] not in camera_sets:
                continue
            frames += 1
            p = preds[f["frame_id"]]
            c2w = np.asarray(f["cam2world"], np.float64)
            for part in f["parts"]:
                if part["kind"] != "spur" or not part["cut_visible"]:
                    continue
                u, v = (int(math.floor(x + 0.5)) for x in part["cut_point_px"])
                g = float(f["depth"][v, u])
                if not lo <= g <= hi:
                    continue
                z = float(((np.asarray(part["cut_point_world"]) - c2w[:3, 3]) @ c2w[:3, :3])[2])
                dep = float(depth_of(f, np.array([p[v, u]]))[0])
                dep = dep if math.isfinite(dep) and dep > 0 else 1e-3
                at_px.append(dep - g)
                to_pt.append(dep - z)
    return np.array(at_px), np.array(to_pt), frames


def _check(got: dict, at_px, to_pt):
    assert got["count"] == at_px.size > 0
    for key, e in (("", at_px), ("to_point", to_pt)):
        g = got[key] if key else got
        assert g["rmse"] == pytest.approx(math.sqrt(np.mean(e ** 2)), rel=1e-12, abs=1e-15)
        assert g["mean"] == pytest.approx(e.mean(), rel=1e-12, abs=1e-15)
        assert g["mean_abs"] == pytest.approx(np.abs(e).mean(), rel=1e-12, abs=1e-15)
        assert g["median_abs"] == pytest.approx(np.median(np.abs(e)), rel=1e-12, abs=1e-15)


def _line(ab, kind="relative"):
    return lambda f, raw: cdata.calibrated_depth(raw, *ab, "depth", kind)


def test_calibrate_fit_reports_the_cut_point_error_of_each_fit(cut_data, tmp_path):
    out = tmp_path / "calib.json"
    res = run_process("calibrate", "fit", cut_data, "--pred", "rel", "--mask", "tree", "--out", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    c = doc["cut_point_depth_error"]
    assert c["split"] == "val" and c["frames_without_parts"] == 0 and "uncalibrated" not in c  # a relative set
    g = (doc["global"]["alpha"], doc["global"]["beta"])
    at_px, to_pt, frames = _direct(cut_data, "rel", "val", _line(g))
    assert c["frames"] == frames == 4
    _check(c["global"], at_px, to_pt)
    assert 1e-4 < c["global"]["rmse"] < 0.05  # noise and the depth step at a cut point, not zero
    shots = {k: (v["alpha"], v["beta"]) for k, v in doc["per_shot"]["shots"].items()}
    _check(c["per_shot"], *_direct(cut_data, "rel", "val",
                                   lambda f, raw: _line(shots[f"{f['camera_set']}/{f['shot']}"])(f, raw))[:2])
    assert f"cut points (val, global fit): rmse {c['global']['rmse']:.4f} m" in res.stdout
    # A metric set also has the error as predicted; the sweep-free jobs=2 run gives the same figures.
    doc = cfit.fit(cut_data, "met", cfit.FitSpec(mask="trunk"), jobs=2)
    c = doc["cut_point_depth_error"]
    _check(c["uncalibrated"], *_direct(cut_data, "met", "val", lambda f, raw: raw.astype(np.float64))[:2])
    g = (doc["global"]["alpha"], doc["global"]["beta"])
    _check(c["global"], *_direct(cut_data, "met", "val", _line(g, "metric"))[:2])
    assert cfit.fit(cut_data, "met", cfit.FitSpec(mask="trunk"))["cut_point_depth_error"] == c


def test_eval_reports_the_cut_point_error_as_eval_by_part_does(cut_data, tmp_path):
    out = tmp_path / "e.json"
    res = run_process("predictions", "eval", cut_data, "--pred", "met", "--mask", "tree", "--no-plots", "--out", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    at_px, to_pt, _ = _direct(cut_data, "met", "val", lambda f, raw: raw.astype(np.float64))
    _check(doc["cut_point_depth_error"], at_px, to_pt)
    assert doc["frames_without_parts"] == 0
    assert doc["cut_point_depth_error"] == by_part.score(cut_data, "met", "val")["cut_point_depth_error"]
    assert "cut points (visible spurs, val): rmse" in res.stdout
    # The range applies to the cut points too.
    doc, _ = evaluate.evaluate(cut_data, "met", "tree", (0.01, 2.0))
    want = _direct(cut_data, "met", "val", lambda f, raw: raw.astype(np.float64), hi=2.0)[0]
    assert doc["cut_point_depth_error"]["count"] == want.size and 0 < want.size < at_px.size


def test_anchor_reports_the_cut_point_error_per_strategy(cut_data, tmp_path):
    out = tmp_path / "anchor.json"
    res = run_process("calibrate", "anchors", cut_data, "--pred", "rel", "--camera-set", "box_stereo", "--out", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    s = doc["strategies"]
    assert doc["cut_points"]["frames"] == 2 and doc["cut_points"]["frames_without_parts"] == 0
    for k, v in s.items():
        if k == "per_shot_alpha":
            def depth_of(f, raw, v=v):
                a = v["alpha_per_shot"].get(f"{f['camera_set']}/{f['shot']}", s["base"]["alpha"])
                return _line((a, v["beta"]))(f, raw)
        else:
            depth_of = _line((v["alpha"], v["beta"]))
        _check(v["val_cut_point_depth_error"], *_direct(cut_data, "rel", "val", depth_of,
                                                        camera_sets={"box_stereo"})[:2])
    txt = out.with_suffix(".txt").read_text()
    assert f"base {s['base']['val_cut_point_depth_error']['rmse']:.4f}" in txt and "cut-point depth error" in txt


def test_shards_without_pruning_ground_truth_say_so(tmp_path):
    from tests.helpers.shards import make_dataset

    d = make_dataset(tmp_path / "v2", (("t0", "train", "box"), ("t1", "train", "box"), ("t2", "val", "box")),
                     version=2)
    ds = dataset.open(d)
    w = Writer(d, "p", "metric", {"test": True})
    rng = np.random.default_rng(0)
    for e in ds.shards:
        w.write_task(e["task_id"], ((f["frame_id"], (f["depth"] * 0.9 + 0.05 + rng.normal(0, 0.01, f["depth"].shape))
                                     .astype(np.float32)) for f in ds.rows(e, columns=["frame_id", "depth"])))
    w.finish([], [])
    out = tmp_path / "calib.json"
    res = run_process("calibrate", "fit", d, "--pred", "p", "--out", out)
    assert res.returncode == 0, res.stderr
    c = json.loads(out.read_text())["cut_point_depth_error"]
    assert c["frames"] == c["frames_without_parts"] == 4
    assert c["global"] is None and c["per_shot"] is None and c["uncalibrated"] is None
    assert "cut points (val, global fit): n/a (no pruning ground truth" in res.stdout
    res = run_process("predictions", "eval", d, "--pred", "p", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["cut_point_depth_error"] is None and e["frames_without_parts"] == 4 and "n/a" in res.stdout
    doc = anchor.anchor_sweep(d, "p", cfit.FitSpec())
    assert all(v["val_cut_point_depth_error"] is None for v in doc["strategies"].values())
    assert doc["cut_points"]["frames_without_parts"] == 4 and "n/a" in anchor.table3(doc)
