"""Export speed of every `dataset export` format in frames/s, next to the shard reader's decode speed.

Renders a small dataset (GT-only, two demo Envy trees, the demo scene's arc and stereo sets; 26 frames at
``--resolution``) unless ``--data`` names one, then, in one process, side by side and ``--repeat`` times each
(fastest kept): reading and decoding every frame through ``orchardgen.dataset`` (``for f in ds``), and each export
(files with TIFF, 16-bit PNG and EXR depth, hf, webdataset, coco) into a fresh folder. Frames/s = frames / wall
seconds, every file synced (as the exports write them).

    .venv/bin/python bench/export_speed.py [--data DATA] [--resolution 640x360] [--repeat 2]
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RECIPE = """schema = "orchardgen.dataset/1"
name = "export_bench"
scene = "{scene}"
camera_sets = ["arc", "stereo"]
materials = ["bark_brown"]
samples = 1
gt_only = true
resolution = [{w}, {h}]
seed = 0

[trees]
files = ["{t0}", "{t1}"]

[split]
train = ["envy_s7_000"]
val = ["envy_s7_001"]
"""


def build(tmp: Path, w: int, h: int) -> Path:
    recipe = tmp / "bench.toml"
    recipe.write_text(RECIPE.format(scene=ROOT / "blender_scenes" / "demo.toml", w=w, h=h,
                                    t0=ROOT / "trees" / "envy_s7_000.json", t1=ROOT / "trees" / "envy_s7_001.json"))
    data = tmp / "data"
    subprocess.run([sys.executable, "-m", "orchardgen.cli", "dataset", "build", str(recipe), "--out", str(data)],
                   check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return data


def timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path)
    ap.add_argument("--resolution", default="640x360")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    from orchardgen import dataset
    from orchardgen.dataset import export

    with tempfile.TemporaryDirectory(prefix="export-bench-") as tmp:
        tmp = Path(tmp)
        w, h = (int(x) for x in args.resolution.split("x"))
        data = args.data or build(tmp, w, h)
        ds = dataset.open(data)
        n = len(ds)
        f0 = ds[0]
        print(f"{data}: {n} frames at {f0['width']}x{f0['height']}, best of {args.repeat}")

        def read():
            for f in dataset.open(data):
                f["rgb"], f["depth"], f["labels"]

        k = [0]

        def run(fmt, **opts):
            def go():
                k[0] += 1
                export.export(data, tmp / f"out{k[0]}", fmt, **opts)
            return go

        rows = [("shard reader (decode every frame)", read)]
        rows += [(f"files, depth {d}", run("files", depth_format=d)) for d in ("tiff", "png16", "exr")]
        rows += [("hf (Parquet + card)", run("hf")), ("webdataset (tar shards)", run("webdataset")),
                 ("coco (PNG + RLE annotations)", run("coco"))]
        base = None
        for name, fn in rows:
            s = timed(fn, args.repeat)
            fps = n / s
            base = base or fps
            print(f"  {name:36s} {fps:8.1f} frames/s   ({s:.2f} s; {fps / base:.2f}x the reader)")


if __name__ == "__main__":
    main()
