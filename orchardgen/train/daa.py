"""DepthFisheye (paper 002): distortion-aware adapters beside a frozen DA2's ViT blocks and the ScaleFormer head.

``[model] adapter = "daa"`` and ``head = "scaleformer"`` (configs/fisheye_daa.toml). The base is a frozen
Depth Anything V2 (relative for the ScaleFormer head); its weights never change.

* **Camera embedding** E_c (:mod:`orchardgen.train.fisheye_embed`): real spherical harmonics of every input
  pixel's ray up to order L, averaged over each patch: (N, (L+1)², gh, gw), given to ``forward(camera=…)``.
* **Distortion-aware adapter** beside each block (Eq. 4): ``X_{i+1} = Block_i(X_i) + DAA_i(X_i, E_c)``. The
  query ``Q_i = A_i B_i`` (Eq. 5) has one row per token: A_i (tokens × r) is a learnable grid of the patch
  grid of the base's image size (37 × 37 at 518) plus one row for the class token, resized bilinearly to the
  input's grid as position embeddings are; B_i is r × C. With ``Proj_E`` (C_E → C) of the embedding and the
  values ``V_i = Proj_V(Q_i)``:
  ``O_f = softmax(Q_i X_iᵀ/√C) V_i`` (Eqs. 6, 8; keys: the block's tokens), ``O_c = softmax(Q_i Proj_E(E_c)ᵀ/√C)
  V_i[patches]`` (Eqs. 7, 9; keys: the patches' embeddings, values of the patch tokens), ``DAA_i = Proj_O(O_f
  + O_c)`` (Eq. 10). Proj_E, Proj_V and Proj_O are shared by all layers, A_i and B_i are per layer;
  Proj_O starts at zero, so before the first step the adapted model *is* the frozen base, bit for bit.
* **ScaleFormer head** (§3.4): the last adapter's query Q_N gives the scale queries and the final tokens
  (after the backbone's last layer norm) the memory, both through one shared projection C → 64; a
  transformer decoder (1–2 layers, width 64, 4 heads, feed-forward 256) decodes each query, a linear layer
  and a sigmoid give one scale per query, their mean the image's scale s ∈ (0, 1). Metric depth
  ``= 1 / max(s · disparity, 1 / max_depth)``: the scale multiplies the relative disparity before the
  inversion; the floor keeps depth ≤ ``max_depth`` where the base's ReLU disparity is 0.

With ``head = "dpt"`` (adapters only) the base must be a metric DA2 and its output is the prediction.
``[model] daa_tune_dpt`` also trains the DPT neck and head (the paper's Table 4 counts them as fine-tuned);
by default only the adapters and the scale head train.

Parameter counts on a ViT-S-sized configuration (C = 384, 12 blocks, 518 input, r = 32, L = 3): adapters
975,744 (the paper: 1.01 M; it does not give r), ScaleFormer 91,457 (the paper: 0.09 M).

Saved as ``config.json`` (the base DA2 configuration) + ``model.safetensors`` (base, adapters and head) +
``orchardgen.json`` describing the head (:func:`head_info`), the way :mod:`orchardgen.train.bins` saves.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch
import torch.nn.functional as F
from torch import nn

from orchardgen.errors import InputError
from orchardgen.train import heads

HEADS = ("dpt", "scaleformer")
SFH_WIDTH = 64
SFH_HEADS = 4
SFH_FFN = 256
TINY_DISPARITY = 2.0  # the random tiny relative base's disparity (see tiny_base)


class DistortionAwareAdapters(nn.Module):
    """The adapters of all ``layers`` blocks (Eqs. 5–10): per-layer low-rank queries, shared projections."""

    def __init__(self, layers: int, hidden: int, embed_channels: int = 16, rank: int = 32, grid=(37, 37),
                 prefix_tokens: int = 1):
        super().__init__()
        self.layers, self.hidden, self.rank, self.grid = int(layers), int(hidden), int(rank), tuple(grid)
        self.prefix_tokens = int(prefix_tokens)
        self.a_grid = nn.Parameter(torch.randn(layers, rank, *self.grid) / math.sqrt(rank))
        self.a_prefix = nn.Parameter(torch.randn(layers, prefix_tokens, rank) / math.sqrt(rank))
        self.b = nn.Parameter(torch.randn(layers, rank, hidden))
        self.embed_proj = nn.Linear(embed_channels, hidden)
        self.value_proj = nn.Linear(hidden, hidden)
        self.out_proj = nn.Linear(hidden, hidden)
        nn.init.zeros_(self.out_proj.weight)
        nn.init.zeros_(self.out_proj.bias)

    def query(self, i: int, gh: int, gw: int) -> torch.Tensor:
        """Q_i = A_i B_i, (prefix + gh·gw, C)."""
        a = self.a_grid[i]
        if tuple(a.shape[-2:]) != (gh, gw):
            a = F.interpolate(a[None], size=(gh, gw), mode="bilinear", align_corners=False)[0]
        a = torch.cat([self.a_prefix[i], a.flatten(1).transpose(0, 1)], dim=0)
        return a @ self.b[i]

    def embed(self, camera: torch.Tensor) -> torch.Tensor:
        """Proj_E(E_c): (N, C_E, gh, gw) → (N, gh·gw, C)."""
        return self.embed_proj(camera.flatten(2).transpose(1, 2))

    def forward(self, i: int, x: torch.Tensor, e: torch.Tensor, gh: int, gw: int):
        """DAA_i(X_i, E_c) (N, tokens, C) and Q_i; ``e`` = :meth:`embed` of the camera embedding."""
        n, tokens, _ = x.shape
        q = self.query(i, gh, gw)
        if q.shape[0] != tokens:
            raise ValueError(f"adapter {i}: {tokens} tokens, expected {q.shape[0]} for a {gh}x{gw} patch grid")
        v = self.value_proj(q)
        qn, vn = q.expand(n, -1, -1), v.expand(n, -1, -1)
        o_f = F.scaled_dot_product_attention(qn, x, vn)  # softmax(Q Xᵀ / √C) V
        o_c = F.scaled_dot_product_attention(qn, e.to(qn.dtype), vn[:, self.prefix_tokens:])
        return self.out_proj(o_f + o_c), q


class ScaleFormerHead(nn.Module):
    """Scale queries from the last adapter's query, a small transformer decoder over the final tokens,
    sigmoid, mean: one scale in (0, 1) per image."""

    def __init__(self, hidden: int, layers: int = 1, width: int = SFH_WIDTH, heads: int = SFH_HEADS,
                 ffn: int = SFH_FFN):
        super().__init__()
        self.proj = nn.Linear(hidden, width)
        layer = nn.TransformerDecoderLayer(width, heads, ffn, dropout=0.0, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, int(layers))
        self.out = nn.Linear(width, 1)
        self.layers = int(layers)

    def forward(self, q: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        n = tokens.shape[0]
        t = self.proj(q).expand(n, -1, -1)
        y = self.decoder(t, self.proj(tokens))
        return torch.sigmoid(self.out(y))[..., 0].float().mean(dim=1)


class DAADepth(nn.Module):
    """A frozen DA2 with distortion-aware adapters and (optionally) the ScaleFormer head;
    ``forward(pixel_values, camera=E_c).predicted_depth`` like DA2 (metres), plus ``disparity`` and ``scale``
    with the ScaleFormer head."""

    base_model_prefix = "backbone"  # what peft looks up on the models it wraps

    def __init__(self, base, *, adapter: bool = True, head: str = "scaleformer", sh_order: int = 3, rank: int = 32,
                 scaleformer_layers: int = 1, max_depth: float = 20.0, tune_dpt: bool = False):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        if head == "scaleformer" and not adapter:
            raise ValueError("the ScaleFormer head reads the last adapter's query: it needs the adapters")
        self.backbone, self.neck, self.head = base.backbone, base.neck, base.head
        self.config = base.config
        bb = self.config.backbone_config
        self.patch = int(self.config.patch_size)
        hidden, layers = int(bb.hidden_size), int(bb.num_hidden_layers)
        grid = int(bb.image_size) // int(bb.patch_size)
        self.sh_order, self.head_kind, self.tune_dpt = int(sh_order), head, bool(tune_dpt)
        self.max_depth = float(max_depth)
        self.adapters = (DistortionAwareAdapters(layers, hidden, (sh_order + 1) ** 2, rank, (grid, grid))
                         if adapter else None)
        self.scale_head = ScaleFormerHead(hidden, scaleformer_layers) if head == "scaleformer" else None
        for p in self.backbone.parameters():
            p.requires_grad_(False)
        for m in (self.neck, self.head):
            for p in m.parameters():
                p.requires_grad_(self.tune_dpt)
        self.train()

    @property
    def needs_camera(self) -> bool:
        return self.adapters is not None

    @property
    def prediction_kind(self) -> str:
        """What ``predicted_depth`` is: ``metric`` (the scale head, or a metric base) or ``disparity``."""
        if self.scale_head is not None or getattr(self.config, "depth_estimation_type", "metric") == "metric":
            return "metric"
        return "disparity"

    def train(self, mode: bool = True):
        super().train(mode)
        self.backbone.eval()  # frozen: no dropout or drop-path, ever
        if not self.tune_dpt:
            self.neck.eval()
            self.head.eval()
        return self

    def encode(self, pixel_values, camera=None):
        """The backbone with the adapters: (feature maps for the neck, last query, final tokens)."""
        bb = self.backbone
        h, w = pixel_values.shape[-2:]
        gh, gw = h // self.patch, w // self.patch
        x = bb.embeddings(pixel_values)
        e = None
        if self.adapters is not None:
            if camera is None:
                raise ValueError("the distortion-aware adapters need the camera embedding: forward(camera=...)")
            if tuple(camera.shape[-2:]) != (gh, gw):
                raise ValueError(f"camera embedding grid {tuple(camera.shape[-2:])} is not the patch grid {(gh, gw)}")
            e = self.adapters.embed(camera.to(x.device))
        hidden, q = [x], None
        for i, layer in enumerate(bb.encoder.layer):
            y = layer(x)
            if self.adapters is not None:
                d, q = self.adapters(i, x, e, gh, gw)
                y = y + d
            hidden.append(y)
            x = y
        maps = []
        for stage, hs in zip(bb.stage_names, hidden):
            if stage in bb.out_features:
                if bb.config.apply_layernorm:
                    hs = bb.layernorm(hs)
                if bb.config.reshape_hidden_states:
                    hs = hs[:, 1:].reshape(hs.shape[0], gh, gw, -1).permute(0, 3, 1, 2).contiguous()
                maps.append(hs)
        return maps, q, bb.layernorm(x)

    def forward(self, pixel_values, camera=None, **_):
        h, w = pixel_values.shape[-2:]
        gh, gw = h // self.patch, w // self.patch
        maps, q, tokens = self.encode(pixel_values, camera)
        disparity = self.head(self.neck(maps, gh, gw), gh, gw)
        if self.scale_head is None:
            return SimpleNamespace(predicted_depth=disparity)
        s = self.scale_head(q, tokens)
        depth = 1.0 / (s[:, None, None] * disparity.float()).clamp_min(1.0 / self.max_depth)
        return SimpleNamespace(predicted_depth=depth, disparity=disparity, scale=s)

    def parameter_counts(self) -> dict:
        def n(m):
            return 0 if m is None else sum(p.numel() for p in m.parameters())

        return {"encoder": n(self.backbone), "dpt": n(self.neck) + n(self.head), "daa": n(self.adapters),
                "scaleformer": n(self.scale_head)}


def _core(model) -> DAADepth:
    return next(m for m in model.modules() if isinstance(m, DAADepth))


SEED_TRAINABLE_SHARE = 0.146
"""Paper 002, §4.4: DAA + DPT head + SFH, "14.6 % of the total parameters" of the ViT-S model (its Table 4's
own figures, (1.01 + 2.72 + 0.09) / 25.88, give 14.8 %)."""


def trainable_share(model) -> tuple[int, int]:
    """(trainable, total) parameters of the DepthFisheye model inside ``model``."""
    core = _core(model)
    return (sum(p.numel() for p in core.parameters() if p.requires_grad),
            sum(p.numel() for p in core.parameters()))


def describe(model) -> str:
    """One line: the parameter counts by part, what trains and its share of the whole."""
    core = _core(model)
    c = core.parameter_counts()
    n_train, n_total = trainable_share(core)
    trains = ["adapters"] + (["ScaleFormer head"] if core.scale_head is not None else []) + (
        ["DPT neck and head"] if core.tune_dpt else [])
    return (f"DepthFisheye: frozen encoder {c['encoder']:,}, DPT neck and head {c['dpt']:,}"
            f"{'' if core.tune_dpt else ' (frozen)'}, distortion-aware adapters {c['daa']:,}"
            f" (rank {core.adapters.rank}, SH order {core.sh_order}), ScaleFormer head {c['scaleformer']:,};"
            f" training {', '.join(trains)}: {n_train:,} of {n_total:,} parameters ({100 * n_train / n_total:.1f} %;"
            f" the paper, DPT trained, ViT-S: {100 * SEED_TRAINABLE_SHARE:.1f} %)")


def head_info(model) -> dict:
    """What ``orchardgen.json`` records of a DepthFisheye model (read back by :func:`load`)."""
    core = _core(model)
    return {"head": core.head_kind, "adapter": "daa" if core.adapters is not None else "none",
            "sh_order": core.sh_order, "daa_rank": core.adapters.rank if core.adapters is not None else None,
            "scaleformer_layers": core.scale_head.layers if core.scale_head is not None else None,
            "max_depth": core.max_depth, "daa_tune_dpt": core.tune_dpt,
            "depth_kind": "frame", "depth_kind_note": "predicts each frame's own depth kind: range for fisheye"
                                                      " frames, planar for pinhole frames",
            "parameters": core.parameter_counts()}


save = heads.save_config_and_weights  # config.json + model.safetensors


def load(directory, info: dict) -> DAADepth:
    """A saved DepthFisheye model; ``info`` is the ``model_info`` of its ``orchardgen.json``."""
    from safetensors.torch import load_file
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    cfg = DepthAnythingConfig.from_pretrained(str(directory), local_files_only=True)
    m = DAADepth(DepthAnythingForDepthEstimation(cfg), adapter=info.get("adapter", "daa") == "daa",
                 head=info.get("head", "scaleformer"), sh_order=int(info.get("sh_order", 3)),
                 rank=int(info.get("daa_rank") or 32), scaleformer_layers=int(info.get("scaleformer_layers") or 1),
                 max_depth=float(info.get("max_depth", 20.0)), tune_dpt=bool(info.get("daa_tune_dpt", False)))
    m.load_state_dict(load_file(str(directory / "model.safetensors")))
    return m


def tiny_base(kind: str = "relative", seed: int = 0, max_depth: int = 20, **size):
    """A small random DA2 (:func:`orchardgen.train.da2.tiny_config`) of ``kind`` relative or metric; the
    relative one's output bias is :data:`TINY_DISPARITY`, so its depth 1 / (s · disparity) starts in metres."""
    from transformers import DepthAnythingForDepthEstimation

    from orchardgen.train.da2 import tiny_config, use_fused_attention

    cfg = tiny_config(max_depth, **size)
    cfg.depth_estimation_type = kind
    torch.manual_seed(seed)
    m = use_fused_attention(DepthAnythingForDepthEstimation(cfg))
    if kind == "relative":  # random weights give disparities of ~1e-5; a pretrained DA2's are of order 1
        with torch.no_grad():
            m.head.conv3.bias.fill_(TINY_DISPARITY)
    return m


def make_model(cfg, weights: str | None = None):
    """(model, info) for a training configuration with ``adapter = "daa"``: the frozen base from
    ``weights or cfg.init`` (``tiny``: a small random DA2, not pretrained; a Hugging Face directory; an
    official ``.pth`` with ``--checkpoint-kind``: the whole model), adapters and head around it. A saved
    DepthFisheye run continues as it was built."""
    from orchardgen.train.da2 import build_model

    source = weights or cfg.init
    want = "relative" if cfg.head == "scaleformer" else "metric"
    if source in ("tiny", "da2-tiny"):
        base = tiny_base(want, cfg.seed, cfg.max_depth)
        info = {"source": "tiny", "pretrained": False, "note": f"random tiny {want} configuration, not pretrained"}
    else:
        base, info = build_model(source, seed=cfg.seed, max_depth=cfg.max_depth, for_training=False)
        if isinstance(base, DAADepth):
            return base, info
        kind = getattr(base.config, "depth_estimation_type", "metric")
        if kind != want:
            raise InputError(f"[model] head = {cfg.head!r}: {source} is a {kind} Depth Anything V2; "
                             + ("the ScaleFormer head scales a relative (disparity) model" if want == "relative"
                                else "adapters with the DPT head need a metric model"))
        if not hasattr(base, "neck") or not hasattr(base, "backbone"):
            raise InputError(f"[model] adapter = \"daa\": {source} is not a plain Depth Anything V2 model")
    torch.manual_seed(cfg.seed)
    model = DAADepth(base, adapter=True, head=cfg.head, sh_order=cfg.sh_order, rank=cfg.daa_rank,
                     scaleformer_layers=cfg.scaleformer_layers, max_depth=cfg.max_depth, tune_dpt=cfg.daa_tune_dpt)
    return model, {**info, **{k: v for k, v in head_info(model).items() if k != "parameters"}}


heads.register(heads.Head("daa", make=make_model, save=save, load=load, info=head_info,
                          describe=lambda m, cfg: describe(m), config_names=("scaleformer",)))
