"""A metric bins head with wavelet convolutions on the DA2 encoder (after paper 001, MFMDepth).

Two branches share the DINOv2 encoder and DA2's reassemble stage (the four image-like feature maps at ×4,
×2, ×1 and ×0.5 of the patch grid, projected to the fusion width by the neck's 3×3 convolutions):

* **relative branch**: DA2's own DPT fusion stage; its finest output (×8 of the patch grid) are the
  relative-depth features;
* **metric branch** (the paper's WBM): on each of the four levels a :class:`WTConv` (Eqs. 18–20), a 1×1
  convolution with ReLU, bilinear resampling to the fused resolution; the four are summed and projected by
  a 1×1 convolution that starts at zero (so the metric branch joins a trained relative branch smoothly);
* **fusion**: relative features + metric features, then the final head: per-pixel logits over B bins
  (a layer norm over the channels, then 1×1 convolutions applied as per-pixel linear layers, Eq. 21),
  softmax (Eq. 22), depth = Σ P(k)·c_k (Eq. 23) at the fused resolution, upsampled bilinearly
  (``align_corners=True``, as DA2's head) to the input size. Depth is a convex combination of the bin
  centres, so it always lies in [d_min, d_max]. The layer norm keeps the logits' scale from following the
  features' (without it the tiny random model's softmax saturated on one bin within a few dozen Adam steps
  and stopped learning).

Bin centres are the midpoints of B equal bins of [d_min, d_max] (``uniform``) or the geometric midpoints of
B log-equal bins (``log``; d_min > 0); they are a buffer saved with the weights.

Two stages (§3.5: "we remove the WBM and only train the backbone network for relative depth estimation ...
Subsequently, we simultaneously train our backbone network and WBM"): with :func:`set_metric_branch` off
the bins module (the metric branch *and* the bins output) is skipped and the prediction is the relative
branch's own output — DA2's DPT depth head (kept inside :class:`BinsHead` as ``relative``, sigmoid ×
d_max) on the fused features: encoder + DPT neck + DPT head, the plain metric DA2; switched on, the metric
branch and the bins output join, the DPT head sits out (no gradient), and all of encoder, neck and bins
module train jointly. Two ways to run the seed's schedule:

* in one run, ``[model] bins_relative_epochs = N``: the first N epochs are stage 1, on the run's data;
* in two runs, stage 1 on the data the user names (the paper: KITTI and NYU), stage 2 on the target data:
  ``da2 train STAGE1 --config (head = "dpt")``, then ``da2 train TARGET --weights STAGE1_RUN/best
  --config (head = "bins")``: :class:`BinsDepth` takes the stage-1 model's encoder, neck and DPT head as
  they were trained (:func:`orchardgen.train.da2.build_model` loads the run's ``best/``).

Saved as ``config.json`` (the DA2 configuration, for the encoder and neck) + ``model.safetensors``
(encoder, neck and bins-head weights, bin centres included) + ``orchardgen.json`` naming the head and its
bins (:func:`head_info`), the way :mod:`orchardgen.train.litefpn` saves.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch
import torch.nn.functional as F
from torch import nn

from orchardgen.train import heads

SPACINGS = ("uniform", "log")


def haar_filters(dtype=torch.float32, device=None) -> torch.Tensor:
    """The four orthonormal 2-D Haar filters (LL, LH, HL, HH) as a (4, 1, 2, 2) tensor."""
    a = 0.5
    f = torch.tensor([[[a, a], [a, a]],
                      [[a, a], [-a, -a]],
                      [[a, -a], [a, -a]],
                      [[a, -a], [-a, a]]], dtype=dtype, device=device)
    return f[:, None]


def haar(x: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) → (N, C, 4, ⌈H/2⌉, ⌈W/2⌉): the Haar transform as a stride-2 depthwise convolution
    (odd sides padded by replicating the last row/column)."""
    n, c, h, w = x.shape
    if h % 2 or w % 2:
        x = F.pad(x, (0, w % 2, 0, h % 2), mode="replicate")
    k = haar_filters(x.dtype, x.device).repeat(c, 1, 1, 1)
    y = F.conv2d(x, k, stride=2, groups=c)
    return y.view(n, c, 4, y.shape[-2], y.shape[-1])


def inverse_haar(y: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The inverse of :func:`haar` (the transposed convolution of the same orthonormal filters), cropped to
    ``size`` = (H, W)."""
    n, c = y.shape[:2]
    k = haar_filters(y.dtype, y.device).repeat(c, 1, 1, 1)
    x = F.conv_transpose2d(y.reshape(n, c * 4, y.shape[-2], y.shape[-1]), k, stride=2, groups=c)
    return x[..., :size[0], :size[1]]


class WTConv(nn.Module):
    """Wavelet-transform convolution: Haar transform (Eq. 18: Y_i = X * ψ_i, four sub-bands), a depthwise 3×3
    convolution on every sub-band of every channel, a learnable scale γ_i per sub-band (Eqs. 19–20), the
    inverse transform, and a residual: ``x + IWT(γ · conv(WT(x)))``."""

    def __init__(self, channels: int, scale_init: float = 0.1):
        super().__init__()
        self.channels = channels
        self.conv = nn.Conv2d(4 * channels, 4 * channels, 3, padding=1, groups=4 * channels)
        self.band_scale = nn.Parameter(torch.full((4,), float(scale_init)))

    def forward(self, x):
        n, c, h, w = x.shape
        y = haar(x)
        hh, ww = y.shape[-2:]
        y = self.conv(y.reshape(n, c * 4, hh, ww)).view(n, c, 4, hh, ww)
        y = y * self.band_scale.view(1, 1, 4, 1, 1)
        return x + inverse_haar(y, (h, w))


def bin_centres(bins: int, d_min: float, d_max: float, spacing: str = "uniform") -> torch.Tensor:
    """The B bin centres (float32): midpoints of equal bins of [d_min, d_max], or geometric midpoints of
    log-equal bins."""
    if spacing not in SPACINGS:
        raise ValueError(f"bin spacing must be one of {SPACINGS}, got {spacing!r}")
    if not (bins >= 1 and d_max > d_min >= 0) or (spacing == "log" and d_min <= 0):
        raise ValueError(f"bins need B >= 1 and 0 {'<' if spacing == 'log' else '<='} d_min < d_max,"
                         f" got B={bins}, [{d_min}, {d_max}]")
    if spacing == "uniform":
        edges = torch.linspace(float(d_min), float(d_max), bins + 1, dtype=torch.float64)
        c = 0.5 * (edges[:-1] + edges[1:])
    else:
        edges = torch.logspace(torch.log10(torch.tensor(float(d_min), dtype=torch.float64)),
                               torch.log10(torch.tensor(float(d_max), dtype=torch.float64)), bins + 1,
                               dtype=torch.float64)
        c = torch.sqrt(edges[:-1] * edges[1:])
    return c.float()


def expected_depth(logits: torch.Tensor, centres: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Logits with the B bins on axis ``dim`` ((N, B, H, W) by default) → depth Σ softmax(z)_k · c_k
    (Eqs. 22–23) without that axis, in float32 also under autocast (bfloat16 would round metres to about
    3 significant digits)."""
    with torch.autocast(device_type=logits.device.type, enabled=False):
        p = torch.softmax(logits.float().movedim(dim, -1), dim=-1)
        return p @ centres.float()


class BinsHead(nn.Module):
    """The metric branch, the fusion and the bins output (see the module notes). ``forward(fused, levels,
    out_size)``: ``fused`` the relative branch's (N, C, h, w) features, ``levels`` the four (N, C, ·, ·)
    neck features."""

    def __init__(self, width: int, bins: int = 128, d_min: float = 0.05, d_max: float = 20.0,
                 spacing: str = "uniform", levels: int = 4, relative: nn.Module | None = None):
        super().__init__()
        self.relative = relative  # stage 1's output: DA2's DPT head (see the module notes)
        self.wt = nn.ModuleList([WTConv(width) for _ in range(levels)])
        self.mix = nn.ModuleList([nn.Sequential(nn.Conv2d(width, width, 1), nn.ReLU()) for _ in range(levels)])
        self.metric_out = nn.Conv2d(width, width, 1)
        nn.init.zeros_(self.metric_out.weight)
        nn.init.zeros_(self.metric_out.bias)
        # Per pixel: layer norm over the channels (the logits' scale no longer follows the features'), then
        # the 1×1 convolutions of Eq. 21, applied as linear layers on channels-last pixels (no copies of the
        # B-bin tensor).
        self.norm = nn.LayerNorm(width)
        self.logits = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, bins))
        self.register_buffer("centres", bin_centres(bins, d_min, d_max, spacing))
        self.bins, self.d_min, self.d_max, self.spacing = int(bins), float(d_min), float(d_max), spacing
        self.metric_branch = True

    def metric_features(self, levels, size):
        m = None
        for f, wt, mix in zip(levels, self.wt, self.mix):
            y = F.interpolate(mix(wt(f)), size=size, mode="bilinear", align_corners=False)
            m = y if m is None else m + y
        return self.metric_out(m)

    def forward(self, fused, levels, out_size):
        if not self.metric_branch:  # stage 1: the relative branch alone, through its own DPT head
            if self.relative is None:
                raise ValueError("stage 1 (metric branch off) needs the relative branch's DPT head")
            patch = int(self.relative.patch_size)
            return self.relative([fused], out_size[0] // patch, out_size[1] // patch)
        x = fused + self.metric_features(levels, fused.shape[-2:])
        d = expected_depth(self.logits(self.norm(x.permute(0, 2, 3, 1))), self.centres, dim=-1)
        d = F.interpolate(d[:, None], size=out_size, mode="bilinear", align_corners=True)[:, 0]
        return d.clamp(self.d_min, self.d_max)  # a convex combination already; guards rounding only

    def parameter_counts(self) -> dict:
        def n(mods):
            return sum(p.numel() for m in mods for p in m.parameters())

        return {"metric_branch": n([self.wt, self.mix, self.metric_out]), "bins_head": n([self.norm, self.logits]),
                "relative_head": n([self.relative]) if self.relative is not None else 0}


class BinsDepth(nn.Module):
    """DA2's DINOv2 encoder and DPT neck with the bins head; ``forward(pixel_values).predicted_depth`` like
    DA2 (metres)."""

    base_model_prefix = "backbone"  # what peft looks up on the models it wraps

    def __init__(self, da2_model, bins: int = 128, d_min: float = 0.05, d_max: float = 20.0,
                 spacing: str = "uniform"):
        super().__init__()
        self.backbone = da2_model.backbone
        self.neck = da2_model.neck
        self.config = da2_model.config
        self.config.depth_estimation_type = "metric"
        self.patch = int(self.config.patch_size)
        relative = da2_model.head  # the DPT depth head: stage 1's output, as a metric DA2 (sigmoid × d_max)
        relative.activation2 = nn.Sigmoid()  # a relative checkpoint's head ends in a ReLU
        relative.max_depth = float(d_max)
        self.head = BinsHead(int(self.config.fusion_hidden_size), bins, d_min, d_max, spacing,
                             len(self.config.neck_hidden_sizes), relative)

    def forward(self, pixel_values, **_):
        h, w = pixel_values.shape[-2:]
        ph, pw = h // self.patch, w // self.patch
        maps = list(self.backbone(pixel_values).feature_maps)
        levels = self.neck.reassemble_stage(maps, ph, pw)
        levels = [conv(f) for conv, f in zip(self.neck.convs, levels)]
        fused = self.neck.fusion_stage(levels)[-1]  # the relative branch: DPT fusion, ×8 of the patch grid
        return SimpleNamespace(predicted_depth=self.head(fused, levels, (ph * self.patch, pw * self.patch)))

    def parameter_counts(self) -> dict:
        def n(m):
            return sum(p.numel() for p in m.parameters())

        return {"encoder": n(self.backbone), "relative_branch": n(self.neck), **self.head.parameter_counts()}


def set_metric_branch(model, on: bool) -> int:
    """Switch the metric branch of every bins head inside ``model`` (DDP and peft wrappers included) on or
    off; returns how many heads were found."""
    heads = [m for m in model.modules() if isinstance(m, BinsHead)]
    for h in heads:
        h.metric_branch = bool(on)
    return len(heads)


def describe(model, relative_epochs: int = 0) -> str:
    """One line: the parameter counts of the bins model inside ``model`` by part, and the schedule."""
    core = next(m for m in model.modules() if isinstance(m, BinsDepth))
    counts = ", ".join(f"{k.replace('_', ' ')} {v:,}" for k, v in core.parameter_counts().items())
    h = core.head
    stage = ""
    if relative_epochs:
        span = "epoch 0" if relative_epochs == 1 else f"epochs 0-{relative_epochs - 1}"
        stage = f"; two-stage: {span} relative branch only (DPT head, no bins module), then joint"
    return f"bins head ({h.bins} {h.spacing} bins on [{h.d_min:g}, {h.d_max:g}] m) parameters: {counts}{stage}"


def head_info(model) -> dict:
    """What ``orchardgen.json`` records of a bins model (read back by :func:`load`)."""
    h = next(m for m in model.modules() if isinstance(m, BinsHead))
    return {"head": "bins", "bins": h.bins, "bins_spacing": h.spacing, "bins_range": [h.d_min, h.d_max],
            "bins_metric_branch": h.metric_branch}


save = heads.save_config_and_weights  # config.json + model.safetensors


def load(directory, info: dict) -> BinsDepth:
    """A saved bins model; ``info`` is the ``model_info`` of its ``orchardgen.json``."""
    from safetensors.torch import load_file
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    cfg = DepthAnythingConfig.from_pretrained(str(directory), local_files_only=True)
    lo, hi = info.get("bins_range", (0.05, 20.0))
    m = BinsDepth(DepthAnythingForDepthEstimation(cfg), int(info.get("bins", 128)), float(lo), float(hi),
                  info.get("bins_spacing", "uniform"))
    missing, unexpected = m.load_state_dict(load_file(str(directory / "model.safetensors")), strict=False)
    metric = info.get("bins_metric_branch", True)
    old = all(k.startswith("head.relative.") for k in missing)  # saved before stage 1 kept the DPT head
    if unexpected or (missing and not (old and metric)):
        raise ValueError(f"weights do not match the bins model (missing {missing[:3]}, unexpected {unexpected[:3]})")
    set_metric_branch(m, metric)
    return m


heads.register(heads.Head(
    "bins", make=heads.wrapping("bins", lambda m, cfg: BinsDepth(m, cfg.bins, *(cfg.bins_range or cfg.depth_range),
                                                                 cfg.bins_spacing), head_info),
    save=save, load=load, info=head_info, describe=lambda m, cfg: describe(m, cfg.bins_relative_epochs),
    begin_epoch=lambda m, cfg, epoch: set_metric_branch(m, epoch >= cfg.bins_relative_epochs), config_names=("bins",)))
