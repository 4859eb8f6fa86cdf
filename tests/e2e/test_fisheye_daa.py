"""Fisheye metric depth (paper 002, DepthFisheye): the camera embedding, the distortion-aware adapters, the
ScaleFormer head, and training / predicting / evaluating on rendered fisheye frames.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_fisheye_daa.py.
"""

import json
import math

import pytest

torch = pytest.importorskip("torch")

from orchardgen.train import daa  # noqa: E402
from tests.helpers import ROOT, run_process  # noqa: E402

CONFIG = ROOT / "configs" / "fisheye_daa.toml"


# ------------------------------------------------------------------------------------ camera embedding


# ------------------------------------------------------------------------------------------ the model


# ---------------------------------------------------------------------- rendered fisheye frames, end to end

@pytest.fixture(scope="session")
def fisheye_data(tmp_path_factory):
    """Tiny-tree fisheye frames (equidistant and equisolid, 112x112, depth and labels exact, 1-sample RGB)
    from datasets/fisheye.toml's scene, rendered once."""
    tmp = tmp_path_factory.mktemp("fisheye_daa")
    recipe = tmp / "fish.toml"
    recipe.write_text(f'''schema = "orchardgen.dataset/1"
name = "fish"
scene = "{ROOT / 'blender_scenes' / 'fisheye.toml'}"
camera_sets = ["equidistant", "equisolid"]
resolution = [112, 112]
gt_only = true
[trees]
generate = [{{arch = "tiny", count = 2, seed = 1}}]
[split]
fractions = {{train = 0.5, val = 0.5}}
''')
    out = tmp / "data"
    res = run_process("dataset", "build", recipe, "--out", out)
    assert res.returncode == 0, res.stderr
    return out


@pytest.mark.slow
@pytest.mark.blender
def test_train_predict_eval_on_rendered_fisheye_frames(fisheye_data, tmp_path):
    text = CONFIG.read_text()
    for old, new in [("size = 518 ", "size = 112 "), ('target = "trunk" ', 'target = "tree" '),
                     ("batch_size = 4", "batch_size = 2"), ("epochs = 3", "epochs = 2")]:
        assert old in text
        text = text.replace(old, new, 1)
    cfg = tmp_path / "fish.toml"
    cfg.write_text(text)
    run = tmp_path / "run"
    res = run_process("da2", "train", fisheye_data, "--config", cfg, "--out", run)
    assert res.returncode == 0, res.stderr
    summary = json.loads((run / "summary.json").read_text())
    h = summary["history"]
    assert len(h) == 2 and h[1]["train_loss"] < h[0]["train_loss"]
    assert h[1]["val_rmse_per_image"] < h[0]["val_rmse_per_image"]
    assert "distortion-aware adapters" in res.stderr and "ScaleFormer head" in res.stderr
    c = summary["record"]["model_info"]
    assert summary["trainable_parameters"] == sum(p.numel() for p in daa.DistortionAwareAdapters(
        4, 32, 16, 32, (37, 37)).parameters()) + sum(p.numel() for p in daa.ScaleFormerHead(32).parameters())
    assert c["adapter"] == "daa" and c["head"] == "scaleformer"
    best = json.loads((run / "best" / "orchardgen.json").read_text())["model_info"]
    assert best["depth_kind"] == "frame" and best["parameters"]["daa"] > 0

    res = run_process("da2", "predict", fisheye_data, "--run", run, "--name", "daa", "--split", "val",
                      "--input-size", "112")
    assert res.returncode == 0, res.stderr
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(fisheye_data, "daa")
    assert ps.kind == "metric" and ps.manifest["source"]["model"]["depth_kind"] == "frame"
    # Range depth is never scored as planar without being told; told range, the report says so.
    res = run_process("predictions", "eval", fisheye_data, "--pred", "daa", "--mask", "tree", "--no-plots")
    assert res.returncode == 2 and "range" in res.stderr
    out = tmp_path / "eval.json"
    res = run_process("predictions", "eval", fisheye_data, "--pred", "daa", "--mask", "tree", "--no-plots", "--depth-kind", "range",
                      "--out", out)
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["depth_kind"] == "range" and doc["frames"] == 12 and math.isfinite(doc["per_image"]["rmse"])
