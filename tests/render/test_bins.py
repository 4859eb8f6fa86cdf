"""The metric bins head with wavelet convolutions (paper 001): Haar/WTConv, bins, SSIM, fitting, save/load, runs.

Here: the tests of it that render with Blender or need a rendered dataset (some through the CLI in a
process); the rest is in tests/unit/test_bins.py.
"""

import json
import math

import pytest

from orchardgen.learn.logs import read_epochs  # noqa: E402

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

from tests.helpers import DATA, ROOT, run_process  # noqa: E402


ONE_THREAD = {"OMP_NUM_THREADS": "1"}  # these small models run several times faster on one thread of a busy CPU



@pytest.mark.slow
@pytest.mark.blender
def test_bins_run_on_the_rendered_dataset_loss_falls_and_predict_loads(ref, tmp_path):
    text = (ROOT / "configs" / "train_bins.toml").read_text()
    for a, b in (("size = 266", "size = 56"), ("batch_size = 4", "batch_size = 2"), ("shuffle_buffer = 16",
                 "shuffle_buffer = 4"), ("lr = 1e-4", "lr = 3e-4"), ("epochs = 3", "epochs = 4"),
                 ("patience = 2", "patience = 4"), ("bins = 128", "bins = 64")):
        assert text.count(a) == 1, a
        text = text.replace(a, b, 1)
    cfg_path = tmp_path / "bins.toml"
    cfg_path.write_text(text)
    run = tmp_path / "run"
    res = run_process("da2", "train", ref, "--config", cfg_path, "--out", run, env=ONE_THREAD)
    assert res.returncode == 0, res.stderr
    out = res.stdout + res.stderr
    assert "bins head (64 uniform bins" in out and "epoch 0 relative branch only" in out, out
    history = read_epochs(run)
    # Stage 1 (epoch 0) trains the DPT head's output, stage 2 a fresh bins output: the loss falls in every epoch
    # (measured: 1.56, 1.55, 1.46, 1.39) and the validation RMSE by a fifth (7.88 → 6.26 m)
    loss = [h["train_loss"] for h in history]
    assert len(history) == 4 and all(b < a for a, b in zip(loss, loss[1:])), history
    assert history[-1]["val_rmse_per_image"] < 0.85 * history[0]["val_rmse_per_image"], history
    info = json.loads((run / "best" / "orchardgen.json").read_text())["model_info"]
    assert info["head"] == "bins" and info["bins"] == 64
    res = run_process("da2", "predict", ref, "--run", run, "--name", "bins", "--split", "val", "--input-size",
                      "56", env={"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", **ONE_THREAD})
    assert res.returncode == 0, res.stderr
    res = run_process("predictions", "eval", ref, "--pred", "bins", "--mask", "trunk", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["frames"] > 0 and math.isfinite(e["pooled"]["rmse"])
    __import__("shutil").rmtree(ref / "predictions" / "bins")


@pytest.mark.blender
def test_bins_two_stage_run_resumes_exactly(ref, tmp_path):
    from safetensors.torch import load_file

    from orchardgen.train import config
    from orchardgen.train.loop import train

    cfg = config.load(DATA / "train_tiny.toml")
    cfg.head, cfg.bins, cfg.bins_relative_epochs, cfg.ssim_weight = "bins", 32, 1, 0.5
    cfg.epochs, cfg.max_steps_per_epoch = 2, 2
    train(ref, cfg, tmp_path / "a", max_steps=4, progress=False)
    train(ref, cfg, tmp_path / "b", max_steps=2, progress=False)  # the relative stage (epoch 0)
    stage1 = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert torch.count_nonzero(stage1["head.metric_out.weight"]) == 0  # the metric branch sat out
    train(ref, cfg, tmp_path / "b", max_steps=1, resume=True, progress=False)  # mid-epoch in the joint stage
    train(ref, cfg, tmp_path / "b", max_steps=1, resume=True, progress=False)
    a = load_file(str(tmp_path / "a" / "latest" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.count_nonzero(a["head.metric_out.weight"]) > 0  # and joined in epoch 1
