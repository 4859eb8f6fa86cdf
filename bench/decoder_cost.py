"""Decoder cost of DA2's DPT neck + head against the Lite-FPN head (paper 000) on the same ViT-S-shaped random
encoder (DA2-Small sizes: hidden 384, 12 layers, 6 heads, MLP 1536, stages 3/6/9/12; DPT neck 48/96/192/384,
fusion 64, head 32; Lite-FPN width 64): decoder parameters and FLOPs of one forward pass at 518x518, batch 1.

    .venv/bin/python bench/decoder_cost.py [--size 518] [--width 64]

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` (2 per multiply-add of the matrix products
and convolutions; interpolation, norms, activations and additions are not counted) over the whole forward
pass; the decoder's are the total less the encoder's (``backbone``), so both heads see the identical encoder
outputs. The encoder runs eager attention here, so its FLOPs include the attention products.

What 000 claims and what this measures (this machine's CPU, 2026-12-24): 000 (Figure 8, DA2-Small) reports
95.54 % fewer decoder parameters and 56.99 % fewer decoder GFLOPs, and (Table 4) 24.79 M parameters and 82.4
GFLOPs for the whole DA2 against 22.18 M and 68.9 GFLOPs with Lite-FPNHead (Table 4's last column, 185.6 and
156.3, is the model size in MB, not GFLOPs). Measured here: DPT neck + head 2,728,513 parameters, Lite-FPN
(w64, "finest") 121,985: 95.53 % fewer, and whole models of 24.79 M and 22.18 M, as 000 gives them. The FLOPs
depend on where the output head runs (``head_at``): with it on the x4 level (4 x the patch grid: 148 x 148 at
518, the default), 21.87 GFLOPs (DPT) against 1.28 (Lite-FPN), 94.1 % fewer; in 000's order (p1 "bilinearly
upsampled to the image-scale patch resolution and passed to a compact output head", ``head_at = "image"``),
10.38 GFLOPs, 52.5 % fewer, near 000's 57 % (the head's 3 x 3 convolution at 518 x 518 alone is
2 * 518^2 * 64 * 32 * 9 = 9.9 GFLOPs). 000's whole-model figures differ by 13.5 G where this counter's differ
by 11.5 G (115.3 against 103.8); with its 56.99 % they imply a DPT decoder of about 23.7 G and an encoder of
about 58.7 G, against this counter's 21.9 G and 93.4 G (2 FLOPs per multiply-add): 000's counter counts other
operations or another input size. Both the claim and the measurement are printed.
"""

from __future__ import annotations

import argparse

import torch

CLAIM_PARAM_REDUCTION = 0.9554  # 000, Figure 8 (a)
CLAIM_FLOP_REDUCTION = 0.5699  # 000, Figure 8 (b)


def da2_model(hidden: int = 384, layers: int = 12, heads: int = 6, seed: int = 0):
    """A random DA2 (DPT head) with ViT-S shapes by default; smaller ones for tests."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    stages = [round(layers * k / 4) for k in (1, 2, 3, 4)]
    bb = Dinov2Config(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=heads,
                      intermediate_size=hidden * 4, patch_size=14, image_size=518,
                      out_features=[f"stage{i}" for i in stages], reshape_hidden_states=False)
    neck = [hidden // 8, hidden // 4, hidden // 2, hidden]  # 48, 96, 192, 384 for ViT-S
    cfg = DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=neck, fusion_hidden_size=max(8, hidden // 6),
                              head_hidden_size=max(8, hidden // 12), reassemble_hidden_size=hidden,
                              depth_estimation_type="metric", max_depth=20)
    torch.manual_seed(seed)
    m = DepthAnythingForDepthEstimation(cfg).eval()
    m.backbone.config._attn_implementation = "eager"  # FlopCounterMode sees the attention products
    return m


def forward_flops(model, size: int) -> tuple[int, int]:
    """(total, encoder) FLOPs of one forward pass on a size x size image."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.randn(1, 3, size, size)
    with torch.no_grad(), FlopCounterMode(display=False, depth=None) as fc:
        model(pixel_values=x)
    counts = {k: sum(v.values()) for k, v in fc.get_flop_counts().items()}
    enc = sum(v for k, v in counts.items() if k.endswith(".backbone") and k.count(".") == 1)
    return counts["Global"], enc


def decoder_parameters(model) -> int:
    return sum(p.numel() for n, p in model.named_parameters() if not n.startswith("backbone."))


def compare(size: int = 518, width: int = 64, hidden: int = 384, layers: int = 12, heads: int = 6) -> dict:
    """Decoder parameters and FLOPs of the DPT head and the Lite-FPN heads (000's "finest" smoothing and the
    older "each") on one encoder."""
    from orchardgen.train.litefpn import LiteFPNDepth

    dpt = da2_model(hidden, layers, heads)
    rows = {}
    for name, model in (("dpt", dpt), ("lite_fpn", LiteFPNDepth(dpt, width, "finest").eval()),
                        ("lite_fpn_image", LiteFPNDepth(dpt, width, "finest", head_at="image").eval()),
                        ("lite_fpn_each", LiteFPNDepth(dpt, width, "each").eval())):
        total, enc = forward_flops(model, size)
        rows[name] = {"decoder_params": decoder_parameters(model), "decoder_flops": total - enc,
                      "encoder_flops": enc, "params": sum(p.numel() for p in model.parameters())}
    d, lite = rows["dpt"], rows["lite_fpn"]
    return {"size": size, "width": width, "hidden": hidden, "layers": layers, **rows,
            "param_reduction": 1 - lite["decoder_params"] / d["decoder_params"],
            "flop_reduction": 1 - lite["decoder_flops"] / d["decoder_flops"],
            "flop_reduction_image": 1 - rows["lite_fpn_image"]["decoder_flops"] / d["decoder_flops"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--width", type=int, default=64)
    args = ap.parse_args()
    r = compare(args.size, args.width)
    print(f"ViT-S-shaped random DA2 (hidden {r['hidden']}, {r['layers']} layers), {r['size']}x{r['size']}, batch 1;"
          f" encoder {r['dpt']['encoder_flops'] / 1e9:.2f} GFLOPs")
    for name, label in (("dpt", "DPT neck + head"), ("lite_fpn", f"Lite-FPN w{r['width']}, finest, grid"),
                        ("lite_fpn_image", f"Lite-FPN w{r['width']}, finest, image (000)"),
                        ("lite_fpn_each", f"Lite-FPN w{r['width']}, each (older)")):
        x = r[name]
        print(f"  {label:34s} decoder {x['decoder_params'] / 1e6:7.3f} M params ({x['decoder_params']:,}),"
              f" {x['decoder_flops'] / 1e9:7.2f} GFLOPs; whole model {x['params'] / 1e6:.2f} M")
    print(f"  Lite-FPN (000) vs DPT: {100 * r['param_reduction']:.2f} % fewer decoder parameters"
          f" (000 claims {100 * CLAIM_PARAM_REDUCTION:.2f} %),")
    print(f"  {100 * r['flop_reduction']:.2f} % fewer decoder FLOPs with the output head on the x4 grid,"
          f" {100 * r['flop_reduction_image']:.2f} % with it at the input size (000's order; 000 claims"
          f" {100 * CLAIM_FLOP_REDUCTION:.2f} %)")


if __name__ == "__main__":
    main()
