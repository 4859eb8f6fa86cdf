"""The published pose network (paper 003, §3.3, after Lite-Mono and Monodepth2): a ResNet-18 encoder on the
frame pair concatenated along the channels (6 inputs) and a small convolutional decoder.

**Encoder** (He et al.'s ResNet-18 without its classifier): a 7×7 convolution with stride 2 (6 → 64),
BatchNorm, ReLU, a 3×3 max-pool with stride 2, then four stages of two basic blocks (two 3×3 convolutions
with BatchNorm, a residual; the first block of stages 2–4 halves the size and its residual goes through a
strided 1×1 convolution and BatchNorm) with 64, 128, 256, 512 channels. 11,185,920 parameters (the
ImageNet ResNet-18 without its 513,000-parameter classifier is 11,176,512; a 6-channel first layer adds
9,408). No pretrained weights are loaded here (none can be downloaded); the paper's ImageNet start is an
option it mentions for faster convergence (§4.2).

**Decoder** (Monodepth2's pose decoder): a 1×1 "squeeze" convolution 512 → 256 and ReLU, two 3×3
convolutions 256 → 256 with ReLU, a 1×1 convolution to 6 values per pixel, averaged over the pixels and
scaled by 0.01: axis-angle and translation of one relative pose (Monodepth2 predicts two transforms per
call; one is used here, as :class:`orchardgen.selfsup.models.PoseNet` does). The last layer starts at zero
so an untrained network returns the identity.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from orchardgen.selfsup.warp import pose_matrix


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = None
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.shortcut is None else self.shortcut(x)))


class ResNet18Encoder(nn.Module):
    def __init__(self, in_channels: int = 6):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        widths = (64, 128, 256, 512)
        layers, cin = [], 64
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(cin, w, stride), BasicBlock(w, w)))
            cin = w
        self.layers = nn.ModuleList(layers)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        for layer in self.layers:
            x = layer(x)
        return x


class PoseDecoder(nn.Module):
    def __init__(self, cin: int = 512, width: int = 256):
        super().__init__()
        self.squeeze = nn.Conv2d(cin, width, 1)
        self.conv1 = nn.Conv2d(width, width, 3, 1, 1)
        self.conv2 = nn.Conv2d(width, width, 3, 1, 1)
        self.out = nn.Conv2d(width, 6, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, f):
        x = F.relu(self.squeeze(f))
        x = F.relu(self.conv2(F.relu(self.conv1(x))))
        return 0.01 * self.out(x).mean((2, 3))


class PoseResNet(nn.Module):
    """(target, source) images (B, 3, H, W) each → T (B, 4, 4), target camera → source camera."""

    def __init__(self):
        super().__init__()
        self.encoder = ResNet18Encoder(6)
        self.decoder = PoseDecoder(512)

    def forward(self, target, source):
        v = self.decoder(self.encoder(torch.cat([target, source], 1) - 0.45))
        return pose_matrix(v[:, :3], v[:, 3:])
