"""The official DA2 checkpoint layout for the DA2 tests: a state dict of the published key layout, saved as a .pth."""

import math

import torch

# a small DA2 shape (the official layout, few channels)
SMALL = {"hidden": 128, "layers": 12, "heads": 2, "features": 32, "out": [16, 32, 64, 128]}


def official_state(arch: dict, seed: int = 0) -> dict:
    """Random tensors under the official module names (DINOv2 ``pretrained.*`` with img_size 518, patch 14,
    layer scale; DPTHead ``depth_head.*`` without BN or class-token readout)."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape, std=None):
        fan_in = math.prod(shape[1:]) if len(shape) > 1 else shape[0]
        return torch.randn(*shape, generator=g) * (std if std is not None else 1.0 / math.sqrt(fan_in))

    C, L, feat, out = arch["hidden"], arch["layers"], arch["features"], arch["out"]
    sd = {"pretrained.cls_token": rnd(1, 1, C, std=0.5), "pretrained.mask_token": rnd(1, C, std=0.02),
          "pretrained.pos_embed": rnd(1, 37 * 37 + 1, C, std=0.5),
          "pretrained.patch_embed.proj.weight": rnd(C, 3, 14, 14), "pretrained.patch_embed.proj.bias": rnd(C, std=0.1),
          "pretrained.norm.weight": 1 + rnd(C, std=0.1), "pretrained.norm.bias": rnd(C, std=0.1)}
    for i in range(L):
        b = f"pretrained.blocks.{i}."
        sd.update({b + "norm1.weight": 1 + rnd(C, std=0.1), b + "norm1.bias": rnd(C, std=0.1),
                   b + "attn.qkv.weight": rnd(3 * C, C), b + "attn.qkv.bias": rnd(3 * C, std=0.1),
                   b + "attn.proj.weight": rnd(C, C), b + "attn.proj.bias": rnd(C, std=0.1),
                   b + "ls1.gamma": 0.5 + rnd(C, std=0.1), b + "norm2.weight": 1 + rnd(C, std=0.1),
                   b + "norm2.bias": rnd(C, std=0.1), b + "mlp.fc1.weight": rnd(4 * C, C),
                   b + "mlp.fc1.bias": rnd(4 * C, std=0.1), b + "mlp.fc2.weight": rnd(C, 4 * C),
                   b + "mlp.fc2.bias": rnd(C, std=0.1), b + "ls2.gamma": 0.5 + rnd(C, std=0.1)})
    h = "depth_head."
    for i, o in enumerate(out):
        sd[h + f"projects.{i}.weight"] = rnd(o, C, 1, 1)
        sd[h + f"projects.{i}.bias"] = rnd(o, std=0.1)
        sd[h + f"scratch.layer{i + 1}_rn.weight"] = rnd(feat, o, 3, 3)
    sd[h + "resize_layers.0.weight"] = rnd(out[0], out[0], 4, 4)  # ConvTranspose2d: (in, out, k, k)
    sd[h + "resize_layers.0.bias"] = rnd(out[0], std=0.1)
    sd[h + "resize_layers.1.weight"] = rnd(out[1], out[1], 2, 2)
    sd[h + "resize_layers.1.bias"] = rnd(out[1], std=0.1)
    sd[h + "resize_layers.3.weight"] = rnd(out[3], out[3], 3, 3)
    sd[h + "resize_layers.3.bias"] = rnd(out[3], std=0.1)
    for r in range(1, 5):
        R = h + f"scratch.refinenet{r}."
        sd[R + "out_conv.weight"] = rnd(feat, feat, 1, 1)
        sd[R + "out_conv.bias"] = rnd(feat, std=0.1)
        for u in (1, 2):
            for c in (1, 2):
                sd[R + f"resConfUnit{u}.conv{c}.weight"] = rnd(feat, feat, 3, 3)
                sd[R + f"resConfUnit{u}.conv{c}.bias"] = rnd(feat, std=0.1)
    sd[h + "scratch.output_conv1.weight"] = rnd(feat // 2, feat, 3, 3)
    sd[h + "scratch.output_conv1.bias"] = rnd(feat // 2, std=0.1)
    sd[h + "scratch.output_conv2.0.weight"] = rnd(32, feat // 2, 3, 3)
    sd[h + "scratch.output_conv2.0.bias"] = rnd(32, std=0.1)
    sd[h + "scratch.output_conv2.2.weight"] = rnd(1, 32, 1, 1)
    sd[h + "scratch.output_conv2.2.bias"] = torch.tensor([0.5])  # keeps the relative ReLU output off zero
    return sd


def _save(sd, path):
    torch.save(sd, path)
    return path
