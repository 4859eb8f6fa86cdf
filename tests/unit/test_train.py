"""Depth Anything V2 fine-tuning: losses, learning, exact resume, LoRA, saved runs, DDP, end to end."""

import math

import numpy as np
import pytest


torch = pytest.importorskip("torch")

from orchardgen.train import losses  # noqa: E402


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


