"""``dataset finalize`` over 7,600 stamped shards, with the stamps and with ``--full``, side by side (issue 33).

The per-position set of bench/scale_plan.py (100 trees x 4 barks x 19 camera sets = 7,600 tasks; ``--frames
one``, the default: one view at one height per set, 7,600 frames; ``--frames paper``: 6 heights x views c, l,
r, 136,800 frames) is planned, and every task is finished without Blender: one task's frames are
synthetic (random RGB, depth and labels at 24x16 with a valid K, pose and lens: the frames of
tests/unit/test_columns.py), written by the shard writer; each of the 7,600 tasks gets a shard of those rows under
its own ids and a sidecar (bench/scale_plan.fabricate), and each shard is checked on its own and stamped as
``run_task`` does when a task is done. Then, through the CLI (process start included):

* ``dataset finalize`` (stamps signed by this user's checker: the sha256 of every shard, the stamps, the
  cross-shard checks; no row read again), and
* ``dataset finalize --full`` (stamps ignored: every row of every shard read and checked),

each ``--repeat`` times, alternating, and the median of each is printed.

    .venv/bin/python bench/finalize_speed.py [--trees 100] [--frames one|paper] [--repeat 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import scale_plan as sp  # noqa: E402


def synthetic_template(data: Path) -> int:
    """Finish the plan's first task with synthetic frames (no render); returns its frame count."""
    import numpy as np

    from orchardgen import __version__, frames
    from orchardgen.dataset import plan as plans
    from orchardgen.dataset import shard as shards
    from tests.test_columns import _frame

    plan = plans.load_plan(data)
    t = plan["tasks"][0]
    rng = np.random.default_rng(0)
    work = data / ".work" / t["task_id"]
    fids = []
    for i in range(t["frames"]):
        fid, rgb, depth, labels, meta = _frame(i, t["tree_id"], t["task_id"], "clr"[i % 3], rng)
        meta.update(material=t["material"], camera_set=t["camera_set"], seed=t["seed"],
                    versions={"orchardgen": __version__, "bpy": "synthetic"})
        frames.write(work, fid, rgb, depth, labels, meta)
        fids.append(fid)
    codec = plan["render"].get("rgb_codec", "zstd")
    shards.write(shards.shard_path(data, t), (shards.frame_row(work, fid, t["split"], codec) for fid in fids),
                 len(fids), shards.file_metadata(t, meta, codec))
    shards.write_sidecar(data, t, len(fids), {"versions": {"orchardgen": __version__, "bpy": "synthetic"},
                                              "frames": fids})
    shutil.rmtree(data / ".work")
    return len(fids)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trees", type=int, default=100, help="trees (100: 7,600 tasks)")
    ap.add_argument("--frames", choices=("one", "paper"), default="one", help="frames per shard: 1, or the paper's 18")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each finalize (median printed)")
    ap.add_argument("--keep", help="work in this directory and keep it (default: a temp dir, removed)")
    args = ap.parse_args()
    from orchardgen.dataset import build
    from orchardgen.dataset import plan as plans

    work = Path(args.keep or tempfile.mkdtemp(prefix="finalize_speed-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        trees = sp.write_trees(work / "trees", args.trees)
        scene = sp.per_position_scene(work / "scene.toml", heights=[1.2] if args.frames == "one" else sp.HEIGHTS,
                                      stereo=args.frames != "one")
        recipe = sp.per_position_recipe(work / "recipe.toml", scene)
        data = work / "data"
        build.prepare(recipe, data, trees_dir=trees)
        tot = plans.load_plan(data)["totals"]
        n = synthetic_template(data)
        sp.fabricate(data, check=False)
        sp.stamp_all(data)
        size = sum(p.stat().st_size for p in (data / "shards").rglob("*.parquet"))
        print(f"setup: {tot['tasks']} tasks, {tot['frames']} frames ({n} per shard), {size / 1e6:.0f} MB of shards,"
              f" every shard checked and stamped: {time.perf_counter() - t0:.0f} s", flush=True)
        times = {"stamps": [], "full": []}
        cpu = {"stamps": [], "full": []}
        for _ in range(args.repeat):
            for kind, extra in (("stamps", ()), ("full", ("--full",))):
                (data / "dataset.json").unlink(missing_ok=True)
                dt, res = sp.cli("dataset", "finalize", data, *extra)
                times[kind].append(dt)
                cpu[kind].append(sp.LAST["cpu"])
                print(f"  finalize {' '.join(extra) or '(stamps)'}: {dt:.2f} s, {sp.LAST['cpu']:.1f} CPU s"
                      f" ({res.stdout.strip()[-40:]})", flush=True)
        for kind in times:
            print(f"dataset finalize {'--full' if kind == 'full' else 'with stamps'} over {tot['tasks']} shards:"
                  f" median {statistics.median(times[kind]):.2f} s wall, {statistics.median(cpu[kind]):.1f} CPU s",
                  flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
