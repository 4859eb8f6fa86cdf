"""Self-supervised depth from sequences: view synthesis, losses, networks, sequences, a short training run
on rendered tiny-tree sequences (predicted and ground-truth poses), predict → eval, the CLI.

Here: the tests of it that render with Blender (themselves or through a rendering fixture); the rest is in tests/unit/test_selfsup.py.
"""

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

from orchardgen.selfsup import warp  # noqa: E402
from orchardgen.selfsup.config import SelfsupConfig  # noqa: E402

W, H = 64, 48
K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])


def _t(a):
    return torch.tensor(np.asarray(a), dtype=torch.float32)  # (a copy: depth views are read-only)


# ---------------------------------------------------------------------- view synthesis


# ---------------------------------------------------------------------- losses and networks


# ---------------------------------------------------------------------- sequences and poses


# ---------------------------------------------------------------------- rendered sequences



def test_rendered_sequence_gt_depth_and_poses_explain_the_tree(seq):
    """The pose convention end to end: two consecutive renders, the rendered depth and cam2world poses."""
    from orchardgen import dataset
    from orchardgen.vocab import MASKS

    ds = dataset.open(seq)
    frames = sorted(ds.rows(ds.select(split="train")[0]), key=lambda f: f["shot"])
    t, s = frames[2], frames[3]
    img_t, img_s = (_t(f["rgb"].transpose(2, 0, 1) / 255.0)[None] for f in (t, s))
    depth = _t(t["depth"])[None, None].clamp_min(0.01)
    T = np.linalg.inv(s["cam2world"]) @ t["cam2world"]
    tree = np.isin(t["labels"], MASKS["tree"]) & (t["depth"] > 0)

    def l1(T):
        out, valid = warp.synthesize(img_s, depth, _t(t["K"])[None], _t(T)[None])
        m = tree & valid[0, 0].numpy()
        assert m.sum() > 300
        return float((out - img_t).abs().mean(1)[0].numpy()[m].mean())

    true = l1(T)
    assert true < 0.04
    assert l1(np.eye(4)) > 4 * true and l1(np.linalg.inv(T)) > 4 * true  # no motion / the inverse convention


def _cfg(**kw):
    return SelfsupConfig(**{**dict(width=64, height=48, base=8, pose_base=8, batch=2, epochs=6, lr=2e-3), **kw})


@pytest.mark.parametrize("pose_kind", ["predicted", "gt"])
def test_a_short_run_lowers_abs_rel(seq, tmp_path, pose_kind):
    from orchardgen.selfsup.train import train

    # No flips for the pose network here: with flips it has to read the motion's direction off the images,
    # which takes longer than this run; without, 48 steps find it (seeds 0-3 checked).
    kw = dict(flip=False, epochs=8) if pose_kind == "predicted" else {}
    s = train(seq, _cfg(poses=pose_kind, **kw), tmp_path / "run")
    before, after = s["record"]["initial"], s["record"]["final"]
    assert after["photometric"] < before["photometric"]
    if pose_kind == "predicted":  # scale unknown: median-scaled
        assert after["abs_rel_median"] < 0.9 * before["abs_rel_median"], (before, after)
        assert after["pose"]["steps"] == 5 and after["pose"]["rpe_dir_deg"] < 90  # moving the right way
    else:  # metric scale from the rendered poses: unscaled
        assert after["abs_rel"] < 0.3 * before["abs_rel"], (before, after)
        assert after["abs_rel"] < 0.15
    assert (tmp_path / "run" / "best" / "model.safetensors").is_file() and (tmp_path / "run" / "latest").is_dir()


def test_cli_train_predict_eval_with_gt_poses(seq, tmp_path, cli):
    conf = tmp_path / "s.toml"
    conf.write_text('schema = "orchardgen.selfsup/1"\nbase = 8\npose_base = 8\nbatch = 2\nepochs = 4\nlr = 2e-3\n')
    run = tmp_path / "run"
    res = cli("selfsup", "train", seq, "--out", run, "--config", conf, "--poses", "gt", "--size", "64x48")
    assert res.exit_code == 0, res.output
    assert "AbsRel" in res.output and json.loads((run / "run_config.json").read_text())["config"]["poses"] == "gt"
    res = cli("selfsup", "train", seq, "--out", run, "--config", conf)
    assert res.exit_code == 2 and "already holds a run" in res.stderr
    res = cli("selfsup", "predict", seq, "--run", run, "--name", "ss", "--split", "val")
    assert res.exit_code == 0, res.output
    doc = json.loads((seq / "predictions" / "ss" / "predictions.json").read_text())
    assert doc["kind"] == "metric" and doc["frames"] == 6 and doc["source"]["poses"] == "gt"
    res = cli("predictions", "eval", seq, "--pred", "ss", "--mask", "tree", "--no-plots", "--out", tmp_path / "e.json")
    assert res.exit_code == 0, res.output
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["frames"] == 6 and e["pooled"]["abs_rel"] < 0.3  # metric depth from the rendered poses


def test_predicted_pose_predict_records_pose_error_and_median_scaling(seq, tmp_path):
    from orchardgen.depth.predictions import PredictionSet
    from orchardgen.selfsup.predict import predict
    from orchardgen.selfsup.train import train

    train(seq, _cfg(epochs=1), tmp_path / "run", max_steps=2)
    doc = predict(tmp_path / "run", seq, "ssm", split="val", scale="median")
    p = doc["pose_error"]
    assert p["sequences"] == 1 and p["steps"] == 5 and all(math.isfinite(p[k]) for k in ("ate_m", "rpe_trans_m"))
    from orchardgen import dataset

    ds = dataset.open(seq)
    entry = ds.select(split="val")[0]
    preds = dict(PredictionSet(seq, "ssm").iter_task(entry["task_id"]))
    for f in ds.rows(entry, columns=["frame_id", "depth"]):  # each frame scaled to its GT median
        g = f["depth"] > 0
        assert abs(np.median(preds[f["frame_id"]][g]) / np.median(f["depth"][g]) - 1) < 0.01


def test_resume_continues_bit_for_bit(seq, tmp_path):
    from safetensors.torch import load_file

    from orchardgen.selfsup.train import train

    cfg = _cfg(epochs=2)
    whole = train(seq, cfg, tmp_path / "a")
    part = train(seq, cfg, tmp_path / "b", max_steps=4)  # mid-epoch (6 steps an epoch)
    assert part["stopped"] == "max_steps" and part["step"] == 4
    rest = train(seq, cfg, tmp_path / "b", resume=True)
    assert rest["step"] == whole["step"] == 12
    a = load_file(str(tmp_path / "a" / "latest" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_cli_errors_are_one_line(seq, tmp_path, cli):
    res = cli("selfsup", "train", seq, "--out", tmp_path / "r", "--size", "60x48")
    assert res.exit_code == 2 and "--size" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = cli("selfsup", "train", seq, "--out", tmp_path / "r", "--camera-set", "nope")
    assert res.exit_code == 2 and "camera_set: 'nope' matches nothing" in res.stderr and "walk" in res.stderr
    res = cli("selfsup", "predict", seq, "--run", tmp_path / "none", "--name", "x")
    assert res.exit_code == 2 and "not a selfsup run" in res.stderr


