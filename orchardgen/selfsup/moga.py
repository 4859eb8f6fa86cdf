"""CMOGA blocks and the MogaDepth encoder (paper 003, §3.1) at its published scale.

**CMOGA** (§3.1.1, after MogaNet): a spatial-aggregation branch — feature decomposition
Z = GELU(Y + γ_s ⊙ (Y − GAP(Y))), Y = Conv1×1(norm X); parallel depthwise 3×3 convolutions with dilations
(r₁, r₂, r₃) on three channel groups of Z, concatenated and mixed by a 1×1 convolution; a SiLU gate
SiLU(Conv1×1 Z) ⊙ SiLU(·); a 1×1 projection, added to X — then a channel-aggregation branch: norm, 1×1
expansion, depthwise 3×3, GELU, channel interaction h + γ_c ⊙ (h − GELU(W_r h)), 1×1 projection, added.
γ_s and γ_c start at zero. The paper writes W_r ∈ R^{C×C/r} (r = 4) and subtracts its output from h, which
has C channels; read here as a reduction to C/r channels and back (two 1×1 convolutions), so the shapes
agree. The small default network (:class:`orchardgen.selfsup.models.DepthNet`) uses GroupNorm (CPU batches
of 2–8), no layer scale and no drop-path; the published encoder uses the paper's BatchNorm, per-channel
layer scales on both residual branches (1e-6 at the start, as Lite-Mono, the network MogaDepth modifies)
and drop-path (§4.2: "DropPath regularization is applied within both the CMOGA and MambaSync modules").

**MogaEncoder** (§3.1, Fig. 1; Lite-Mono's layout with CDC → CMOGA and LGFI → MambaSync, §2):

* stage 1 (1/2): a 3×3 convolution with stride 2 and a 3×3 convolution, BatchNorm + GELU, C₁ channels;
* stage 2 (1/4): stage 1 concatenated with the average-pooled image, a strided 3×3 convolution to C₂;
* stages 3 and 4 (1/8, 1/16): the previous stage's output, its input (the strided convolution's output:
  the "cascading features from previous downsampling layers") and the pooled image, concatenated, a
  strided 3×3 convolution to C₃ / C₄.

Each of the stages at 1/4, 1/8 and 1/16 then runs CMOGA blocks with the dilation schedule of §4.5.2:
(1, 2, 3) × n followed by (1, 2, 5) in the first two, three times that in the last — the paper's
"3 × [(1, 2, 3) × n + (1, 2, 5)]" with n = 2 gives 3, 3 and 9 blocks, Lite-Mono's 3 + 3 + 9 CDC blocks.
§3.1 places MambaSync "in the third and fourth stages" and §2 says it replaces Lite-Mono's LGFI (the last
block of each stage): one MambaSync module ends each stage named in ``mamba_stages`` (default 3 and 4,
the text's placement; 2 adds one at 1/4). The paper's Table 1 (channel widths per variant) is not in the
text we have: the widths (48, 48, 88, 136) keep Lite-Mono's 48 channels at 1/2 and 1/4 and are chosen at
1/8 and 1/16 so the whole depth network (this encoder and the decoder of :mod:`orchardgen.selfsup.models`)
has 3.38 M parameters, the paper's 3.4 M for MogaDepth (Tables 2, 3, 5). The channel aggregation expands by
2 (as the small network; with 4 the same widths give 4.8 M), MambaSync's MLP by 4, its HSMSSD has 64
hidden states and ssd_expand = 4 (§3.1.2).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

PUBLISHED_WIDTHS = (48, 48, 88, 136)
"""C₁…C₄ of the published-size encoder (see the module notes: chosen for the paper's 3.4 M)."""
SEED_DEPTH_PARAMETERS = 3.4e6
"""Paper 003, Tables 2, 3 and 5: MogaDepth's parameter count (the depth network)."""


def norm2d(kind: str, ch: int) -> nn.Module:
    """``group``: GroupNorm with one group (batch-size independent) | ``batch``: BatchNorm2d (the paper)."""
    if kind == "group":
        return nn.GroupNorm(1, ch)
    if kind == "batch":
        return nn.BatchNorm2d(ch)
    raise ValueError(f"norm must be 'group' or 'batch', got {kind!r}")


def conv_block(cin: int, cout: int, stride: int = 1, norm: str = "group") -> nn.Sequential:
    """3×3 convolution, norm, GELU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), norm2d(norm, cout), nn.GELU())


def splits(ch: int, n: int = 3) -> list[int]:
    """``ch`` channels in ``n`` groups as equal as they go (the first ones one larger)."""
    base = ch // n
    return [base + (1 if i < ch - base * n else 0) for i in range(n)]


class DropPath(nn.Module):
    """Stochastic depth: in training, each sample's residual branch is dropped with probability ``p`` (and the
    kept ones scaled by 1/(1 − p)); the identity in evaluation or with p = 0."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x):
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.rand((x.shape[0],) + (1,) * (x.dim() - 1), dtype=x.dtype, device=x.device) < keep
        return x * mask / keep


class CMOGA(nn.Module):
    def __init__(self, ch: int, dilations=(1, 2, 3), expand: int = 2, reduction: int = 4, norm: str = "group",
                 layer_scale: float | None = None, drop_path: float = 0.0):
        super().__init__()
        self.norm1 = norm2d(norm, ch)
        self.proj = nn.Conv2d(ch, ch, 1)
        self.gamma_s = nn.Parameter(torch.zeros(1, ch, 1, 1))
        self.gate = nn.Conv2d(ch, ch, 1)
        self.split = splits(ch, len(dilations))
        self.dilations = tuple(int(r) for r in dilations)
        self.dw = nn.ModuleList(nn.Conv2d(c, c, 3, padding=r, dilation=r, groups=c)
                                for c, r in zip(self.split, dilations) if c > 0)
        self.mix = nn.Conv2d(ch, ch, 1)
        self.out_sa = nn.Conv2d(ch, ch, 1)
        hidden = ch * expand
        self.norm2 = norm2d(norm, ch)
        self.fc1 = nn.Conv2d(ch, hidden, 1)
        self.dw2 = nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden)
        self.reduce = nn.Conv2d(hidden, max(hidden // reduction, 1), 1)
        self.restore = nn.Conv2d(max(hidden // reduction, 1), hidden, 1)
        self.gamma_c = nn.Parameter(torch.zeros(1, hidden, 1, 1))
        self.fc2 = nn.Conv2d(hidden, ch, 1)
        if layer_scale is None:
            self.scale_sa = self.scale_ca = None
        else:
            self.scale_sa = nn.Parameter(torch.full((1, ch, 1, 1), float(layer_scale)))
            self.scale_ca = nn.Parameter(torch.full((1, ch, 1, 1), float(layer_scale)))
        self.drop = DropPath(drop_path)

    def forward(self, x):
        y = self.proj(self.norm1(x))
        z = F.gelu(y + self.gamma_s * (y - y.mean((2, 3), keepdim=True)))
        parts = torch.split(z, [c for c in self.split if c > 0], dim=1)
        v = self.mix(torch.cat([dw(p) for dw, p in zip(self.dw, parts)], 1))
        a = self.out_sa(F.silu(self.gate(z)) * F.silu(v))
        sa = x + self.drop(a if self.scale_sa is None else self.scale_sa * a)
        h = F.gelu(self.dw2(self.fc1(self.norm2(sa))))
        h = h + self.gamma_c * (h - F.gelu(self.restore(self.reduce(h))))
        c = self.fc2(h)
        return sa + self.drop(c if self.scale_ca is None else self.scale_ca * c)


def dilation_schedule(n: int = 2, repeats: int = 1) -> list[tuple[int, int, int]]:
    """One stage's CMOGA dilations (§4.5.2): ``repeats`` × [(1, 2, 3) × n + (1, 2, 5)]."""
    return ([(1, 2, 3)] * n + [(1, 2, 5)]) * repeats


class MogaEncoder(nn.Module):
    """RGB (B, 3, H, W) (centred) → features at 1/2, 1/4, 1/8, 1/16 with ``widths`` channels."""

    def __init__(self, widths=PUBLISHED_WIDTHS, n: int = 2, mamba_stages=(3, 4), expand: int = 2,
                 state_dim: int = 64, ssd_expand: int = 4, drop_path: float = 0.2, layer_scale: float = 1e-6):
        super().__init__()
        from orchardgen.selfsup.mambasync import MambaSync

        c1, c2, c3, c4 = (int(w) for w in widths)
        self.widths = (c1, c2, c3, c4)
        self.stem = nn.Sequential(conv_block(3, c1, 2, "batch"), conv_block(c1, c1, 1, "batch"))
        self.down = nn.ModuleList([nn.Conv2d(c1 + 3, c2, 3, 2, 1), nn.Conv2d(2 * c2 + 3, c3, 3, 2, 1),
                                   nn.Conv2d(2 * c3 + 3, c4, 3, 2, 1)])
        schedules = [dilation_schedule(n), dilation_schedule(n), dilation_schedule(n, 3)]
        count = sum(len(s) for s in schedules) + len(mamba_stages)
        rates = [drop_path * i / max(count - 1, 1) for i in range(count)]  # linearly rising, as Lite-Mono
        self.stages = nn.ModuleList()
        k = 0
        for stage, (ch, sched) in enumerate(zip((c2, c3, c4), schedules), start=2):
            blocks = []
            for d in sched:
                blocks.append(CMOGA(ch, d, expand, 4, "batch", layer_scale, rates[k]))
                k += 1
            if stage in mamba_stages:
                blocks.append(MambaSync(ch, state_dim, ssd_expand, layer_scale=layer_scale, drop_path=rates[k]))
                k += 1
            self.stages.append(nn.Sequential(*blocks))

    def forward(self, x):
        f1 = self.stem(x)
        feats = [f1]
        prev = torch.cat([f1, F.avg_pool2d(x, 2)], 1)
        for i, (down, stage) in enumerate(zip(self.down, self.stages)):
            s = down(prev)
            f = stage(s)
            feats.append(f)
            if i + 1 < len(self.down):
                prev = torch.cat([f, s, F.avg_pool2d(x, 2 ** (i + 2))], 1)
        return feats
