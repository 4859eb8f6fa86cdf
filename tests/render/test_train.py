"""Depth Anything V2 fine-tuning: losses, learning, exact resume, LoRA, saved runs, DDP, end to end.

Here: the tests of it that render with Blender or need a rendered dataset (some through the CLI in a
process); the rest is in tests/unit/test_train.py.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from orchardgen.learn.logs import read_epochs  # noqa: E402

torch = pytest.importorskip("torch")

from orchardgen.train import losses  # noqa: E402
from tests.helpers import DATA, ROOT, run_process  # noqa: E402

CONFIG = DATA / "train_tiny.toml"


def _cfg(**over):
    from orchardgen.train import config

    c = config.load(CONFIG)
    for k, v in over.items():
        setattr(c, k, v)
    return c


@pytest.mark.blender
def test_loader_keeps_depth_unmixed_and_splits_ranks(ref):
    from orchardgen.train.data import ShardFrames

    ds = ShardFrames(ref, "train", size=56, seed=0, train=True, shuffle_buffer=4)
    gt_values = set()
    from orchardgen import dataset

    for f in dataset.open(ref).frames(split="train"):
        gt_values |= set(np.unique(f["depth"]).tolist())
    for s in ds:
        assert s["image"].shape == (3, 56, 56) and s["masks"].shape == (4, 56, 56)
        # Nearest-neighbour resizing: every depth value exists in the ground truth.
        assert set(np.unique(s["depth"].numpy()).tolist()) <= gt_values
    a = [s["frame_id"] for s in ShardFrames(ref, "train", 56, 0, True, None, 0, rank=0, world=2)]
    b = [s["frame_id"] for s in ShardFrames(ref, "train", 56, 0, True, None, 0, rank=1, world=2)]
    assert len(a) == len(b) == 4 and not set(a) & set(b)
    # Curriculum and camera-set filters: only the named sets' frames.
    front = [s["frame_id"] for s in ShardFrames(ref, "train", 56, 0, True, ["front"], 0)]
    assert front and all(".front." in f for f in front)
    from orchardgen.errors import InputError
    from orchardgen.train import config

    bad = CONFIG.parent / f"bad_train_{__import__('os').getpid()}.toml"
    bad.write_text(CONFIG.read_text() + "\n[curriculum]\nepochs = 1\n")
    try:
        with pytest.raises(InputError, match="curriculum.camera_sets: the curriculum needs"):
            config.load(bad)
    finally:
        bad.unlink()


@pytest.mark.slow
@pytest.mark.blender
def test_few_steps_lower_the_loss(ref, tmp_path):
    from orchardgen.train.data import ShardFrames
    from orchardgen.train.loop import make_model

    cfg = _cfg()
    from orchardgen.train.loop import train

    model, _ = make_model(cfg, None)
    batch = next(iter(torch.utils.data.DataLoader(ShardFrames(ref, "train", 56, 0, False), batch_size=4)))

    def loss_of(m):
        m.eval()
        with torch.no_grad():
            p = m(pixel_values=batch["image"]).predicted_depth
        return float(losses.silog(p, batch["depth"], batch["masks"][:, 0]))

    before = loss_of(model)
    cfg.epochs, cfg.patience = 6, 6
    train(ref, cfg, tmp_path / "run", progress=False)
    from orchardgen.train.da2 import build_model

    _, info = build_model(str(tmp_path / "run"))
    assert info["pretrained"] is False and info["fine_tuned"] is True  # a tiny init stays "not pretrained"
    from safetensors.torch import load_file

    model.load_state_dict(load_file(str(tmp_path / "run" / "latest" / "model.safetensors")))
    history = read_epochs(tmp_path / "run")
    assert history[-1]["train_loss"] < 0.7 * history[0]["train_loss"], history
    assert loss_of(model) < 0.7 * before


@pytest.mark.slow
@pytest.mark.blender
def test_resume_2_plus_2_equals_4(ref, tmp_path):
    from safetensors.torch import load_file

    from orchardgen.train.loop import train

    cfg = _cfg(epochs=2)
    train(ref, cfg, tmp_path / "a", max_steps=4, progress=False)
    train(ref, cfg, tmp_path / "b", max_steps=2, progress=False)
    train(ref, cfg, tmp_path / "b", max_steps=2, resume=True, progress=False)
    a = load_file(str(tmp_path / "a" / "latest" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    sa = json.loads((tmp_path / "a" / "latest" / "train_state.json").read_text())
    sb = json.loads((tmp_path / "b" / "latest" / "train_state.json").read_text())
    assert sa["step"] == sb["step"] == 4 and sa["stage"]["scheduler"] == sb["stage"]["scheduler"]


@pytest.mark.slow
@pytest.mark.blender
def test_end_to_end_train_predict_eval_and_offline_load(ref, tmp_path):
    run = tmp_path / "run"
    res = run_process("da2", "train", ref, "--config", CONFIG, "--out", run)
    assert res.returncode == 0, res.stderr
    assert "NOT pretrained" in res.stdout
    for f in ("best/config.json", "best/model.safetensors", "best/orchardgen.json", "latest/model.safetensors",
              "epochs.jsonl", "steps.jsonl", "run_config.json", "summary.json"):
        assert (run / f).is_file(), f
    assert list((run / "tb").iterdir())  # TensorBoard event files
    assert not list(run.rglob("*.bin")) and not list(run.rglob("*.pt"))  # safetensors, no pickle
    assert len(read_epochs(run)) == 2
    res = run_process("da2", "predict", ref, "--run", run, "--name", "ft", "--split", "val", "--input-size", "56",
                      env={"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"})
    assert res.returncode == 0, res.stderr
    res = run_process("predictions", "eval", ref, "--pred", "ft", "--mask", "trunk", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["frames"] > 0 and math.isfinite(e["pooled"]["rmse"])
    shutil_rm = __import__("shutil").rmtree
    shutil_rm(ref / "predictions" / "ft")
    res = run_process("da2", "train", ref, "--config", CONFIG, "--out", run)
    assert res.returncode == 2 and "already holds a run" in res.stderr
    res = run_process("da2", "train", ref, "--config", CONFIG, "--out", tmp_path / "x", "--weights",
                      tmp_path / "missing")
    assert res.returncode == 2 and "missing: no such file or directory" in res.stderr


@pytest.mark.blender
@pytest.mark.slow
def test_ddp_two_process_gloo_smoke(ref, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "orchardgen.cli", "da2", "train", str(ref), "--config", str(CONFIG), "--out", str(run),
           "--device", "cpu", "--max-steps", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads((run / "summary.json").read_text())
    assert doc["step"] == 2
    assert json.loads((run / "run_config.json").read_text())["record"]["world_size"] == 2


@pytest.mark.blender
def test_lite_fpn_run_saves_and_loads(ref, tmp_path):
    from orchardgen.train.da2 import load_predictor
    from orchardgen.train.loop import train

    cfg = _cfg(head="lite_fpn", lite_fpn_width=16, epochs=1)
    train(ref, cfg, tmp_path / "run", progress=False)
    p = load_predictor(str(tmp_path / "run"), input_size=56)
    assert p.info["head"] == "lite_fpn" and p.info["pretrained"] is False
    img = np.zeros((1, 120, 160, 3), np.uint8)
    out = p.predict(img)
    assert out.shape == (1, 120, 160) and np.all(np.isfinite(out))


@pytest.mark.slow
@pytest.mark.blender
def test_optimizer_schedule_and_iterations_reach_the_loop(ref, tmp_path):
    """[optim] optimizer / schedule and [train] iterations (paper 002's recipe) are what the DA2 loop runs: Adam,
    the multistep factor at every step, and the run's length in steps whatever the epochs."""
    import json

    from orchardgen.train.loop import train

    cfg = _cfg(optimizer="adam", schedule="multistep", milestones=[0.5], gamma=0.1, iterations=5,
               max_steps_per_epoch=2, epochs=1, patience=10)
    s = train(ref, cfg, tmp_path / "run", progress=False)
    assert s["step"] == 5 and s["epoch"] == 3  # 2 + 2 + 1 steps
    steps = [json.loads(x) for x in (tmp_path / "run" / "steps.jsonl").read_text().splitlines()]
    lrs = [next(v for k, v in x.items() if k.startswith("lr")) for x in steps]
    assert len(lrs) == 5 and lrs[0] == pytest.approx(cfg.lr) and lrs[-1] == pytest.approx(0.1 * cfg.lr)
    state = json.loads((tmp_path / "run" / "latest" / "train_state.json").read_text())
    assert state["optimizer"]["param_groups"][0]["decoupled_weight_decay"] is False  # Adam, not AdamW
