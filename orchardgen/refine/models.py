"""Multi-view depth refiners (torch): a shared-CNN stereo U-Net and an RGB-D refiner on a frozen DINOv2.

Both take a group of V views, ``rgb`` (B, V, 3, H, W) normalised and ``depth`` (B, V, 1, H, W) metres (the
input depth to refine), and return refined depth (B, V, H, W). One encoder serves every view. Each view's
bottleneck is either decoded alone (``fusion=False``: views are independent) or concatenated across the
views and mixed by a learned 1×1 convolution before decoding (``fusion=True``). Skip connections are per
view. The output is positive (softplus), or the input depth plus a bounded residual
(``residual=r``: depth + r·tanh(·)). H and W must be multiples of 2**levels (and of 14 for DINOv2).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

INPUTS = ("rgbd", "rgb", "depth")


def _block(cin: int, cout: int) -> nn.Sequential:
    groups = max(1, min(8, cout // 4))
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class _FusionDecoder(nn.Module):
    """Bottleneck fusion across views, a U-Net decoder per view, and the output head."""

    def __init__(self, widths: list[int], views: int, fusion: bool, residual: float | None):
        super().__init__()
        self.views, self.fusion, self.residual = views, fusion, residual
        c = widths[-1]
        self.mix = nn.Conv2d(c * views, c * views, 1) if fusion else None
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for i in range(len(widths) - 1, 0, -1):
            self.up.append(nn.ConvTranspose2d(widths[i], widths[i - 1], 2, stride=2))
            self.dec.append(_block(widths[i - 1] * 2, widths[i - 1]))
        self.out = nn.Conv2d(widths[0], 1, 1)

    def forward(self, skips: list[torch.Tensor], depth_in: torch.Tensor, B: int) -> torch.Tensor:
        x = skips[-1]  # (B·V, C, h, w)
        if self.mix is not None:
            BV, C, h, w = x.shape
            x = self.mix(x.reshape(B, self.views * C, h, w)).reshape(BV, C, h, w)
        for up, dec, skip in zip(self.up, self.dec, reversed(skips[:-1])):
            x = dec(torch.cat([up(x), skip], dim=1))
        y = self.out(x)[:, 0]
        if self.residual:
            return (depth_in[:, 0] + self.residual * torch.tanh(y)).clamp_min(1e-3)
        return F.softplus(y) + 1e-3


class StereoUNet(nn.Module):
    """Shared-CNN U-Net over the views of a group (inputs RGB ⊕ depth, RGB, or depth only)."""

    def __init__(self, views: int, inputs: str = "rgbd", base: int = 16, levels: int = 3, fusion: bool = True,
                 residual: float | None = None):
        super().__init__()
        if inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {INPUTS}, got {inputs!r}")
        self.inputs, self.views, self.levels = inputs, views, levels
        cin = {"rgbd": 4, "rgb": 3, "depth": 1}[inputs]
        self.widths = [base * 2 ** i for i in range(levels + 1)]
        self.enc = nn.ModuleList([_block(cin, self.widths[0])] +
                                 [_block(self.widths[i - 1], self.widths[i]) for i in range(1, levels + 1)])
        self.decoder = _FusionDecoder(self.widths, views, fusion, residual)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        B, V, _, H, W = rgb.shape
        r = rgb.reshape(B * V, 3, H, W)
        d = depth.reshape(B * V, 1, H, W)
        x = {"rgbd": lambda: torch.cat([r, torch.log(d.clamp_min(1e-3))], 1), "rgb": lambda: r,
             "depth": lambda: torch.log(d.clamp_min(1e-3))}[self.inputs]()
        skips = []
        for i, block in enumerate(self.enc):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        return self.decoder(skips, d, B).reshape(B, V, H, W)


class DinoRGBDRefiner(nn.Module):
    """A frozen DINOv2 RGB encoder (transformers ``Dinov2Model``) and a trainable depth branch whose
    features are added into the skips; the same bottleneck fusion and decoder as :class:`StereoUNet`.
    ``inputs``: ``rgbd`` (both), ``rgb`` (no depth branch), ``depth`` (no DINOv2)."""

    def __init__(self, dino, views: int, inputs: str = "rgbd", base: int = 16, levels: int = 3, fusion: bool = True,
                 residual: float | None = None):
        super().__init__()
        if inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {INPUTS}, got {inputs!r}")
        self.inputs, self.views, self.levels = inputs, views, levels
        self.widths = [base * 2 ** i for i in range(levels + 1)]
        self.dino = dino if inputs != "depth" else None
        if self.dino is not None:
            for p in self.dino.parameters():
                p.requires_grad_(False)
            hidden = self.dino.config.hidden_size
            self.rgb_proj = nn.ModuleList([nn.Conv2d(hidden, w, 1) for w in self.widths])
        if inputs != "rgb":
            self.depth_enc = nn.ModuleList([_block(1, self.widths[0])] +
                                           [_block(self.widths[i - 1], self.widths[i]) for i in range(1, levels + 1)])
        self.decoder = _FusionDecoder(self.widths, views, fusion, residual)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.dino is not None:
            self.dino.eval()  # frozen: no dropout, fixed statistics
        return self

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        B, V, _, H, W = rgb.shape
        d = depth.reshape(B * V, 1, H, W)
        sizes = [(H // 2 ** i, W // 2 ** i) for i in range(self.levels + 1)]
        skips = [0.0] * (self.levels + 1)
        if self.dino is not None:
            with torch.no_grad():
                tokens = self.dino(pixel_values=rgb.reshape(B * V, 3, H, W)).last_hidden_state[:, 1:]
            p = self.dino.config.patch_size
            grid = tokens.transpose(1, 2).reshape(B * V, -1, H // p, W // p)
            for i, proj in enumerate(self.rgb_proj):
                skips[i] = skips[i] + F.interpolate(proj(grid), size=sizes[i], mode="bilinear", align_corners=False)
        if self.inputs != "rgb":
            x = torch.log(d.clamp_min(1e-3))
            for i, block in enumerate(self.depth_enc):
                x = block(x if i == 0 else F.max_pool2d(x, 2))
                skips[i] = skips[i] + x
        return self.decoder(list(skips), d, B).reshape(B, V, H, W)


def tiny_dino():
    """A small random DINOv2 for tests and demos (not pretrained)."""
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    return Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                                    patch_size=14, image_size=112))
