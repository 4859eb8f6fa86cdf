"""Multi-view refiners and the view-group loader.

Here: the tests of it that render with Blender or need a rendered dataset (some through the CLI in a
process); the rest is in tests/unit/test_refine.py.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")



@pytest.mark.blender
def test_group_loader_never_mixes_trees_or_splits(ref):
    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer
    from orchardgen.refine.data import view_groups

    ds = dataset.open(ref)
    import shutil

    shutil.rmtree(ref / "predictions" / "refine_in", ignore_errors=True)
    w = Writer(ref, "refine_in", "metric", {"test": True})
    for e in ds.shards:
        w.write_task(e["task_id"], ((f["frame_id"], f["depth"] * 1.1 + 0.05) for f in ds.frames(
            split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"], material=e["material"])))
    w.finish([], [])
    seen = 0
    for split in ("train", "val"):
        for g in view_groups(ref, split, "refine_in", pairs=1, size=(84, 56)):
            seen += 1
            assert g["rgb"].shape == (2, 3, 56, 84) and g["gt"].shape == (2, 56, 84)
            trees = {fid.split(".")[0] for fid in g["frame_ids"]}
            assert trees == {g["tree_id"]} and g["split"] == split
            assert set(ds.splits[split]) >= trees
            # GT resized by nearest neighbour: every value exists in the full-resolution ground truth.
            full = ds.get(g["frame_ids"][0])["depth"]
            assert set(np.unique(g["gt"][0]).tolist()) <= set(np.unique(full).tolist())
            # The input depth is the prediction set's, resized bilinearly (not the ground truth).
            import cv2

            want = cv2.resize((full * 1.1 + 0.05).astype(np.float32), (84, 56), interpolation=cv2.INTER_LINEAR)
            assert np.allclose(g["depth_in"][0, 0], want, atol=1e-5)
            # The target's stereo partner comes second; baseline along camera-right.
            base = g["cam2world"][1, :3, 3] - g["cam2world"][0, :3, 3]
            assert np.linalg.norm(base) == pytest.approx(0.24, abs=1e-6)
    assert seen == 6  # 3 trees x one stereo pair x 2 targets
    shutil.rmtree(ref / "predictions" / "refine_in")


def _input_set(ref, name="refine_in2"):
    import shutil

    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer

    ds = dataset.open(ref)
    shutil.rmtree(ref / "predictions" / name, ignore_errors=True)
    w = Writer(ref, name, "metric", {"test": True})
    rng = np.random.default_rng(0)
    for e in ds.shards:
        w.write_task(e["task_id"], ((f["frame_id"], np.where(f["depth"] > 0, f["depth"] * 1.3, 5.0)
                                     + rng.normal(0, 0.05, f["depth"].shape)) for f in ds.frames(
            split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"], material=e["material"])))
    w.finish([], [])
    return name


@pytest.mark.slow
@pytest.mark.blender
def test_refine_learns_then_predict_and_eval(ref, tmp_path):
    import json

    from tests.helpers import run_process

    name = _input_set(ref)
    run = tmp_path / "run"
    res = run_process("refine", "train", ref, "--pred", name, "--out", run, "--epochs", "8", "--size", "80x56",
                      "--lr", "3e-3")
    assert res.returncode == 0, res.stderr
    hist = json.loads((run / "summary.json").read_text())["history"]
    assert hist[-1]["train_loss"] < 0.8 * hist[0]["train_loss"], hist
    res = run_process("refine", "predict", ref, "--run", run, "--name", "refined", "--split", "val")
    assert res.returncode == 0, res.stderr
    res = run_process("predictions", "eval", ref, "--pred", "refined", "--mask", "tree", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["frames"] == 2 and e["frames_missing_prediction"] == 2  # the mono front frames have no group
    import shutil

    shutil.rmtree(ref / "predictions" / name)
    shutil.rmtree(ref / "predictions" / "refined")


@pytest.mark.slow
@pytest.mark.blender
def test_sweep_writes_the_ablation_table(ref, tmp_path):
    from tests.helpers import run_process

    name = _input_set(ref, "refine_in3")
    res = run_process("refine", "sweep", ref, "--pred", name, "--out", tmp_path / "sw", "--fusion", "on,off",
                      "--inputs", "rgbd,depth", "--seeds", "0,1", "--epochs", "1", "--size", "80x56")
    assert res.returncode == 0, res.stderr
    table = (tmp_path / "sw" / "table.md").read_text()
    assert table.count("\n") == 2 + 4 and "± " in table
    rows = (tmp_path / "sw" / "sweep.csv").read_text().splitlines()
    assert len(rows) == 5
    assert "per view" in table and "pooled" in table and "working size" in table
    assert {"val_rmse_per_view_mean", "val_rmse_pooled_mean", "score_at"} <= set(rows[0].split(","))
    # A rerun over the finished sweep is refused; --resume keeps the runs (nothing left to train).
    args = ("refine", "sweep", ref, "--pred", name, "--out", tmp_path / "sw", "--fusion", "on,off",
            "--inputs", "rgbd,depth", "--seeds", "0,1", "--epochs", "1", "--size", "80x56")
    res = run_process(*args)
    assert res.returncode == 2 and "already holds a refinement run" in res.stderr, res.stderr
    res = run_process(*args, "--resume")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "sw" / "table.md").read_text() == table
    res = run_process("refine", "train", ref, "--pred", name, "--out", tmp_path / "x", "--pairs", "2")
    assert res.returncode == 2 and "no stereo groups of 2 pair(s)" in res.stderr
    import shutil

    for p in (ref / "predictions").glob(f"{name}*"):
        shutil.rmtree(p)


@pytest.mark.blender
def test_refine_resume_and_calibrated_input(ref, tmp_path):
    import json

    from safetensors.torch import load_file

    from orchardgen.refine.data import view_groups
    from orchardgen.refine.train import RefineConfig, train

    name = _input_set(ref, "refine_in4")
    cfg = RefineConfig(pred=name, width=80, height=56, epochs=2)
    train(ref, cfg, tmp_path / "a", max_steps=3)
    train(ref, cfg, tmp_path / "b", max_steps=1)
    train(ref, cfg, tmp_path / "b", max_steps=2, resume=True)
    a = load_file(str(tmp_path / "a" / "latest" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    calib = tmp_path / "c.json"
    calib.write_text(json.dumps({"space": "depth", "global": {"alpha": 0.5, "beta": 0.0}, "kind": "metric"}))
    g0 = next(view_groups(ref, "train", name, 1, (80, 56)))
    g1 = next(view_groups(ref, "train", name, 1, (80, 56), {"alpha": 0.5, "beta": 0.0, "space": "depth"}))
    assert np.allclose(g1["depth_in"], 0.5 * g0["depth_in"], atol=1e-5)
    import shutil

    shutil.rmtree(ref / "predictions" / name)


