"""A Lite-FPN depth head on the DA2 encoder (after paper 000): the DPT neck and head are replaced by

* 1×1 projections of the four encoder stages to one width, resampled to ×4, ×2, ×1 and ×0.5 of the
  patch grid (the DPT reassemble factors);
* a top-down pyramid: from the coarsest level, upsample bilinearly and add the next finer level;
* a depthwise-separable 3×3 smoothing convolution after each addition;
* a small output head (3×3 conv, ReLU, 1×1 conv, sigmoid × max_depth), upsampled to the input size.

Saved as ``config.json`` (the DA2 configuration, for the encoder) + ``model.safetensors`` (encoder and
Lite-FPN weights) + ``orchardgen.json`` naming the head.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch.nn.functional as F
from torch import nn

SCALES = (4.0, 2.0, 1.0, 0.5)


class DepthwiseSeparable(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.dw = nn.Conv2d(width, width, 3, padding=1, groups=width)
        self.pw = nn.Conv2d(width, width, 1)
        self.act = nn.ReLU()

    def forward(self, x):
        return self.act(self.pw(self.dw(x)))


class LiteFPNHead(nn.Module):
    def __init__(self, in_dim: int, width: int, max_depth: float):
        super().__init__()
        self.proj = nn.ModuleList([nn.Conv2d(in_dim, width, 1) for _ in SCALES])
        self.smooth = nn.ModuleList([DepthwiseSeparable(width) for _ in SCALES])
        self.out = nn.Sequential(nn.Conv2d(width, max(8, width // 2), 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(max(8, width // 2), 1, 1), nn.Sigmoid())
        self.max_depth = float(max_depth)

    def forward(self, grids, out_size):
        levels = []
        for f, proj, s in zip(grids, self.proj, SCALES):
            x = proj(f)
            size = (max(1, int(round(f.shape[-2] * s))), max(1, int(round(f.shape[-1] * s))))
            levels.append(F.interpolate(x, size=size, mode="bilinear", align_corners=False))
        p = self.smooth[-1](levels[-1])
        for i in range(len(levels) - 2, -1, -1):
            p = levels[i] + F.interpolate(p, size=levels[i].shape[-2:], mode="bilinear", align_corners=False)
            p = self.smooth[i](p)
        d = self.out(p) * self.max_depth
        return F.interpolate(d, size=out_size, mode="bilinear", align_corners=False)[:, 0]


class LiteFPNDepth(nn.Module):
    """DA2's DINOv2 encoder with a Lite-FPN head; ``forward(pixel_values).predicted_depth`` like DA2."""

    base_model_prefix = "backbone"  # what peft looks up on the models it wraps

    def __init__(self, da2_model, width: int = 64):
        super().__init__()
        self.backbone = da2_model.backbone
        self.config = da2_model.config
        self.width = width
        self.patch = int(self.config.patch_size)
        self.head = LiteFPNHead(self.config.backbone_config.hidden_size, width, getattr(self.config, "max_depth", 20))

    def forward(self, pixel_values, **_):
        h, w = pixel_values.shape[-2:]
        ph, pw = h // self.patch, w // self.patch
        maps = self.backbone(pixel_values).feature_maps
        grids = []
        for m in maps:
            if m.dim() == 3:  # (B, 1 + N, C) tokens: drop the class token, back to the patch grid
                m = m[:, 1:].transpose(1, 2).reshape(m.shape[0], -1, ph, pw)
            grids.append(m)
        return SimpleNamespace(predicted_depth=self.head(grids[-4:], (h, w)))


def save(model: LiteFPNDepth, directory) -> None:
    from safetensors.torch import save_file

    model.config.save_pretrained(str(directory))
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
              str(directory / "model.safetensors"))


def load(directory, width: int) -> LiteFPNDepth:
    from safetensors.torch import load_file
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    cfg = DepthAnythingConfig.from_pretrained(str(directory), local_files_only=True)
    m = LiteFPNDepth(DepthAnythingForDepthEstimation(cfg), width)
    m.load_state_dict(load_file(str(directory / "model.safetensors")))
    return m
