"""Calibration speed and memory.

1. Frames per second per core (decode included) for one ``calibrate fit`` and for the full 360-configuration
   ``calibrate sweep`` on a dataset of real 1920x1080 renders (a few frames rendered, repeated as rows)
   with synthetic predictions; the sweep must cost at most 2x one fit. Side by side in the same run (the
   machine may be shared: compare the ratios): reading and decoding alone (what the fit reads through the
   join, nothing scored: the fit's ceiling), the fit that scores from pixels in a second read (the earlier
   way), and ``--jobs 2`` against one process (and, in fresh processes, on a dataset of ``--jobs-rows`` train
   frames in ``--jobs-shards`` shards, large enough that the workers' start is paid off).
2. Peak memory while streaming 2,400 synthetic 1920x1080 frames generated on the fly through the
   per-frame statistics (must stay flat and under 500 MB), against np.linalg.lstsq on the pixels of a
   subset small enough to fit comfortably (under 4 GB).

    .venv/bin/python bench/calib_speed.py [--rows 24] [--stream-frames 2400] [--lstsq-frames 150] [--jobs-rows 240]
"""

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
H, W = 1080, 1920


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM: unlike ru_maxrss it is not inherited across exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic_frame(i: int):
    """GT depth, a trunk mask of ~60k pixels, and a prediction with noise, for frame i."""
    rng = np.random.default_rng(i)
    gt = np.zeros((H, W), np.float32)
    x0 = 800 + (i % 7) * 20
    cols = slice(x0, x0 + 56)
    depth = 2.0 + 0.5 * rng.random() + np.linspace(0, 0.3, H, dtype=np.float32)[:, None]
    gt[:, cols] = depth
    mask = np.zeros((H, W), bool)
    mask[:, cols] = True
    pred = (gt - 0.1) / 1.5 + rng.normal(0, 0.01, (H, W)).astype(np.float32)
    return gt, mask, pred


def stream(n_frames: int) -> dict:
    from orchardgen.lsq import Accumulator

    acc = Accumulator()
    rss = []
    t0 = time.perf_counter()
    for i in range(n_frames):
        gt, mask, pred = synthetic_frame(i)
        m = mask & (gt > 0) & np.isfinite(pred)
        acc.add(pred[m], gt[m])
        if i % max(1, n_frames // 8) == 0:
            rss.append(peak_rss_mb())
    f = acc.fit()
    return {"frames": n_frames, "seconds": time.perf_counter() - t0, "alpha": f.alpha, "beta": f.beta,
            "pixels": acc.w, "max_rss_mb_over_time": rss,
            "peak_rss_mb": peak_rss_mb()}


def lstsq(n_frames: int) -> dict:
    xs, ys = [], []
    t0 = time.perf_counter()
    for i in range(n_frames):
        gt, mask, pred = synthetic_frame(i)
        m = mask & (gt > 0)
        xs.append(pred[m].astype(np.float64))
        ys.append(gt[m].astype(np.float64))
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    del xs, ys
    A = np.stack([x, np.ones_like(x)], axis=1)
    a, b = np.linalg.lstsq(A, y, rcond=None)[0]
    return {"frames": n_frames, "seconds": time.perf_counter() - t0, "alpha": float(a), "beta": float(b),
            "pixels": int(x.size), "peak_rss_mb": peak_rss_mb()}


def child(mode: str, *args) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", mode, *map(str, args)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


def render_frames(tmp: Path) -> tuple[Path, list[str]]:
    """Three real 1080p GT-only frames of the paper's tree (the rows of every bench shard repeat them)."""
    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as recipes
    from orchardgen.scene.run import run_job
    from orchardgen.trees import model

    rec = recipes.load(ROOT / "blender_scenes" / "paper.toml")
    tree_path = ROOT / "trees" / "envy_s7_000.json"
    job = jobs.build(rec, model.load(tree_path), tree_path, rec.camera_sets["arc"], out_dir=tmp / "frames", seed=0,
                     samples=1, gt_only=True)
    job = job.updated(frames=job.frames[:3])
    run_job(job, tmp / ".job.json")
    return tmp / "frames", [f.frame_id for f in job.frames]


def make_dataset(tmp: Path, rows: int, train_trees: int = 2, rgb_codec: str | None = None, rendered=None,
                 pred_compression: str | None = None) -> Path:
    """A dataset of real 1080p renders, ``rows`` train frames over ``train_trees`` trees (one shard each, so
    that ``--jobs`` has shards to share) and a val tree, and predictions with a known calibration. Shards in
    ``rgb_codec`` (default: the dataset recipe's default, as ``dataset build`` writes them; ``png`` stores
    PNG labels, the layout of ``orchardgen.shard/3`` and before) in ``tmp/data_<codec>``; ``rendered``: the
    frames of :func:`render_frames` (rendered here when None); ``pred_compression``: the prediction set's
    Parquet compression (default: what the Writer uses; ``ZSTD`` was the format before)."""
    from orchardgen import atomic
    from orchardgen.dataset import manifest, shard as shards
    from orchardgen.dataset.recipe import DEFAULT_RGB_CODEC
    from orchardgen.depth import predictions
    from orchardgen.depth.predictions import Writer

    codec = rgb_codec or DEFAULT_RGB_CODEC
    frames_dir, ids = rendered or render_frames(tmp)
    data = tmp / (f"data_{codec}" + (f"_pred_{pred_compression}" if pred_compression else ""))
    entries = []
    trees = [("train", f"benchtree_a{k}" if k else "benchtree_a", rows // train_trees + (k < rows % train_trees))
             for k in range(train_trees)]
    trees.append(("val", "benchtree_b", max(2, rows // 4)))
    for split, tree, n_rows in trees:
        base = [shards.frame_row(frames_dir, fid, split, codec) for fid in ids]
        rs = []
        for i in range(n_rows):
            r = dict(base[i % len(base)])
            r.update(frame_id=f"{tree}.f{i:04d}", tree_id=tree, shot=i % len(base))
            rs.append(r)
        task_id = f"{tree}.bark.arc"
        path = data / "shards" / split / tree / f"{task_id}.parquet"
        shards.write(path, iter(rs), len(rs), {"task": {"task_id": task_id}, "rgb_codec": codec})
        entries.append({"path": str(path.relative_to(data)), "task_id": task_id, "tree_id": tree, "split": split,
                        "material": "bark", "camera_set": "arc", "rows": len(rs), "bytes": path.stat().st_size,
                        "sha256": shards.sha256_file(path), "_rows": rs})
    man = {"schema": manifest.MANIFEST_SCHEMA, "name": "bench",
           "splits": {s: [t for sp, t, _ in trees if sp == s] for s in ("train", "val")},
           "shards": [{k: v for k, v in e.items() if k != "_rows"} for e in entries],
           "totals": {"frames": sum(e["rows"] for e in entries)}}
    atomic.write_text(data / "dataset.json", json.dumps(man))
    w = Writer(data, "bench", "metric", {"bench": True})
    rng = np.random.default_rng(0)
    default = predictions.PRED_COMPRESSION
    predictions.PRED_COMPRESSION = pred_compression or default
    try:
        for e in entries:
            def gen(e=e):
                for r in e["_rows"]:
                    g = np.frombuffer(r["depth"], "<f4").reshape(r["height"], r["width"])
                    yield r["frame_id"], ((g - 0.1) / 1.5 + rng.normal(0, 0.01, g.shape)).astype(np.float32)
            w.write_task(e["task_id"], gen())
    finally:
        predictions.PRED_COMPRESSION = default
    w.finish([], [])
    return data


def state_bytes(data, mask: str) -> int:
    """Bytes (pickled) of what ``calibrate fit``'s pass 1 keeps of every frame for pass 2 (its per-frame
    moments and cut points): the only part of its memory that grows with the number of frames."""
    import pickle

    from orchardgen.calib import fit as cfit
    from orchardgen.dataset.select import entries_for

    spec = cfit.FitSpec(mask=mask)
    return sum(len(pickle.dumps((p["moments"], p["cuts"])))
               for p in (cfit._pass1((str(data), "bench", e, spec, "val")) for e in entries_for(data)))


def fit_child(data: str, mask: str, jobs: int) -> dict:
    """One ``calibrate fit`` in this (fresh) process: wall and CPU seconds (this process and its workers),
    and the peak RSS of this process."""
    import threading

    from orchardgen.calib import fit as cfit

    peak = {"RssAnon": 0, "RssFile": 0}
    done = threading.Event()

    def sample():  # the split of the resident memory: anonymous, and pages of the mapped Parquet files
        while not done.wait(0.01):
            for line in Path("/proc/self/status").read_text().splitlines():
                key = line.split(":")[0]
                if key in peak:
                    peak[key] = max(peak[key], int(line.split()[1]) / 1024)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0, c0 = time.perf_counter(), time.process_time()
    cfit.fit(data, "bench", cfit.FitSpec(mask=mask), jobs=jobs)  # its workers are waited for when it returns
    wall = time.perf_counter() - t0
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = {"wall_s": wall, "cpu_s": time.process_time() - c0 + kids.ru_utime + kids.ru_stime,
           "peak_rss_mb": peak_rss_mb()}
    done.set()
    th.join()
    return {**out, "peak_anon_mb": peak["RssAnon"], "peak_file_mb": peak["RssFile"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=24)
    ap.add_argument("--train-trees", type=int, default=2)
    ap.add_argument("--stream-frames", type=int, default=2400)
    ap.add_argument("--lstsq-frames", type=int, default=150)
    ap.add_argument("--jobs-rows", type=int, default=240, help="train frames of the dataset that --jobs 1 and 2 are"
                    " compared on (0: skip)")
    ap.add_argument("--jobs-shards", type=int, default=8, help="its train shards (and one val shard)")
    ap.add_argument("--repeat", type=int, default=3, help="time each step this many times, keep the fastest"
                    " (the machine may be shared)")
    ap.add_argument("--child", nargs="+")
    args = ap.parse_args()
    if args.child:
        mode, *rest = args.child
        if mode == "fit":
            print(json.dumps(fit_child(rest[0], rest[1], int(rest[2]))))
        else:
            print(json.dumps((stream if mode == "stream" else lstsq)(int(rest[0]))))
        return
    from orchardgen.calib import fit as cfit, sweep as sw
    from orchardgen.dataset.recipe import DEFAULT_RGB_CODEC
    from orchardgen.dataset.select import entries_for
    from orchardgen.depth import pairs as dpairs
    from orchardgen.depth.predictions import PredictionSet

    def timed(fn):
        """(wall seconds, CPU seconds of this process) of ``fn()``, the fastest of ``--repeat`` runs, and its
        result."""
        best = None
        for _ in range(max(1, args.repeat)):
            t0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            t = (time.perf_counter() - t0, time.process_time() - c0)
            best = t if best is None else (min(best[0], t[0]), min(best[1], t[1]))
        return best[0], best[1], out

    def decode_only(data) -> float:
        """Read and decode what the fit reads (the GT ⋈ prediction join, its columns), score nothing."""
        ps = PredictionSet(data, "bench")

        def read():
            for _ in dpairs.iter_pairs(data, ps, entries_for(data)):
                pass
        return timed(read)[:2]

    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        rendered = render_frames(tmp)
        data = make_dataset(tmp, args.rows, args.train_trees, rendered=rendered)
        old = make_dataset(tmp, args.rows, args.train_trees, "png", rendered=rendered) \
            if DEFAULT_RGB_CODEC != "png" else None
        zpred = make_dataset(tmp, args.rows, args.train_trees, rendered=rendered, pred_compression="ZSTD")
        frames = json.loads((data / "dataset.json").read_text())["totals"]["frames"]
        for d in (data, old, zpred):  # page cache warm for everyone
            if d is not None:
                for _ in dpairs.iter_pairs(d, PredictionSet(d, "bench"), entries_for(d)):
                    pass
        print(f"shards in the default codec ({DEFAULT_RGB_CODEC}: labels as zstd, what `dataset build` writes);"
              f" rates are wall-clock in this process, CPU-time rates (per CPU-second) beside them; each the"
              f" fastest of {args.repeat} runs")
        for mask in ("trunk", "tree"):
            t_fit, c_fit, _ = timed(lambda: cfit.fit(data, "bench", cfit.FitSpec(mask=mask)))
            t_sweep, c_sweep, res = timed(lambda: sw.sweep(data, "bench", mask))
            t_dec, c_dec = decode_only(data)
            t_two = timed(lambda: cfit.fit(data, "bench", cfit.FitSpec(mask=mask), rescore_pixels=True))[0]
            t_jobs = timed(lambda: cfit.fit(data, "bench", cfit.FitSpec(mask=mask), jobs=2))[0]
            print(f"{frames} frames of 1920x1080, {mask} mask, one process:")
            print(f"  calibrate fit   {t_fit:6.2f} s  {frames / t_fit:6.1f} frames/s per core (one decode per frame,"
                  " decode included)")
            print(f"  calibrate sweep {t_sweep:6.2f} s  {frames / t_sweep:6.1f} frames/s per core,"
                  f" {len(res['rows'])} configurations = {t_sweep / t_fit:.2f}x one fit (target <= 2x)")
            print(f"  read + decode alone {t_dec:6.2f} s  {frames / t_dec:6.1f} frames/s per core: calibrate fit runs at"
                  f" {t_dec / t_fit:.2f}x the decode rate")
            print(f"  calibrate fit scoring from pixels in a second read (the earlier way) {t_two:6.2f} s: one decode"
                  f" per frame is {t_two / t_fit:.2f}x faster")
            print(f"  calibrate fit --jobs 2 {t_jobs:6.2f} s = {t_fit / t_jobs:.2f}x one process ({len(entries_for(data))}"
                  " shards; each fit starts its own workers for its two passes and stops them when it returns:"
                  " their start is included, as in the fresh-process lines below)")
            pairs = []  # fit and sweep one after the other, so that both see the same phase of a shared machine
            for _ in range(2 * max(1, args.repeat)):
                c0 = time.process_time()
                cfit.fit(data, "bench", cfit.FitSpec(mask=mask))
                c1 = time.process_time()
                sw.sweep(data, "bench", mask)
                pairs.append((time.process_time() - c1) / (c1 - c0))
            pairs.sort()
            print(f"  the sweep against one fit run just before it, in CPU time, {len(pairs)} pairs: median"
                  f" {pairs[len(pairs) // 2]:.2f}x (from {pairs[0]:.2f}x to {pairs[-1]:.2f}x; target <= 2x)")
            print(f"  in CPU time: calibrate fit {c_fit:6.2f} s = {frames / c_fit:6.1f} frames per CPU-second"
                  f"{' (target >= 40)' if mask == 'tree' else ''}; read + decode alone {frames / c_dec:6.1f}; the"
                  f" sweep {c_sweep / c_fit:.2f}x one fit")
            if old is not None:
                t_old, c_old, _ = timed(lambda: cfit.fit(old, "bench", cfit.FitSpec(mask=mask)))
                print(f"  calibrate fit on png shards (PNG labels: orchardgen.shard/3 and before) {t_old:6.2f} s"
                      f"  {frames / t_old:6.1f} frames/s per core ({frames / c_old:.1f} per CPU-second) ="
                      f" {t_old / t_fit:.2f}x the {DEFAULT_RGB_CODEC} shards' time")
            t_z, c_z, _ = timed(lambda: cfit.fit(zpred, "bench", cfit.FitSpec(mask=mask)))
            size = {d: sum(p.stat().st_size for p in (d / "predictions" / "bench").glob("*.parquet")) for d in (data, zpred)}
            print(f"  calibrate fit on a zstd prediction set (the format before) {t_z:6.2f} s"
                  f"  {frames / t_z:6.1f} frames/s per core ({frames / c_z:.1f} per CPU-second) = {t_z / t_fit:.2f}x"
                  f" the uncompressed set's time, at {size[zpred] / size[data]:.2f}x its bytes")
        if args.jobs_rows:
            big = make_dataset(tmp / "big", args.jobs_rows, args.jobs_shards, rendered=rendered)
            n_big = json.loads((big / "dataset.json").read_text())["totals"]["frames"]
            for mask in ("tree",):
                one, two = (min((child("fit", big, mask, j) for _ in range(max(1, args.repeat))),
                                key=lambda r: r["wall_s"]) for j in (1, 2))
                print(f"calibrate fit, {mask} mask, {n_big} frames in {args.jobs_shards + 1} shards, each in a fresh"
                      f" process (start and imports excluded, the workers' start included): --jobs 1"
                      f" {one['wall_s']:.2f} s ({n_big / one['wall_s']:.1f} frames/s), --jobs 2 {two['wall_s']:.2f} s"
                      f" ({n_big / two['wall_s']:.1f} frames/s) = {one['wall_s'] / two['wall_s']:.2f}x --jobs 1")
            shutil.rmtree(tmp / "big")
        for mask in ("tree",):
            one, two = (min((child("fit", data, mask, j) for _ in range(max(1, args.repeat))), key=lambda r: r["wall_s"])
                        for j in (1, 2))
            print(f"calibrate fit, {mask} mask, each in a fresh process (start and imports excluded): --jobs 1"
                  f" {one['wall_s']:.2f} s ({frames / one['wall_s']:.1f} frames/s), --jobs 2 {two['wall_s']:.2f} s"
                  f" ({frames / two['wall_s']:.1f} frames/s, {one['wall_s'] / two['wall_s']:.2f}x --jobs 1;"
                  f" {frames / two['cpu_s']:.1f} frames per CPU-second with its workers); peak RSS"
                  f" {one['peak_rss_mb']:.0f} MB with --jobs 1 at {frames} frames")
            state = state_bytes(data, mask)
            print(f"  memory: the fit keeps {state / frames:.0f} bytes per frame until pass 2 (moments, cut points):"
                  f" {state / frames * 2400 / 2 ** 20:.1f} MB more at 2,400 frames, so the peak RSS there is about"
                  f" {one['peak_rss_mb'] + state / frames * (2400 - frames) / 2 ** 20:.0f} MB (target < 500 MB)")
            print(f"  of the peak: anonymous memory at most {one['peak_anon_mb']:.0f} MB, pages of the memory-mapped"
                  f" shard and prediction files at most {one['peak_file_mb']:.0f} MB (one shard's worth at a time:"
                  " bounded by the largest shard, not by the number of frames)")
    s = child("stream", args.stream_frames)
    s_small = child("stream", args.lstsq_frames)
    ls = child("lstsq", args.lstsq_frames)
    print(f"streaming {s['frames']} synthetic 1920x1080 frames ({s['pixels']:.3g} trunk pixels): peak RSS"
          f" {s['peak_rss_mb']:.0f} MB (over time: {', '.join(f'{v:.0f}' for v in s['max_rss_mb_over_time'])} MB),"
          f" {s['frames'] / s['seconds']:.1f} frames/s; alpha {s['alpha']:.5f} beta {s['beta']:.5f}")
    print(f"on {ls['frames']} frames ({ls['pixels']:.3g} pixels): streaming peak RSS {s_small['peak_rss_mb']:.0f} MB, "
          f"np.linalg.lstsq peak RSS {ls['peak_rss_mb']:.0f} MB"
          f" ({ls['peak_rss_mb'] / ls['frames'] * 24000 / 1024:.0f} GB extrapolated to 24,000 frames);"
          f" alpha {ls['alpha']:.5f} vs {s_small['alpha']:.5f}")


if __name__ == "__main__":
    main()
