"""Depth Anything V2 fine-tuning: losses, learning, exact resume, LoRA, saved runs, DDP, end to end."""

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


def test_silog_by_hand():
    pred = torch.tensor([[[1.0, 2.0], [4.0, 8.0]]])
    gt = torch.tensor([[[2.0, 2.0], [2.0, 2.0]]])
    mask = torch.tensor([[[True, True], [True, False]]])
    d = np.log([2 / 1, 2 / 2, 2 / 4])
    want = math.sqrt(np.mean(d ** 2) - 0.5 * np.mean(d) ** 2)
    assert float(losses.silog(pred, gt, mask, 0.5)) == pytest.approx(want, rel=1e-6)
    assert float(losses.silog(pred, gt, mask, 1.0)) == pytest.approx(math.sqrt(np.var(d)), rel=1e-5)


def test_box_modes_by_hand():
    pred = torch.tensor([[[1.0, 2.0, 3.0, 4.0]], [[1.0, 1.0, 1.0, 1.0]]])
    gt = torch.tensor([[[1.5, 2.0, 2.0, 3.0]], [[2.0, 2.0, 2.0, 2.0]]])
    t = torch.tensor([[[True, True, False, False]], [[True, False, False, False]]])
    b = torch.tensor([[[False, False, True, True]], [[False, True, True, False]]])
    present = torch.tensor([True, False])  # frame 2 has no box: its "box" pixels must not count

    def sl(mask, w=None):
        m = mask.numpy()
        d = np.log(gt.numpy()[m]) - np.log(pred.numpy()[m])
        if w is None:
            return math.sqrt(np.mean(d * d) - 0.5 * np.mean(d) ** 2)
        ww = w[m]
        md, md2 = np.sum(ww * d) / ww.sum(), np.sum(ww * d * d) / ww.sum()
        return math.sqrt(md2 - 0.5 * md * md)

    bb = b.clone()
    bb[1] = False
    T = sl(t)
    assert float(losses.box_loss(pred, gt, t, b, present, "none")) == pytest.approx(T, rel=1e-6)
    assert float(losses.box_loss(pred, gt, t, b, present, "union")) == pytest.approx(sl(t | bb), rel=1e-6)
    w = np.where(bb.numpy() & ~t.numpy(), t.sum().item() / bb.sum().item(), 1.0)
    assert float(losses.box_loss(pred, gt, t, b, present, "weighted")) == pytest.approx(sl(t | bb, w), rel=1e-6)
    assert float(losses.box_loss(pred, gt, t, b, present, "balanced")) == pytest.approx(0.5 * T + 0.5 * sl(bb), rel=1e-6)
    l1 = np.mean(np.abs(pred.numpy()[bb.numpy()] - gt.numpy()[bb.numpy()]))
    assert float(losses.box_loss(pred, gt, t, b, present, "anchor", box_lambda=0.2)) == pytest.approx(T + 0.2 * l1,
                                                                                                      rel=1e-6)
    # No frame with a box: every mode is the plain target loss.
    none = torch.tensor([False, False])
    for mode in losses.BOX_MODES:
        assert float(losses.box_loss(pred, gt, t, b, none, mode)) == pytest.approx(T, rel=1e-6)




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


def _state(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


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


def test_lora_trainable_count_and_merged_equivalence():
    from orchardgen.train.da2 import build_model
    from orchardgen.train.loop import apply_lora, plain_model, trainable_parameters

    base, _ = build_model("tiny")
    n_base = sum(p.numel() for p in base.parameters())
    enc = sum(p.numel() for n, p in base.named_parameters() if "backbone" in n)
    lm = apply_lora(base, rank=4, alpha=8)
    trainable, total = trainable_parameters(lm)
    hidden, layers = 32, 4
    lora_params = layers * 3 * 4 * (hidden + hidden)  # q, k, v per layer: A (r x h) + B (h x r)
    assert trainable == (n_base - enc) + lora_params
    for n, p in lm.named_parameters():
        if "lora_B" in n:
            torch.nn.init.normal_(p, std=0.05)  # B starts at zero; make the adapters do something
    x = torch.randn(1, 3, 56, 84)
    lm.eval()
    merged = plain_model(lm).eval()
    with torch.no_grad():
        a = lm(pixel_values=x).predicted_depth
        b = merged(pixel_values=x).predicted_depth
    assert not any("lora" in n for n, _ in merged.named_parameters())
    assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.blender
def test_end_to_end_train_predict_eval_and_offline_load(ref, tmp_path):
    run = tmp_path / "run"
    res = run_process("train", "--data", ref, "--config", CONFIG, "--out", run)
    assert res.returncode == 0, res.stderr
    assert "NOT pretrained" in res.stdout
    for f in ("best/config.json", "best/model.safetensors", "best/orchardgen.json", "latest/model.safetensors",
              "epochs.jsonl", "steps.jsonl", "run_config.json", "summary.json"):
        assert (run / f).is_file(), f
    assert list((run / "tb").iterdir())  # TensorBoard event files
    assert not list(run.rglob("*.bin")) and not list(run.rglob("*.pt"))  # safetensors, no pickle
    assert len(read_epochs(run)) == 2
    res = run_process("predict", "--data", ref, "--run", run, "--name", "ft", "--split", "val", "--input-size", "56",
                      env={"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"})
    assert res.returncode == 0, res.stderr
    res = run_process("eval", ref, "--pred", "ft", "--mask", "trunk", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["frames"] > 0 and math.isfinite(e["pooled"]["rmse"])
    shutil_rm = __import__("shutil").rmtree
    shutil_rm(ref / "predictions" / "ft")
    res = run_process("train", "--data", ref, "--config", CONFIG, "--out", run)
    assert res.returncode == 2 and "already holds a run" in res.stderr
    res = run_process("train", "--data", ref, "--config", CONFIG, "--out", tmp_path / "x", "--weights",
                      tmp_path / "missing")
    assert res.returncode == 2 and "missing: no such file or directory" in res.stderr


@pytest.mark.blender
@pytest.mark.slow
def test_ddp_two_process_gloo_smoke(ref, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "orchardgen.cli", "train", "--data", str(ref), "--config", str(CONFIG), "--out", str(run),
           "--device", "cpu", "--max-steps", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads((run / "summary.json").read_text())
    assert doc["step"] == 2
    assert json.loads((run / "run_config.json").read_text())["record"]["world_size"] == 2


def test_lite_fpn_head_shapes_params_and_lora():
    from orchardgen.train.da2 import build_model
    from orchardgen.train.litefpn import LiteFPNDepth
    from orchardgen.train.loop import apply_lora, trainable_parameters

    base, _ = build_model("tiny")
    dpt_head = sum(p.numel() for n, p in base.named_parameters() if "backbone" not in n)
    m = LiteFPNDepth(base, width=32)
    x = torch.randn(2, 3, 56, 84)
    d = m(pixel_values=x).predicted_depth
    assert d.shape == (2, 56, 84) and torch.all(d > 0) and torch.all(d < 20)
    lite_head = sum(p.numel() for p in m.head.parameters())
    assert 0 < lite_head < dpt_head
    d.mean().backward()
    assert all(p.grad is not None for p in m.head.parameters())
    lm = apply_lora(LiteFPNDepth(build_model("tiny")[0], width=32), rank=2, alpha=4)
    trainable, _ = trainable_parameters(lm)
    assert trainable == lite_head + 4 * 3 * 2 * (32 + 32)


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


def _official_layout(hf_sd, layers):
    """An official-format state dict written from a transformers model, by the official repository's
    naming (the test's own statement of that layout)."""
    sd = {"pretrained.cls_token": hf_sd["backbone.embeddings.cls_token"],
          "pretrained.mask_token": hf_sd["backbone.embeddings.mask_token"],
          "pretrained.pos_embed": hf_sd["backbone.embeddings.position_embeddings"],
          "pretrained.patch_embed.proj.weight": hf_sd["backbone.embeddings.patch_embeddings.projection.weight"],
          "pretrained.patch_embed.proj.bias": hf_sd["backbone.embeddings.patch_embeddings.projection.bias"],
          "pretrained.norm.weight": hf_sd["backbone.layernorm.weight"],
          "pretrained.norm.bias": hf_sd["backbone.layernorm.bias"]}
    for i in range(layers):
        L = f"backbone.encoder.layer.{i}."
        B = f"pretrained.blocks.{i}."
        for w in ("weight", "bias"):
            sd[B + f"attn.qkv.{w}"] = torch.cat([hf_sd[L + f"attention.{n}_proj.{w}"] for n in "qkv"])
            sd[B + f"attn.proj.{w}"] = hf_sd[L + f"attention.o_proj.{w}"]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                sd[B + f"{n}.{w}"] = hf_sd[L + f"{n}.{w}"]
        sd[B + "ls1.gamma"] = hf_sd[L + "layer_scale1.lambda1"]
        sd[B + "ls2.gamma"] = hf_sd[L + "layer_scale2.lambda1"]
    for i in range(4):
        for w in ("weight", "bias"):
            sd[f"depth_head.projects.{i}.{w}"] = hf_sd[f"neck.reassemble_stage.layers.{i}.projection.{w}"]
            if i != 2:
                sd[f"depth_head.resize_layers.{i}.{w}"] = hf_sd[f"neck.reassemble_stage.layers.{i}.resize.{w}"]
        sd[f"depth_head.scratch.layer{i + 1}_rn.weight"] = hf_sd[f"neck.convs.{i}.weight"]
        F_ = f"neck.fusion_stage.layers.{3 - i}."
        R = f"depth_head.scratch.refinenet{i + 1}."
        for k, v in hf_sd.items():
            if k.startswith(F_):
                rest = k[len(F_):].replace("projection", "out_conv").replace("residual_layer", "resConfUnit") \
                    .replace("convolution", "conv")
                sd[R + rest] = v
    for a, b in (("output_conv1", "conv1"), ("output_conv2.0", "conv2"), ("output_conv2.2", "conv3")):
        for w in ("weight", "bias"):
            sd[f"depth_head.scratch.{a}.{w}"] = hf_sd[f"head.{b}.{w}"]
    return sd


def test_official_pth_checkpoints(tmp_path):
    from orchardgen.errors import InputError
    from orchardgen.train.da2 import build_model
    from orchardgen.train.official import load_pth

    ref_model, _ = build_model("tiny", seed=3)
    sd = _official_layout(ref_model.state_dict(), layers=4)
    metric = tmp_path / "depth_anything_v2_metric_hypersim_tiny.pth"
    torch.save(sd, metric)
    m, info = build_model(str(metric), checkpoint_kind="metric")  # the kind is not read from the file name
    assert info["checkpoint_kind"] == "metric" and info["pretrained"] is True
    x = torch.randn(1, 3, 56, 84)
    ref_model.eval()
    m.eval()
    with torch.no_grad():
        assert torch.allclose(m(pixel_values=x).predicted_depth, ref_model(pixel_values=x).predicted_depth, atol=1e-5)
    # From a relative checkpoint only the encoder is loaded.
    rel = tmp_path / "depth_anything_v2_tiny.pth"
    torch.save(sd, rel)
    r, info = load_pth(rel, kind="relative")
    assert info["checkpoint_kind"] == "relative" and "encoder only" in info["loaded"]
    rs, ms = r.state_dict(), ref_model.state_dict()
    assert all(torch.equal(rs[k], ms[k]) for k in ms if k.startswith("backbone."))
    assert not torch.equal(rs["head.conv3.weight"], ms["head.conv3.weight"])
    bad = tmp_path / "other.pth"
    torch.save({"weight": torch.zeros(3)}, bad)
    with pytest.raises(InputError, match="not an official Depth Anything V2 checkpoint"):
        build_model(str(bad))


def test_a_sample_never_shares_a_read_only_depth_view():
    """A frame already at the working size (no resize, no crop) gives tensors of their own memory: its depth
    is a read-only view of the shard's buffer, which torch must not hold (writing to it is undefined)."""
    import warnings

    from orchardgen.train import data

    depth = np.ones((70, 98), np.float32)
    depth.flags.writeable = False
    frame = {"rgb": np.zeros((70, 98, 3), np.uint8), "depth": depth, "labels": np.ones((70, 98), np.uint8),
             "frame_id": "f"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = data.to_sample(frame, 70, None)
    s["depth"] += 1.0  # its own memory
    assert float(s["depth"].mean()) == 2.0 and depth.max() == 1.0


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
