"""Parameter counts of the seeds' networks as built here, next to the papers' figures (issue 34).

    .venv/bin/python bench/model_sizes.py

* MogaDepth (003): the published-size depth network (``depth_net = "mogadepth"``) against the paper's 3.4 M
  (Tables 2, 3, 5), the ResNet-18 pose network (the paper gives no count: ResNet-18 without its classifier is
  11.18 M), and the small default networks beside them;
* MFMDepth (001): the bins model on DA2-Large against Table 5's 323 M (and on DA2-Small);
* DepthFisheye (002): the parts on DA2-Small against Table 4 (backbone 22.05 M, DAA 1.01 M, DPT head 2.72 M,
  SFH 0.09 M, total 25.88 M) and the trainable share with and without the DPT head against §4.4's 14.6 %.

The DA2 models are built on the meta device (:mod:`orchardgen.train.seed_sizes`): no weights, no memory.
"""

from __future__ import annotations

import dataclasses


def rows() -> list[tuple[str, float, float | None, str]]:
    """(network, parameters here, the paper's, note)."""
    from orchardgen.selfsup.config import SelfsupConfig
    from orchardgen.selfsup.moga import SEED_DEPTH_PARAMETERS
    from orchardgen.selfsup.models import SelfsupModel, parameter_counts
    from orchardgen.selfsup.pose_resnet import PoseResNet
    from orchardgen.train.seed_sizes import SEED, fisheye_counts, mfmdepth_counts

    out = []
    small = parameter_counts(SelfsupModel(SelfsupConfig()))
    moga = parameter_counts(SelfsupModel(dataclasses.replace(SelfsupConfig(), depth_net="mogadepth",
                                                             pose_net="resnet18")))
    pose = PoseResNet()
    enc = sum(p.numel() for p in pose.encoder.parameters())
    out += [("MogaDepth depth network (mogadepth)", moga["depth"], SEED_DEPTH_PARAMETERS, "003 Tables 2, 3, 5"),
            ("  small default depth network", small["depth"], None, "configs/selfsup_default.toml"),
            ("MogaDepth pose network (resnet18)", moga["pose"], None, "003 gives none"),
            ("  its ResNet-18 encoder (6-channel input)", enc, 11_176_512 + 9_408,
             "ResNet-18 without classifier 11,176,512 + 9,408 for 3 more input channels"),
            ("  small default pose network", small["pose"], None, "configs/selfsup_default.toml")]
    large, vits = mfmdepth_counts("large"), mfmdepth_counts("small")
    out += [("MFMDepth bins model, DA2-Large", large["total"], SEED["mfmdepth_total"], "001 Table 5"),
            ("  bins module (metric branch + bins head)", large["metric_branch"] + large["bins_head"], None, ""),
            ("MFMDepth bins model, DA2-Small", vits["total"], None, "")]
    fe, frozen = fisheye_counts(True), fisheye_counts(False)
    for part, name in (("backbone", "backbone (frozen)"), ("daa", "distortion-aware adapters"),
                       ("dpt", "DPT neck + head"), ("sfh", "ScaleFormer head"), ("total", "total")):
        out.append((f"DepthFisheye ViT-S {name}", fe[part], SEED[f"fisheye_{part}"], "002 Table 4"))
    out += [("DepthFisheye trainable share, DPT trained (%)", 100 * fe["trainable_share"],
             100 * SEED["fisheye_trainable_share"], "002 §4.4 (Table 4's figures: 14.8 %)"),
            ("DepthFisheye trainable share, DPT frozen (%)", 100 * frozen["trainable_share"], None,
             "configs/fisheye_daa.toml")]
    return out


def main() -> None:
    print(f"{'network':<50} {'here':>14} {'paper':>12} {'diff':>7}  note")
    for name, here, paper, note in rows():
        pct = name.endswith("(%)")
        h = f"{here:.2f}" if pct else f"{here:,.0f}"
        p = "" if paper is None else (f"{paper:.1f}" if pct else f"{paper / 1e6:.2f} M")
        d = "" if paper is None else f"{100 * (here / paper - 1):+.1f}%"
        print(f"{name:<50} {h:>14} {p:>12} {d:>7}  {note}")


if __name__ == "__main__":
    main()
