"""Refinement time per view at 280x512 on the CPU, 1 and 3 stereo pairs, for the shared-CNN U-Net and the
RGB-D refiner on a tiny random DINOv2 encoder.

    .venv/bin/python bench/refine_speed.py [--repeat 3]
"""

import argparse
import time

import torch

from orchardgen.refine.models import DinoRGBDRefiner, StereoUNet, tiny_dino


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    H, W = 280, 512  # DINOv2 needs multiples of 14: it runs at 280x504
    print(f"CPU, {torch.get_num_threads()} threads; inference time per view (forward of a whole group / views)")
    for kind in ("cnn", "dino"):
        for pairs in (1, 3):
            V = 2 * pairs
            w = W if kind == "cnn" else 504
            m = (StereoUNet(V) if kind == "cnn" else DinoRGBDRefiner(tiny_dino(), V)).eval()
            rgb, d = torch.randn(1, V, 3, H, w), torch.rand(1, V, 1, H, w) + 1
            with torch.no_grad():
                m(rgb, d)
                t0 = time.perf_counter()
                for _ in range(args.repeat):
                    m(rgb, d)
            dt = (time.perf_counter() - t0) / args.repeat
            print(f"  {kind:4s} {pairs} pair{'s' if pairs > 1 else ' '} ({V} views, {H}x{w}):"
                  f" {dt / V * 1000:7.1f} ms per view, {dt:6.2f} s per group")


if __name__ == "__main__":
    main()
