"""A Lite-FPN depth head on the DA2 encoder (after paper 000, "Lite-FPNHead"): the DPT neck and head are
replaced by

* 1×1 projections of the four encoder stages to one width, resampled to ×4, ×2, ×1 and ×0.5 of the
  patch grid (the DPT reassemble factors);
* a top-down pyramid: from the coarsest level, upsample bilinearly and add the next finer level
  (p3 = l3 + Up(p4), p2 = l2 + Up(p3), p1 = l1 + Up(p2));
* smoothing, one of two variants (``smoothing``):

  - ``"finest"`` (000's, the default for new models): one depthwise-separable block on the fused finest
    level p1 only: depthwise 3×3 → norm → ReLU → pointwise 1×1 → norm → ReLU. 000 says "normalization"
    without naming it; this is **GroupNorm** (8 groups, or fewer where the width does not divide): the runs
    here train with batches of 2 to 4 crops (the paper configs use 2, split further across DDP ranks), where
    BatchNorm's batch statistics are noisy and differ between training and evaluation, while GroupNorm
    normalises each sample on its own and behaves the same in both. The convolutions before a norm have no
    bias (the norm's shift takes its place);
  - ``"each"`` (models saved before the option): a depthwise-separable 3×3 (with biases, no norms) then ReLU
    after the coarsest level and after each addition;

* a small output head (3×3 conv, ReLU, 1×1 conv, sigmoid × max_depth), at one of two places (``head_at``):

  - ``"grid"`` (the default, and every model saved before the option): on p1 at ×4 the patch grid (148 × 148
    for a 518 crop), its one-channel depth then upsampled to the input size;
  - ``"image"`` (000's order: "the refined feature is then bilinearly upsampled to the image-scale patch
    resolution and passed to a compact output head"): p1 upsampled to the input size first, the head run
    there. Same parameters; the head's 3×3 convolution then costs 2·H·W·9·w·h FLOPs (9.9 G at 518², w 64,
    h 32): the decoder measures 10.4 GFLOPs at 518² against 1.28 G on the grid, a 52.5 % cut against DPT's
    21.9 G where the grid gives 94 % (000 reports 57 %; bench/decoder_cost.py). Not the default: it costs 8×
    the decoder FLOPs and much more activation memory at training crops, and a model saved before the option
    must load as it was trained.

Head parameters, with C the encoder width, w the head width and h = max(8, w // 2):
4 (C w + w) + smoothing + 9 w h + h + h + 1, the smoothing being w² + 13 w for ``"finest"`` (dw 9 w,
pw w², two norms 2 w each) and 4 (w² + 11 w) for ``"each"`` (see :func:`head_parameters`).

Saved as ``config.json`` (the DA2 configuration, for the encoder) + ``model.safetensors`` (encoder and
Lite-FPN weights) + ``orchardgen.json`` naming the head, its width, its smoothing and where its output head
runs (:func:`head_info`); a file without ``lite_fpn_smoothing`` predates the option and loads as ``"each"``,
one without ``lite_fpn_head_at`` as ``"grid"``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import torch.nn.functional as F
from torch import nn

from orchardgen.train import heads

SCALES = (4.0, 2.0, 1.0, 0.5)
SMOOTHING = ("finest", "each")
LEGACY_SMOOTHING = "each"  # what a saved model without the key holds
HEAD_AT = ("grid", "image")
LEGACY_HEAD_AT = "grid"  # what a saved model without the key holds
GROUPS = 8


def norm_groups(width: int) -> int:
    """GroupNorm groups for a width: 8, or the largest count up to 8 that divides it."""
    return math.gcd(GROUPS, width)


class DepthwiseSeparable(nn.Module):
    """The ``"each"`` smoothing: depthwise 3×3, pointwise 1×1, ReLU (no norms)."""

    def __init__(self, width: int):
        super().__init__()
        self.dw = nn.Conv2d(width, width, 3, padding=1, groups=width)
        self.pw = nn.Conv2d(width, width, 1)
        self.act = nn.ReLU()

    def forward(self, x):
        return self.act(self.pw(self.dw(x)))


class SmoothBlock(nn.Module):
    """000's smoothing block: depthwise 3×3 → GroupNorm → ReLU → pointwise 1×1 → GroupNorm → ReLU."""

    def __init__(self, width: int):
        super().__init__()
        self.dw = nn.Conv2d(width, width, 3, padding=1, groups=width, bias=False)
        self.dw_norm = nn.GroupNorm(norm_groups(width), width)
        self.pw = nn.Conv2d(width, width, 1, bias=False)
        self.pw_norm = nn.GroupNorm(norm_groups(width), width)
        self.act = nn.ReLU()

    def forward(self, x):
        return self.act(self.pw_norm(self.pw(self.act(self.dw_norm(self.dw(x))))))


class LiteFPNHead(nn.Module):
    def __init__(self, in_dim: int, width: int, max_depth: float, smoothing: str = "finest", head_at: str = "grid"):
        super().__init__()
        if smoothing not in SMOOTHING:
            raise ValueError(f"lite_fpn_smoothing: must be one of {', '.join(SMOOTHING)}, got {smoothing!r}")
        if head_at not in HEAD_AT:
            raise ValueError(f"lite_fpn_head_at: must be one of {', '.join(HEAD_AT)}, got {head_at!r}")
        self.smoothing, self.head_at = smoothing, head_at
        self.proj = nn.ModuleList([nn.Conv2d(in_dim, width, 1) for _ in SCALES])
        if smoothing == "finest":
            self.smooth = SmoothBlock(width)
        else:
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
        each = self.smoothing == "each"
        p = self.smooth[-1](levels[-1]) if each else levels[-1]
        for i in range(len(levels) - 2, -1, -1):
            p = levels[i] + F.interpolate(p, size=levels[i].shape[-2:], mode="bilinear", align_corners=False)
            if each:
                p = self.smooth[i](p)
        if not each:
            p = self.smooth(p)  # the finest level p1 only
        if self.head_at == "image":  # 000's order: the feature to the input size, then the output head
            p = F.interpolate(p, size=out_size, mode="bilinear", align_corners=False)
            return (self.out(p) * self.max_depth)[:, 0]
        d = self.out(p) * self.max_depth
        return F.interpolate(d, size=out_size, mode="bilinear", align_corners=False)[:, 0]


def head_parameters(in_dim: int, width: int, smoothing: str = "finest") -> int:
    """The Lite-FPN head's parameter count by formula (see the module notes)."""
    h = max(8, width // 2)
    smooth = width * width + 13 * width if smoothing == "finest" else 4 * (width * width + 11 * width)
    return 4 * (in_dim * width + width) + smooth + 9 * width * h + h + h + 1


class LiteFPNDepth(nn.Module):
    """DA2's DINOv2 encoder with a Lite-FPN head; ``forward(pixel_values).predicted_depth`` like DA2."""

    base_model_prefix = "backbone"  # what peft looks up on the models it wraps

    def __init__(self, da2_model, width: int = 64, smoothing: str = "finest", head_at: str = "grid"):
        super().__init__()
        self.backbone = da2_model.backbone
        self.config = da2_model.config
        self.width = width
        self.smoothing, self.head_at = smoothing, head_at
        self.patch = int(self.config.patch_size)
        self.head = LiteFPNHead(self.config.backbone_config.hidden_size, width, getattr(self.config, "max_depth", 20),
                                smoothing, head_at)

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


def head_info(model: LiteFPNDepth) -> dict:
    """What ``orchardgen.json`` records so :func:`load` rebuilds the head."""
    return {"lite_fpn_width": int(model.width), "lite_fpn_smoothing": model.smoothing, "lite_fpn_head_at": model.head_at}


save = heads.save_config_and_weights  # config.json + model.safetensors


def _saved_info(directory) -> dict:
    meta = Path(directory) / "orchardgen.json"
    return json.loads(meta.read_text()).get("model_info", {}) if meta.is_file() else {}


def saved_smoothing(directory) -> str:
    """The smoothing a saved model's ``orchardgen.json`` names (``"each"`` where it names none)."""
    return _saved_info(directory).get("lite_fpn_smoothing", LEGACY_SMOOTHING)


def load(directory, width: int, smoothing: str | None = None) -> LiteFPNDepth:
    """A saved Lite-FPN model; ``smoothing`` None: the one its ``orchardgen.json`` records (and always the
    output head's place it records)."""
    from safetensors.torch import load_file
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    directory = Path(directory)
    cfg = DepthAnythingConfig.from_pretrained(str(directory), local_files_only=True)
    m = LiteFPNDepth(DepthAnythingForDepthEstimation(cfg), width, smoothing or saved_smoothing(directory),
                     _saved_info(directory).get("lite_fpn_head_at", LEGACY_HEAD_AT))
    m.load_state_dict(load_file(str(directory / "model.safetensors")))
    return m


heads.register(heads.Head(
    "lite_fpn", make=heads.wrapping("lite_fpn", lambda m, cfg: LiteFPNDepth(m, cfg.lite_fpn_width, cfg.lite_fpn_smoothing,
                                                                     cfg.lite_fpn_head_at),
                                    head_info),
    save=save, load=lambda d, info: load(d, int(info.get("lite_fpn_width", 64)), info.get("lite_fpn_smoothing")),
    info=head_info, config_names=("lite_fpn",)))
