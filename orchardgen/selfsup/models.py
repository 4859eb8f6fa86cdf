"""The depth and pose networks: small ones (the default) and paper 003's published ones, chosen by
``depth_net`` and ``pose_net`` (:class:`SelfsupModel`).

**DepthNet** (small). Four encoder stages at 1/2, 1/4, 1/8 and 1/16 of the input: a stem of two 3×3
convolutions (the first with stride 2); stage 2 takes stage 1 concatenated with the average-pooled image (the
paper's resolution-matched input) through a strided 3×3 convolution; stages 3 and 4 are a strided 3×3
convolution followed by ``blocks`` CMOGA blocks (``cmoga=True``, :mod:`orchardgen.selfsup.moga`, with
GroupNorm: CPU batches here are 2–8 samples) or plain residual blocks. 115 k parameters at base 12.

**MogaDepthNet** (``depth_net = "mogadepth"``): :class:`orchardgen.selfsup.moga.MogaEncoder` — CMOGA blocks
with the paper's full dilation schedule at 1/4, 1/8 and 1/16, MambaSync (:mod:`orchardgen.selfsup.mambasync`)
ending the 1/8 and 1/16 stages — 3.38 M parameters with the decoder (the paper: 3.4 M).

**Decoder** (both): bilinear upsampling with skips from stages 3, 2 and 1 and the input, sigmoid inverse
depth at full, half and quarter resolution; :func:`disp_to_depth` maps it to [min_depth, max_depth]. The
heads start at the inverse depth of ``init_depth`` (their bias; weights scaled by 0.1): with ground-truth
poses a start far from the scene's depth warps every pixel many pixels off, where bilinear sampling gives no
useful gradient and the auto-mask drops the pixel.

**PoseNet** (small). On a 6-channel pair (target ⊕ source, both in [0, 1], centred): strided 3×3
convolutions, global average pooling, a 1×1 layer giving axis-angle and translation, scaled by 0.01. The last
layer is zero-initialised, so an untrained network returns the identity. It predicts T (target camera →
source camera), the transform :func:`orchardgen.selfsup.warp.synthesize` takes. ``pose_net = "resnet18"``:
:class:`orchardgen.selfsup.pose_resnet.PoseResNet` (ResNet-18 on the pair, Monodepth2's decoder, 12.5 M),
with the same interface and the same identity start.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from orchardgen.selfsup.moga import CMOGA, PUBLISHED_WIDTHS, MogaEncoder, conv_block
from orchardgen.selfsup.warp import pose_matrix

__all__ = ["CMOGA", "DepthNet", "MogaDepthNet", "PoseNet", "SelfsupModel", "depth_to_disp", "disp_to_depth",
           "parameter_counts"]


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Sigmoid output in [0, 1] → depth in [min_depth, max_depth] through a linear inverse depth."""
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (lo + (hi - lo) * disp)


def depth_to_disp(depth: float, min_depth: float, max_depth: float) -> float:
    """The sigmoid output that :func:`disp_to_depth` maps to ``depth``."""
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - lo) / (hi - lo)


def _conv(cin, cout, stride=1):
    return conv_block(cin, cout, stride, "group")


class ResBlock(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(ch, ch, 3, 1, 1), nn.GroupNorm(1, ch), nn.GELU(), nn.Conv2d(ch, ch, 3, 1, 1))

    def forward(self, x):
        return F.gelu(x + self.body(x))


class _Decoder(nn.Module):
    """The decoder both depth networks share: bilinear upsampling with skips from the encoder's 1/8, 1/4 and
    1/2 features and the input, sigmoid inverse depth at full, half and quarter resolution."""

    def _make_decoder(self, c, init_disp: float) -> None:
        self.up3 = _conv(c[3] + c[2], c[2])   # 1/8
        self.up2 = _conv(c[2] + c[1], c[1])   # 1/4
        self.up1 = _conv(c[1] + c[0], c[0])   # 1/2
        self.up0 = _conv(c[0] + 3, c[0])      # full
        self.heads = nn.ModuleList([nn.Conv2d(c[0], 1, 3, 1, 1), nn.Conv2d(c[0], 1, 3, 1, 1),
                                    nn.Conv2d(c[1], 1, 3, 1, 1)])
        logit = math.log(init_disp / (1.0 - init_disp))
        for h in self.heads:  # an untrained network predicts about init_disp everywhere
            nn.init.constant_(h.bias, logit)
            h.weight.data.mul_(0.1)

    def _decode(self, x, f1, f2, f3, f4):
        def up(a, skip):
            return torch.cat([F.interpolate(a, size=skip.shape[-2:], mode="bilinear", align_corners=False), skip], 1)

        d3 = self.up3(up(f4, f3))
        d2 = self.up2(up(d3, f2))
        d1 = self.up1(up(d2, f1))
        d0 = self.up0(up(d1, x))
        return [torch.sigmoid(self.heads[0](d0)), torch.sigmoid(self.heads[1](d1)), torch.sigmoid(self.heads[2](d2))]


class DepthNet(_Decoder):
    """RGB (B, 3, H, W) in [0, 1], H and W multiples of 16 → sigmoid inverse depths at scales 0, 1, 2
    (full, half, quarter)."""

    def __init__(self, base: int = 12, cmoga: bool = True, blocks: int = 1, init_disp: float = 0.5):
        super().__init__()
        c = [base, 2 * base, 3 * base, 4 * base]
        self.stem = nn.Sequential(_conv(3, c[0], 2), _conv(c[0], c[0]))
        self.down2 = _conv(c[0] + 3, c[1], 2)
        block = CMOGA if cmoga else ResBlock
        self.down3 = nn.Sequential(_conv(c[1], c[2], 2), *[block(c[2]) for _ in range(blocks)])
        self.down4 = nn.Sequential(_conv(c[2], c[3], 2), *[block(c[3]) for _ in range(blocks)])
        self._make_decoder(c, init_disp)

    def forward(self, img):
        x = img - 0.45
        f1 = self.stem(x)
        f2 = self.down2(torch.cat([f1, F.avg_pool2d(x, 2)], 1))
        f3 = self.down3(f2)
        f4 = self.down4(f3)
        return self._decode(x, f1, f2, f3, f4)


class MogaDepthNet(_Decoder):
    """MogaDepth's depth network at its published scale (:mod:`orchardgen.selfsup.moga`): the CMOGA/MambaSync
    encoder and the shared decoder on its four feature maps; the same inputs and outputs as :class:`DepthNet`."""

    def __init__(self, widths=PUBLISHED_WIDTHS, n: int = 2, mamba_stages=(3, 4), drop_path: float = 0.2,
                 state_dim: int = 64, init_disp: float = 0.5):
        super().__init__()
        self.encoder = MogaEncoder(widths, n, mamba_stages, state_dim=state_dim, drop_path=drop_path)
        self._make_decoder(list(widths), init_disp)

    def forward(self, img):
        x = img - 0.45
        return self._decode(x, *self.encoder(x))


class PoseNet(nn.Module):
    """(target, source) images (B, 3, H, W) each → T (B, 4, 4), target camera → source camera."""

    def __init__(self, base: int = 16):
        super().__init__()
        c = [base, base, 2 * base, 2 * base, 4 * base]
        layers, cin = [], 6
        for i, ch in enumerate(c):
            layers.append(nn.Conv2d(cin, ch, 7 if i == 0 else 3, 2, 3 if i == 0 else 1))
            layers.append(nn.ReLU(inplace=True))
            cin = ch
        self.features = nn.Sequential(*layers)
        self.out = nn.Conv2d(cin, 6, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, target, source):
        x = torch.cat([target, source], 1) - 0.45
        v = 0.01 * self.out(self.features(x)).mean((2, 3))
        return pose_matrix(v[:, :3], v[:, 3:])


class SelfsupModel(nn.Module):
    """The two networks as one module (one state dict, one optimizer), chosen by ``depth_net`` (small |
    mogadepth) and ``pose_net`` (small | resnet18)."""

    def __init__(self, cfg):
        super().__init__()
        init = depth_to_disp(cfg.init_depth, cfg.min_depth, cfg.max_depth)
        if cfg.depth_net == "mogadepth":
            self.depth = MogaDepthNet(cfg.moga_widths, cfg.moga_n, cfg.mambasync_stages, cfg.drop_path,
                                      cfg.state_dim, init)
        else:
            self.depth = DepthNet(cfg.base, cfg.cmoga, cfg.blocks, init)
        if cfg.pose_net == "resnet18":
            from orchardgen.selfsup.pose_resnet import PoseResNet

            self.pose = PoseResNet()
        else:
            self.pose = PoseNet(cfg.pose_base)


def parameter_counts(model: nn.Module) -> dict:
    """Parameters of the depth and pose networks of a :class:`SelfsupModel`."""
    return {"depth": sum(p.numel() for p in model.depth.parameters()),
            "pose": sum(p.numel() for p in model.pose.parameters())}
