"""Official Depth Anything V2 checkpoints through orchardgen reproduce the official model.

The reference is written here from the official source (github.com/DepthAnything/Depth-Anything-V2,
``depth_anything_v2/dinov2.py``, ``dinov2_layers/``, ``dpt.py``, ``util/blocks.py``, ``util/transform.py``
and ``metric_depth/depth_anything_v2/dpt.py``) as plain tensor operations on an official-layout state dict:
the PyPI package ``jkp-depth-anything-v2`` (the official code) requires gradio, torchvision and another
torch, so it cannot be a test dependency here. The state dicts are random, in the official names and
shapes (no transformers involved), saved as ``.pth`` and loaded through orchardgen.
"""

from __future__ import annotations

import copy
import json
import math
import pickle

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
import torch.nn.functional as F  # noqa: E402

from orchardgen.errors import InputError  # noqa: E402
from tests.helpers.da2 import SMALL, _save, official_state  # noqa: E402

VITS = {"hidden": 384, "layers": 12, "heads": 6, "features": 64, "out": [48, 96, 192, 384]}
LAYER_IDX = {12: [2, 5, 8, 11], 24: [4, 11, 17, 23]}  # the official intermediate_layer_idx (vits/vitb, vitl)


# --- an official-layout state dict ------------------------------------------------------------------------


# --- the official forward pass, from the official source ----------------------------------------------------

def ref_pos_embed(sd, n_tokens, h, w):
    """dinov2.py interpolate_pos_encoding with DA2's interpolate_offset 0.1 and interpolate_antialias False
    (its ``w, h`` are the input's height and width, in that order)."""
    pos = sd["pretrained.pos_embed"]
    N = pos.shape[1] - 1
    if n_tokens - 1 == N and h == w:
        return pos
    pos = pos.float()
    dim = pos.shape[-1]
    h0, w0 = h // 14 + 0.1, w // 14 + 0.1
    s = math.sqrt(N)
    grid = F.interpolate(pos[:, 1:].reshape(1, int(s), int(s), dim).permute(0, 3, 1, 2),
                         scale_factor=(float(h0) / s, float(w0) / s), mode="bicubic", antialias=False)
    assert grid.shape[-2:] == (int(h0), int(w0))
    return torch.cat((pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, dim)), dim=1)


def ref_encoder(sd, x, heads, layer_idx):
    B, _, H, W = x.shape
    t = F.conv2d(x, sd["pretrained.patch_embed.proj.weight"], sd["pretrained.patch_embed.proj.bias"], stride=14)
    t = t.flatten(2).transpose(1, 2)
    t = torch.cat((sd["pretrained.cls_token"].expand(B, -1, -1), t), dim=1)
    t = t + ref_pos_embed(sd, t.shape[1], H, W)
    C = t.shape[-1]
    outs = []
    for i in range(max(layer_idx) + 1):
        b = f"pretrained.blocks.{i}."
        y = F.layer_norm(t, (C,), sd[b + "norm1.weight"], sd[b + "norm1.bias"], eps=1e-6)
        qkv = F.linear(y, sd[b + "attn.qkv.weight"], sd[b + "attn.qkv.bias"])
        qkv = qkv.reshape(B, -1, 3, heads, C // heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * (C // heads) ** -0.5, qkv[1], qkv[2]
        a = (q @ k.transpose(-2, -1)).softmax(dim=-1)
        y = (a @ v).transpose(1, 2).reshape(B, -1, C)
        y = F.linear(y, sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"])
        t = t + y * sd[b + "ls1.gamma"]
        y = F.layer_norm(t, (C,), sd[b + "norm2.weight"], sd[b + "norm2.bias"], eps=1e-6)
        y = F.linear(F.gelu(F.linear(y, sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"])),
                     sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"])
        t = t + y * sd[b + "ls2.gamma"]
        if i in layer_idx:
            outs.append(F.layer_norm(t, (C,), sd["pretrained.norm.weight"], sd["pretrained.norm.bias"], eps=1e-6)[:, 1:])
    return outs


def ref_rcu(sd, p, x):
    out = F.conv2d(F.relu(x), sd[p + "conv1.weight"], sd[p + "conv1.bias"], padding=1)
    out = F.conv2d(F.relu(out), sd[p + "conv2.weight"], sd[p + "conv2.bias"], padding=1)
    return out + x


def ref_fusion(sd, r, *xs, size=None):
    p = f"depth_head.scratch.refinenet{r}."
    out = xs[0]
    if len(xs) == 2:
        out = out + ref_rcu(sd, p + "resConfUnit1.", xs[1])
    out = ref_rcu(sd, p + "resConfUnit2.", out)
    mod = {"scale_factor": 2} if size is None else {"size": size}
    out = F.interpolate(out, **mod, mode="bilinear", align_corners=True)
    return F.conv2d(out, sd[p + "out_conv.weight"], sd[p + "out_conv.bias"])


def ref_forward(sd, x, arch, kind="relative", max_depth=20.0):
    """DepthAnythingV2.forward (relative: ``depth_anything_v2/dpt.py``; metric: ``metric_depth/...``)."""
    B, _, H, W = x.shape
    ph, pw = H // 14, W // 14
    feats = ref_encoder(sd, x, arch["heads"], LAYER_IDX[arch["layers"]])
    h = "depth_head."
    layers = []
    for i, f in enumerate(feats):
        y = f.permute(0, 2, 1).reshape(B, f.shape[-1], ph, pw)
        y = F.conv2d(y, sd[h + f"projects.{i}.weight"], sd[h + f"projects.{i}.bias"])
        if i == 0:
            y = F.conv_transpose2d(y, sd[h + "resize_layers.0.weight"], sd[h + "resize_layers.0.bias"], stride=4)
        elif i == 1:
            y = F.conv_transpose2d(y, sd[h + "resize_layers.1.weight"], sd[h + "resize_layers.1.bias"], stride=2)
        elif i == 3:
            y = F.conv2d(y, sd[h + "resize_layers.3.weight"], sd[h + "resize_layers.3.bias"], stride=2, padding=1)
        layers.append(F.conv2d(y, sd[h + f"scratch.layer{i + 1}_rn.weight"], padding=1))
    l1, l2, l3, l4 = layers
    p4 = ref_fusion(sd, 4, l4, size=l3.shape[2:])
    p3 = ref_fusion(sd, 3, p4, l3, size=l2.shape[2:])
    p2 = ref_fusion(sd, 2, p3, l2, size=l1.shape[2:])
    p1 = ref_fusion(sd, 1, p2, l1)
    out = F.conv2d(p1, sd[h + "scratch.output_conv1.weight"], sd[h + "scratch.output_conv1.bias"], padding=1)
    out = F.interpolate(out, (ph * 14, pw * 14), mode="bilinear", align_corners=True)
    out = F.relu(F.conv2d(out, sd[h + "scratch.output_conv2.0.weight"], sd[h + "scratch.output_conv2.0.bias"], padding=1))
    out = F.conv2d(out, sd[h + "scratch.output_conv2.2.weight"], sd[h + "scratch.output_conv2.2.bias"])
    if kind == "metric":
        return (torch.sigmoid(out) * max_depth).squeeze(1)
    return F.relu(F.relu(out)).squeeze(1)


def ref_image2tensor(raw_rgb: np.ndarray, input_size=518) -> torch.Tensor:
    """dpt.py image2tensor (after its BGR→RGB): /255, util/transform.py Resize(keep_aspect_ratio,
    ensure_multiple_of=14, lower_bound, INTER_CUBIC), NormalizeImage, PrepareForNet (float32)."""
    image = raw_rgb / 255.0
    h, w = image.shape[:2]
    sh, sw = input_size / h, input_size / w
    sh = sw = max(sh, sw)

    def constrain(x, min_val):
        y = int(np.round(x / 14) * 14)
        return int(np.ceil(x / 14) * 14) if y < min_val else y

    nh, nw = constrain(sh * h, input_size), constrain(sw * w, input_size)
    image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_CUBIC)
    image = (image - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    return torch.from_numpy(np.ascontiguousarray(np.transpose(image, (2, 0, 1))).astype(np.float32))[None]


# --- helpers --------------------------------------------------------------------------------------------------


def _close(a, b, tol=1e-4):
    """max |a − b| as a fraction of b's range."""
    rng = float(b.max() - b.min())
    assert rng > 1e-3, "degenerate reference output"
    return float((a - b).abs().max()) / rng


@pytest.fixture(scope="module")
def vits_pth(tmp_path_factory):
    sd = official_state(VITS, seed=1)
    return sd, _save(sd, tmp_path_factory.mktemp("da2") / "depth_anything_v2_vits.pth")


SIZES = [(518, 518), (280, 518), (364, 504), (266, 266)]


# --- tests ------------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_vits_metric_checkpoint_reproduces_the_official_model_at_every_size(vits_pth):
    from orchardgen.train.official import load_pth

    sd, path = vits_pth
    model, info = load_pth(path, kind="metric", max_depth=20, for_training=False)
    model.eval()
    assert info["pos_embed_interpolation"] == "official" and info["loaded"] == "all"
    g = torch.Generator().manual_seed(5)
    for h, w in SIZES[:3]:
        x = torch.randn(1, 3, h, w, generator=g)
        with torch.no_grad():
            ours = model(pixel_values=x).predicted_depth
            ref = ref_forward(sd, x, VITS, "metric", 20.0)
        assert ours.shape == ref.shape == (1, h, w)
        assert _close(ours, ref) <= 1e-4, (h, w, _close(ours, ref))


def test_transformers_interpolation_alone_misses_the_official_output(tmp_path):
    """The failing case this fixes: the same weights with transformers' own interpolation."""
    from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

    from orchardgen.train.official import load_pth

    sd = official_state(SMALL, seed=1)
    model, _ = load_pth(_save(sd, tmp_path / "m.pth"), kind="metric", for_training=False)
    model.eval()
    del model.backbone.embeddings.interpolate_pos_encoding  # back to the class's method
    assert model.backbone.embeddings.interpolate_pos_encoding.__func__ is Dinov2Embeddings.interpolate_pos_encoding
    x = torch.randn(1, 3, 280, 518, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        err = _close(model(pixel_values=x).predicted_depth, ref_forward(sd, x, SMALL, "metric", 20.0))
    assert err > 1e-3
    x = torch.randn(1, 3, 518, 518)
    with torch.no_grad():  # identical at the checkpoint's own square size
        assert _close(model(pixel_values=x).predicted_depth, ref_forward(sd, x, SMALL, "metric", 20.0)) <= 1e-4


def test_relative_checkpoint_for_inference_is_the_whole_relative_model(tmp_path):
    from orchardgen.train.da2 import load_predictor

    sd = official_state(SMALL, seed=2)
    path = _save(sd, tmp_path / "rel.pth")
    p = load_predictor(str(path), checkpoint_kind="relative", input_size=280)
    assert p.kind == "disparity" and p.info["checkpoint_kind"] == "relative" and p.info["loaded"] == "all"
    g = torch.Generator().manual_seed(7)
    for h, w in SIZES:
        x = torch.randn(1, 3, h, w, generator=g)
        with torch.no_grad():
            ours = p.model(pixel_values=x).predicted_depth
            ref = ref_forward(sd, x, SMALL, "relative")
        assert _close(ours, ref) <= 1e-4, (h, w, _close(ours, ref))


def test_hf_checkpoints_keep_transformers_interpolation_and_runs_keep_the_official_one(tmp_path):
    from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

    from orchardgen.train.da2 import build_model
    from orchardgen.train.official import load_pth, official_pos_encoding

    tiny, info = build_model("tiny")
    assert "pos_embed_interpolation" not in info
    assert "interpolate_pos_encoding" not in vars(tiny.backbone.embeddings)
    assert tiny.backbone.embeddings.interpolate_pos_encoding.__func__ is Dinov2Embeddings.interpolate_pos_encoding
    # A deep copy (the training loop's export) is rebound to the copy's own embeddings.
    sd = official_state(SMALL, seed=3)
    m, info = load_pth(_save(sd, tmp_path / "x.pth"), kind="metric")
    c = copy.deepcopy(m)
    bound = c.backbone.embeddings.interpolate_pos_encoding
    assert bound.__func__ is official_pos_encoding and bound.__self__ is c.backbone.embeddings
    # A run fine-tuned from an official checkpoint records the rule; loading the run applies it again.
    d = tmp_path / "best"
    m.save_pretrained(str(d))
    (d / "orchardgen.json").write_text(json.dumps({"model_info": info}))
    r, rinfo = build_model(str(d))
    assert rinfo["pos_embed_interpolation"] == "official"
    x = torch.randn(1, 3, 280, 518)
    m.eval(), r.eval()
    with torch.no_grad():
        assert _close(r(pixel_values=x).predicted_depth, ref_forward(sd, x, SMALL, "metric", 20.0)) <= 1e-4


def test_kind_from_contents_not_file_name(tmp_path):
    from orchardgen.train.da2 import build_model, checkpoint_kind, load_predictor
    from orchardgen.train.official import load_pth

    sd = official_state(SMALL, seed=4)
    named_metric = _save(sd, tmp_path / "depth_anything_v2_metric_hypersim_vits.pth")
    # A released (bare) state dict: training takes the encoder, the same in both kinds...
    m, info = load_pth(named_metric)
    assert info["checkpoint_kind"] == "unknown" and "encoder only" in info["loaded"]
    assert not torch.equal(m.state_dict()["head.conv3.weight"], sd["depth_head.scratch.output_conv2.2.weight"])
    # ...inference refuses to guess, whatever the file is called.
    with pytest.raises(InputError, match="--checkpoint-kind") as e:
        load_predictor(str(named_metric))
    assert "\n" not in str(e.value)
    # Explicit kinds.
    m, info = build_model(str(named_metric), checkpoint_kind="metric")
    assert info["checkpoint_kind"] == "metric" and info["loaded"] == "all"
    assert torch.equal(m.state_dict()["head.conv3.weight"], sd["depth_head.scratch.output_conv2.2.weight"])
    m, info = build_model(str(named_metric), checkpoint_kind="relative")
    assert info["loaded"].startswith("encoder only") and m.config.depth_estimation_type == "metric"
    with checkpoint_kind("metric"):  # what `orchardgen da2 train --checkpoint-kind metric` sets
        assert build_model(str(named_metric))[1]["loaded"] == "all"
    assert build_model(str(named_metric))[1]["checkpoint_kind"] == "unknown"
    # The official metric training script's checkpoint (DDP prefix, optimizer, epoch) is metric.
    trained = tmp_path / "latest.pth"
    torch.save({"model": {"module." + k: v for k, v in sd.items()}, "optimizer": {"state": {}, "param_groups": []},
                "epoch": 3, "previous_best": {"d1": 0.5, "abs_rel": 0.2}}, trained)
    p = load_predictor(str(trained))
    assert p.kind == "metric" and p.info["checkpoint_kind"] == "metric" and p.info["loaded"] == "all"
    with pytest.raises(InputError, match="--checkpoint-kind: must be one of"):
        load_pth(trained, kind="disparity")
    with pytest.raises(InputError, match="only for official .pth"):
        build_model(str(tmp_path), checkpoint_kind="metric")


def test_max_depth_from_the_training_config(tmp_path):
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.da2 import checkpoint_kind, load_predictor
    from orchardgen.train.loop import make_model

    path = _save(official_state(SMALL, seed=5), tmp_path / "depth_anything_v2_metric_vkitti_vits.pth")
    with checkpoint_kind("metric"):
        model, info = make_model(TrainConfig(max_depth=35), str(path))
    assert model.config.max_depth == 35 and model.head.max_depth == 35 and info["max_depth"] == 35
    model, _ = make_model(TrainConfig(max_depth=7), str(path))  # encoder only: the new head takes it too
    assert model.head.max_depth == 7
    p = load_predictor(str(path), checkpoint_kind="metric", max_depth=80)
    assert p.model.head.max_depth == 80
    assert load_predictor(str(path), checkpoint_kind="metric").model.head.max_depth == 20  # the official default


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_bad_checkpoints_are_one_line_errors(tmp_path):
    from orchardgen.train.da2 import build_model

    def err(path, match):
        with pytest.raises(InputError, match=match) as e:
            build_model(str(path), checkpoint_kind="metric")
        assert "\n" not in str(e.value) and str(path) in str(e.value)

    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    err(empty, "empty file")
    obj = tmp_path / "obj.pth"
    obj.write_bytes(pickle.dumps({"pretrained.cls_token": [1, 2, 3]}))
    err(obj, "not a tensors-only PyTorch checkpoint")
    txt = tmp_path / "text.pth"
    txt.write_text("hello")
    err(txt, "cannot read the checkpoint|not a tensors-only")
    lists = tmp_path / "lists.pth"
    torch.save({"pretrained.cls_token": torch.zeros(1, 1, 8), "pretrained.other": [1, 2]}, lists)
    err(lists, "'pretrained.other': not tensors")
    nothing = tmp_path / "nothing.pth"
    torch.save({}, nothing)
    err(nothing, "empty dict")
    # An encoder layout transformers' DA2 does not have here: SwiGLU feed-forward (ViT-g) or register tokens.
    sd = official_state(SMALL, seed=6)
    swiglu = {k: v for k, v in sd.items() if ".mlp." not in k}
    for i in range(SMALL["layers"]):
        swiglu[f"pretrained.blocks.{i}.mlp.w12.weight"] = torch.zeros(16, SMALL["hidden"])
        swiglu[f"pretrained.blocks.{i}.mlp.w3.weight"] = torch.zeros(SMALL["hidden"], 8)
    err(_save(swiglu, tmp_path / "vitg.pth"), r"unknown encoder layout: lacks 'pretrained.blocks.0.mlp.fc1.weight'"
                                              r".*mlp.w12.weight")
    reg = dict(sd, **{"pretrained.register_tokens": torch.zeros(1, 4, SMALL["hidden"])})
    err(_save(reg, tmp_path / "reg.pth"), r"unknown encoder layout: 'pretrained.register_tokens' map to no tensor")


class _Capture(torch.nn.Module):
    """A stand-in model: records its input and returns a known map at the input size."""

    def __init__(self, kind="metric"):
        super().__init__()
        self.config = type("C", (), {"depth_estimation_type": kind})()
        self.seen = None

    def forward(self, pixel_values):
        self.seen = pixel_values.clone()
        n, _, h, w = pixel_values.shape
        y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        d = (torch.sin(x / 7.0) + torch.cos(y / 5.0) + 3.0)[None].expand(n, h, w)
        return type("O", (), {"predicted_depth": d})()


@pytest.mark.parametrize("h, w, size", [(47, 83, 28), (90, 61, 56), (33, 33, 42), (75, 150, 70)])
def test_predict_preprocessing_matches_infer_image(h, w, size):
    from orchardgen.train.da2 import DA2Predictor, infer_size

    rng = np.random.default_rng(h * w)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 1.5)  # an image rather than noise
    m = _Capture()
    p = DA2Predictor(m, {"source": "capture"}, input_size=size)
    out = p.predict(img[None])
    ref_in = ref_image2tensor(img, size)
    assert tuple(m.seen.shape[-2:]) == tuple(ref_in.shape[-2:]) == infer_size(h, w, size)
    # torch bicubic (a = -0.75, half-pixel centres, clamped borders) against OpenCV's INTER_CUBIC.
    assert float((m.seen - ref_in).abs().max()) <= 1e-4 * float(ref_in.max() - ref_in.min())
    ref_out = F.interpolate(m(ref_in).predicted_depth[:, None], (h, w), mode="bilinear", align_corners=True)[0, 0]
    assert out.shape == (1, h, w)
    assert np.abs(out[0] - ref_out.numpy()).max() <= 1e-5
    assert DA2Predictor(_Capture("relative"), {}, input_size=size).kind == "disparity"


def test_infer_size_is_the_official_rounding():
    from orchardgen.train.da2 import infer_size

    assert infer_size(1080, 1920, 518) == (518, 924)
    assert infer_size(480, 640, 518) == (518, 686)  # 690.67 → nearest 686 (rounding up gives 700)
    assert infer_size(640, 480, 518) == (686, 518)
    assert infer_size(500, 500, 518) == (518, 518)
    assert infer_size(100, 1000, 518) == (518, 5180)
    assert infer_size(300, 310, 518) == (518, 532)  # 535.3 → 532, still above 518


