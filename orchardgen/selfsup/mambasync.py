"""MambaSync (paper 003, §3.1.2): a local depthwise branch and a global HSMSSD branch, each recalibrated by a
squeeze-and-excitation block, summed and passed through an MLP: F_out = Mlp(SE(F_local) + SE(F_global)).

**HSMSSD** (hidden-state mixer state-space duality, after EfficientViM): with N hidden states and the
input flattened to x ∈ R^{C×L} (L = H·W tokens),

* B, C_proj, Δt = Split(DWConv(Conv1×1(X))), each N × L (a 1×1 projection to 3N channels, then a
  depthwise 3×3 convolution over the feature map);
* A = Softmax_L(Δt + A_init): one normalised weighting of the tokens per hidden state;
* h = x · (A ⊙ B)ᵀ ∈ R^{C×N} (the tokens mixed into N hidden states: O(L·N·C), linear in L);
* gate in the hidden-state space: h, z = Split(Conv1×1(h)) (D_inner = ssd_expand·C channels each),
  h = Conv1×1(h ⊙ SiLU(z) + h ⊙ D) ∈ R^{C×N};
* y = h · C_proj ∈ R^{C×L}, reshaped to C × H × W.

Two readings where the paper is loose: it writes A_init ∈ R^{N×L}, which would tie the weights to one input
size; here A_init ∈ R^N (one offset per hidden state, broadcast over the tokens, as EfficientViM), so the
network runs at any size. It lists y = h·C_proj before the gate, while the gate's h is N-wide: the gate
acts on the hidden states, then C_proj maps them back to the tokens (EfficientViM's order). D is
D_inner × N (the paper's "D ∈ R^{C×N}", with the gate's D_inner channels).

**Local branch**: depthwise 3×3, BatchNorm, GELU, 1×1. The module is a residual block:
X + DropPath(γ ⊙ Mlp(norm(SE(F_local(X̂)) + SE(F_global(X̂))))), X̂ = norm(X), Mlp = 1×1 (×4), GELU, 1×1;
γ a per-channel layer scale.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from orchardgen.selfsup.moga import DropPath


class SqueezeExcite(nn.Module):
    def __init__(self, ch: int, reduction: int = 4):
        super().__init__()
        mid = max(ch // reduction, 1)
        self.fc1 = nn.Conv2d(ch, mid, 1)
        self.fc2 = nn.Conv2d(mid, ch, 1)

    def forward(self, x):
        return x * torch.sigmoid(self.fc2(F.relu(self.fc1(x.mean((2, 3), keepdim=True)))))


class HSMSSD(nn.Module):
    def __init__(self, ch: int, state_dim: int = 64, ssd_expand: int = 4):
        super().__init__()
        self.state_dim = int(state_dim)
        inner = int(ssd_expand) * ch
        self.bcdt = nn.Conv2d(ch, 3 * state_dim, 1)
        self.dw = nn.Conv2d(3 * state_dim, 3 * state_dim, 3, padding=1, groups=3 * state_dim)
        self.a_init = nn.Parameter(0.02 * torch.randn(state_dim))  # "small random values"
        self.hz = nn.Conv1d(ch, 2 * inner, 1)
        self.D = nn.Parameter(torch.ones(inner, state_dim))
        self.out = nn.Conv1d(inner, ch, 1)

    def forward(self, x):
        b, c, h, w = x.shape
        bcdt = self.dw(self.bcdt(x)).flatten(2)  # (b, 3N, L)
        bm, cm, dt = torch.split(bcdt, self.state_dim, dim=1)
        a = torch.softmax(dt + self.a_init[None, :, None], dim=-1)  # over the L tokens
        hs = x.flatten(2) @ (a * bm).transpose(1, 2)  # (b, C, N)
        hs, z = self.hz(hs).chunk(2, dim=1)  # (b, D_inner, N) each
        hs = self.out(hs * F.silu(z) + hs * self.D)  # (b, C, N)
        return (hs @ cm).view(b, c, h, w)


class MambaSync(nn.Module):
    def __init__(self, ch: int, state_dim: int = 64, ssd_expand: int = 4, mlp_ratio: int = 4,
                 layer_scale: float = 1e-6, drop_path: float = 0.0):
        super().__init__()
        self.norm1 = nn.BatchNorm2d(ch)
        self.local = nn.Sequential(nn.Conv2d(ch, ch, 3, padding=1, groups=ch), nn.BatchNorm2d(ch), nn.GELU(),
                                   nn.Conv2d(ch, ch, 1))
        self.glob = HSMSSD(ch, state_dim, ssd_expand)
        self.se_local = SqueezeExcite(ch)
        self.se_global = SqueezeExcite(ch)
        self.norm2 = nn.BatchNorm2d(ch)
        self.mlp = nn.Sequential(nn.Conv2d(ch, mlp_ratio * ch, 1), nn.GELU(), nn.Conv2d(mlp_ratio * ch, ch, 1))
        self.gamma = nn.Parameter(torch.full((1, ch, 1, 1), float(layer_scale)))
        self.drop = DropPath(drop_path)

    def forward(self, x):
        y = self.norm1(x)
        f = self.se_local(self.local(y)) + self.se_global(self.glob(y))
        return x + self.drop(self.gamma * self.mlp(self.norm2(f)))
