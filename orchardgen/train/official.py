"""Official Depth Anything V2 ``.pth`` checkpoints → transformers' DepthAnythingForDepthEstimation.

The file is read with ``torch.load(weights_only=True)`` (tensors only, no arbitrary objects). The
architecture is read off the tensors: width from the class token, depth from the number of blocks, heads
= width / 64, neck and fusion widths from the projection and ``layer*_rn`` shapes; the four encoder stages
fed to the neck are DA2's (layers 3, 6, 9, 12 of a 12-layer ViT; 5, 12, 18, 24 of a 24-layer one; evenly
spaced otherwise). Keys are renamed to transformers' names (the fused ``qkv`` projection is split into
q, k and v). A **metric** checkpoint (``metric`` in the file name, or ``kind="metric"``) is loaded whole;
from a **relative** checkpoint only the encoder is loaded and the neck and metric head start from scratch,
as in the official metric fine-tuning recipe.
"""

from __future__ import annotations

import re
from pathlib import Path

from orchardgen.errors import InputError

STAGES = {12: [3, 6, 9, 12], 24: [5, 12, 18, 24], 40: [10, 20, 30, 40]}


def _stages(layers: int) -> list[int]:
    if layers in STAGES:
        return STAGES[layers]
    return sorted({max(1, round(layers * k / 4)) for k in (1, 2, 3, 4)})


def config_from_state(sd: dict, max_depth: int):
    from transformers import DepthAnythingConfig, Dinov2Config

    hidden = int(sd["pretrained.cls_token"].shape[-1])
    layers = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"pretrained\.blocks\.(\d+)\.", k)))
    heads = max(1, hidden // 64) if hidden >= 64 else 2
    mlp = int(sd["pretrained.blocks.0.mlp.fc1.weight"].shape[0])
    patch = int(sd["pretrained.patch_embed.proj.weight"].shape[-1])
    pos = int(sd["pretrained.pos_embed"].shape[1]) - 1
    grid = int(round(pos ** 0.5))
    neck = [int(sd[f"depth_head.projects.{i}.weight"].shape[0]) for i in range(4)]
    fusion = int(sd["depth_head.scratch.layer1_rn.weight"].shape[0])
    head_hidden = int(sd["depth_head.scratch.output_conv2.0.weight"].shape[0])
    bb = Dinov2Config(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=heads, intermediate_size=mlp,
                      patch_size=patch, image_size=grid * patch, out_indices=_stages(layers), apply_layernorm=True,
                      reshape_hidden_states=False)
    return DepthAnythingConfig(backbone_config=bb, patch_size=patch, reassemble_hidden_size=hidden,
                               neck_hidden_sizes=neck, fusion_hidden_size=fusion, head_hidden_size=head_hidden,
                               depth_estimation_type="metric", max_depth=int(max_depth))


def rename(sd: dict, hf_keys: set[str]) -> dict:
    """Official key names → transformers' (both the q_proj/o_proj and the query/output.dense naming)."""
    new_attn = any(".attention.q_proj." in k for k in hf_keys)
    out = {}
    simple = [
        (r"^pretrained\.cls_token$", "backbone.embeddings.cls_token"),
        (r"^pretrained\.mask_token$", "backbone.embeddings.mask_token"),
        (r"^pretrained\.pos_embed$", "backbone.embeddings.position_embeddings"),
        (r"^pretrained\.patch_embed\.proj\.(weight|bias)$", r"backbone.embeddings.patch_embeddings.projection.\1"),
        (r"^pretrained\.blocks\.(\d+)\.norm([12])\.(weight|bias)$", r"backbone.encoder.layer.\1.norm\2.\3"),
        (r"^pretrained\.blocks\.(\d+)\.ls([12])\.gamma$", r"backbone.encoder.layer.\1.layer_scale\2.lambda1"),
        (r"^pretrained\.blocks\.(\d+)\.mlp\.fc([12])\.(weight|bias)$", r"backbone.encoder.layer.\1.mlp.fc\2.\3"),
        (r"^pretrained\.blocks\.(\d+)\.attn\.proj\.(weight|bias)$",
         r"backbone.encoder.layer.\1.attention.o_proj.\2" if new_attn else
         r"backbone.encoder.layer.\1.attention.output.dense.\2"),
        (r"^pretrained\.norm\.(weight|bias)$", r"backbone.layernorm.\1"),
        (r"^depth_head\.projects\.(\d)\.(weight|bias)$", r"neck.reassemble_stage.layers.\1.projection.\2"),
        (r"^depth_head\.resize_layers\.(\d)\.(weight|bias)$", r"neck.reassemble_stage.layers.\1.resize.\2"),
        (r"^depth_head\.scratch\.output_conv1\.(weight|bias)$", r"head.conv1.\1"),
        (r"^depth_head\.scratch\.output_conv2\.0\.(weight|bias)$", r"head.conv2.\1"),
        (r"^depth_head\.scratch\.output_conv2\.2\.(weight|bias)$", r"head.conv3.\1"),
    ]
    for k, v in sd.items():
        m = re.match(r"^pretrained\.blocks\.(\d+)\.attn\.qkv\.(weight|bias)$", k)
        if m:
            i, kind = m.groups()
            h = v.shape[0] // 3
            names = ("q_proj", "k_proj", "v_proj") if new_attn else ("attention.query", "attention.key",
                                                                      "attention.value")
            for j, n in enumerate(names):
                out[f"backbone.encoder.layer.{i}.attention.{n}.{kind}"] = v[j * h:(j + 1) * h].clone()
            continue
        m = re.match(r"^depth_head\.scratch\.layer(\d)_rn\.weight$", k)
        if m:
            out[f"neck.convs.{int(m.group(1)) - 1}.weight"] = v
            continue
        m = re.match(r"^depth_head\.scratch\.refinenet(\d)\.(.+)$", k)
        if m:
            j = 4 - int(m.group(1))
            rest = (m.group(2).replace("out_conv", "projection").replace("resConfUnit", "residual_layer")
                    .replace("conv1", "convolution1").replace("conv2", "convolution2"))
            out[f"neck.fusion_stage.layers.{j}.{rest}"] = v
            continue
        for pat, rep in simple:
            if re.match(pat, k):
                out[re.sub(pat, rep, k)] = v
                break
    return out


def load_pth(path, kind: str | None = None, max_depth: int | None = None):
    """(model, info) from an official checkpoint file."""
    import torch
    from transformers import DepthAnythingForDepthEstimation

    p = Path(path)
    try:
        sd = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input problem
        raise InputError(f"--weights: {path}: cannot read the checkpoint: {str(exc).splitlines()[0]}") from None
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]
    if not isinstance(sd, dict) or "pretrained.cls_token" not in sd:
        raise InputError(f"--weights: {path}: not an official Depth Anything V2 checkpoint (no pretrained.cls_token)")
    kind = kind or ("metric" if "metric" in p.name.lower() else "relative")
    if max_depth is None:
        max_depth = 80 if "vkitti" in p.name.lower() else 20
    model = DepthAnythingForDepthEstimation(config_from_state(sd, max_depth))
    hf = model.state_dict()
    renamed = rename(sd, set(hf))
    if kind == "relative":
        renamed = {k: v for k, v in renamed.items() if k.startswith("backbone.")}
    unknown = [k for k in renamed if k not in hf]
    if unknown:
        raise InputError(f"--weights: {path}: unexpected tensor {unknown[0]!r} after conversion")
    missing = [k for k in hf if k not in renamed and (kind == "metric" or k.startswith("backbone."))]
    if missing:
        raise InputError(f"--weights: {path}: the checkpoint lacks {missing[0]!r}")
    model.load_state_dict(renamed, strict=False)
    return model, {"source": str(p.resolve()), "pretrained": True, "checkpoint_kind": kind,
                   "loaded": "encoder only (neck and metric head from scratch)" if kind == "relative" else "all"}
