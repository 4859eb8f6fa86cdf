"""Split seeds at read time in calibrate fit, calibrate sweep, calibrate anchors and predictions eval (#16): each seed's
train trees are fitted on, its validation trees scored, the draw recorded in the output; reruns agree."""

import json
import shutil

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.dataset.select import split_seed
from tests.helpers import run_process

pytestmark = pytest.mark.blender
ALPHA, BETA = 1.5, 0.1
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def data(ref, tmp_path_factory):
    """A copy of the tiny dataset with a metric prediction set of known calibration (``synth``), and the
    frames of each tree."""
    d = tmp_path_factory.mktemp("splitseed") / "data"
    shutil.copytree(ref, d)
    files = tmp_path_factory.mktemp("splitseed_pred")
    rng = np.random.default_rng(0)
    frames = {}
    for f in dataset.open(d).frames(columns=["frame_id", "tree_id", "depth"]):
        g = f["depth"].astype(np.float64)
        p = np.where(g > 0, (g - BETA) / ALPHA, 7.0) + rng.normal(0, 1e-4, g.shape)
        np.save(files / f"{f['frame_id']}.npy", p.astype(np.float32))
        frames.setdefault(f["tree_id"], []).append(f["frame_id"])
    res = run_process("predictions", "import", d, "--name", "synth", "--from", files)
    assert res.returncode == 0, res.stderr
    return d, frames


def _drawn(d, seed):
    train, val = split_seed(dataset.open(d).trees, seed)
    return {"train": train, "val": val}


def _run(*args):
    res = run_process(*args)
    assert res.returncode == 0, res.stderr
    return res


def test_fit_sweep_and_eval_on_each_seeds_trees(data, tmp_path):
    d, frames = data
    trees = sorted(frames)
    draws = {s: _drawn(d, s) for s in SEEDS}
    assert len({tuple(v["val"]) for v in draws.values()}) == 2  # the two seeds differ on the tiny dataset
    for seed, drawn in draws.items():
        assert not set(drawn["train"]) & set(drawn["val"]) and sorted(drawn["train"] + drawn["val"]) == trees
        n_train = sum(len(frames[t]) for t in drawn["train"])
        n_val = sum(len(frames[t]) for t in drawn["val"])
        out = tmp_path / f"calib_s{seed}.json"
        _run("calibrate", "fit", d, "--pred", "synth", "--split-seed", seed, "--out", out)
        doc = json.loads(out.read_text())
        assert doc["split_draw"] == {"split_seed": seed, "split_trees": len(trees), "val_fraction": 0.2,
                                     "trees": drawn}
        g = doc["global"]
        assert (g["train_frames"], g["val_frames"]) == (n_train, n_val)  # fitted on train, scored on val trees
        assert doc["frames"]["fit_frames"] == n_train + n_val
        assert {k: t["split"] for k, t in doc["per_tree"]["trees"].items()} == {
            t: s for s, ts in drawn.items() for t in ts}
        assert g["alpha"] == pytest.approx(ALPHA, rel=2e-3) and g["val_rmse_per_image"] < 2e-3
        again = tmp_path / f"calib_s{seed}_again.json"  # deterministic across reruns
        _run("calibrate", "fit", d, "--pred", "synth", "--split-seed", seed, "--out", again)
        assert json.loads(again.read_text()) == doc

        # calibrate sweep: the same trees, the same frame counts, the draw in best.json.
        sw = tmp_path / f"sweep_s{seed}"
        _run("calibrate", "sweep", d, "--pred", "synth", "--winsor", "0,100", "--erosion", "0", "--min-gt-std", "0",
             "--spaces", "depth", "--split-seed", seed, "--out", sw)
        best = json.loads((sw / "best.json").read_text())
        assert best["split_draw"] == doc["split_draw"]
        assert (best["train_frames"], best["val_frames"]) == (n_train, n_val)

        # eval with the seed scores the seed's validation trees only.
        e = tmp_path / f"eval_s{seed}.json"
        _run("predictions", "eval", d, "--pred", "synth", "--split-seed", seed, "--no-plots", "--out", e)
        ev = json.loads(e.read_text())
        assert ev["split_draw"] == doc["split_draw"]
        assert {i["frame_id"] for i in ev["images"]} <= {f for t in drawn["val"] for f in frames[t]}
        assert ev["frames_with_prediction"] == n_val and ev["frames"] >= 1
    # Without a seed: the manifest's split, recorded as such.
    out = tmp_path / "calib.json"
    _run("calibrate", "fit", d, "--pred", "synth", "--out", out)
    rec = json.loads(out.read_text())["split_draw"]
    man = dataset.open(d).splits
    assert rec == {"split_seed": None, "split_trees": None, "val_fraction": None,
                   "trees": {"train": sorted(man["train"]), "val": sorted(man["val"])}}


def test_anchor_with_a_seed_and_position_ranges(data, tmp_path):
    d, frames = data
    seed = SEEDS[1]
    drawn = _drawn(d, seed)
    out = tmp_path / "anchor.json"
    _run("calibrate", "anchors", d, "--pred", "synth", "--split-seed", seed, "--camera-set", "front[1]",
         "--camera-set", "box_stereo", "--lambdas", "0,1", "--out", out)
    doc = json.loads(out.read_text())
    assert doc["split_draw"]["trees"] == drawn
    # front[1] keeps one of the two front shots; box_stereo one shot of two views: 3 frames a tree.
    assert doc["train"]["frames"] == 3 * len(drawn["train"]) and doc["val_frames"] == 3 * len(drawn["val"])
    res = run_process("calibrate", "fit", d, "--pred", "synth", "--split-seed", seed, "--split-trees", "1",
                      "--out", tmp_path / "x.json")
    assert res.returncode == 2 and "--split-trees" in res.stderr
    res = run_process("predictions", "eval", d, "--pred", "synth", "--val-fraction", "0.5", "--out", tmp_path / "y.json")
    assert res.returncode == 2 and "--val-fraction" in res.stderr and "only with --split-seed" in res.stderr


@pytest.mark.parametrize("cmd", [("predictions", "tile", "{d}", "--grids", "2"), ("predictions", "infer", "{d}")])
def test_predict_and_tile_on_a_seeds_validation_trees(data, cmd):
    """`predictions infer` and `tile` take the same --split-seed: with --split val they cover exactly the seed's
    validation trees, and the draw is recorded in the set's source."""
    d, frames = data
    seed = SEEDS[1]
    name = f"{cmd[1]}_s{seed}"
    argv = [a.format(d=d) for a in cmd]
    _run(*argv, "--predictor", "test-luma", "--name", name, "--split", "val", "--split-seed", seed)
    doc = json.loads((d / "predictions" / name / "predictions.json").read_text())
    assert doc["source"]["split_draw"]["split_seed"] == seed
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(d, name)
    got = {f for t in ps._files for f in ps.frame_ids(t)}
    assert got == {f for t in _drawn(d, seed)["val"] for f in frames[t]}
