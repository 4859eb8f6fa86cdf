"""The DA2-based networks of seeds 001 and 002 at the sizes the papers report, counted without weights.

The models are built on PyTorch's ``meta`` device (shapes only, no memory, no random numbers), so a ViT-L
model of 335 M parameters is counted in a moment. DA2-Small / DA2-Large shapes are Depth Anything V2's:
ViT-S (384 wide, 12 blocks, 6 heads, features of blocks 3/6/9/12, DPT neck 48/96/192/384, fusion 64) and
ViT-L (1024 wide, 24 blocks, 16 heads, blocks 5/12/18/24, neck 256/512/1024/1024, fusion 256), patch 14,
518 × 518 position grid, DPT head hidden 32.

* **MFMDepth** (001): the paper's Table 5 gives 323 M parameters. Its text names both D = 1024 (§3.1) and
  D = 768 with 12 heads (§4.3); a ViT-B model (≈ 98 M with DPT) is far from 323 M and a ViT-L one is
  close, so the count is taken on DA2-Large with the bins module (128 bins).
* **DepthFisheye** (002, Table 4, "Ours-S"): backbone 22.05 M, DAA 1.01 M, DPT head 2.72 M, SFH 0.09 M,
  total 25.88 M; trained: DAA + DPT head + SFH, "14.6 %" (Table 4's own figures give 14.8 %).
"""

from __future__ import annotations

SEED = {
    "mfmdepth_total": 323e6,
    "fisheye_backbone": 22.05e6, "fisheye_daa": 1.01e6, "fisheye_dpt": 2.72e6, "fisheye_sfh": 0.09e6,
    "fisheye_total": 25.88e6, "fisheye_trainable_share": 0.146,
}
"""The seeds' published parameter counts (001 Table 5; 002 Table 4 and §4.4)."""

SHAPES = {
    "small": {"hidden": 384, "layers": 12, "heads": 6, "stages": (3, 6, 9, 12), "neck": (48, 96, 192, 384),
              "fusion": 64},
    "large": {"hidden": 1024, "layers": 24, "heads": 16, "stages": (5, 12, 18, 24), "neck": (256, 512, 1024, 1024),
              "fusion": 256},
}


def da2_config(size: str = "small", kind: str = "relative", max_depth: int = 20):
    """A Depth Anything V2 configuration of DA2-Small or DA2-Large shapes."""
    from transformers import DepthAnythingConfig, Dinov2Config

    s = SHAPES[size]
    bb = Dinov2Config(hidden_size=s["hidden"], num_hidden_layers=s["layers"], num_attention_heads=s["heads"],
                      intermediate_size=4 * s["hidden"], patch_size=14, image_size=518,
                      out_features=[f"stage{i}" for i in s["stages"]], reshape_hidden_states=False)
    return DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=list(s["neck"]), fusion_hidden_size=s["fusion"],
                               head_hidden_size=32, reassemble_hidden_size=s["hidden"], depth_estimation_type=kind,
                               max_depth=int(max_depth))


def _meta_da2(size: str, kind: str):
    import torch
    from transformers import DepthAnythingForDepthEstimation

    with torch.device("meta"):
        return DepthAnythingForDepthEstimation(da2_config(size, kind))


def _n(module) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def mfmdepth_counts(size: str = "large", bins: int = 128) -> dict:
    """Parameters of the bins model (encoder, DPT relative branch and head, metric branch, bins head)."""
    import torch

    from orchardgen.train.bins import BinsDepth

    base = _meta_da2(size, "metric")
    with torch.device("meta"):
        m = BinsDepth(base, bins, 0.05, 20.0)
    return {**m.parameter_counts(), "total": _n(m)}


def fisheye_counts(tune_dpt: bool = True, size: str = "small", rank: int = 32) -> dict:
    """Parameters of DepthFisheye by part, what trains, and the trainable share."""
    import torch

    from orchardgen.train.daa import DAADepth, trainable_share

    base = _meta_da2(size, "relative")
    with torch.device("meta"):
        m = DAADepth(base, head="scaleformer", rank=rank, tune_dpt=tune_dpt)
    c = m.parameter_counts()
    trainable, total = trainable_share(m)
    return {"backbone": c["encoder"], "daa": c["daa"], "dpt": c["dpt"], "sfh": c["scaleformer"], "total": total,
            "trainable": trainable, "trainable_share": trainable / total}
