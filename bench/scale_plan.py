"""Planning and finishing at the paper's size (issue 20, "Scale").

1. ``dataset plan`` of the paper's full set, datasets/paper_spur.toml (100 trees x 4 barks x the families cam,
   box_cam, box_ref: 1,200 tasks, 136,800 frames): in-process (``plan.resolve``) from nothing (the recipe's 100
   generated Envy trees) and with ``--trees DIR`` (the same 100 trees as files, as the lab's trees come), and
   the CLI end to end (process start included, ``--no-estimate``).
2. The same set split the seed's way, one camera set per camera position (cam1..cam10, box_cam1..box_cam8 and
   box: 19 sets of 6 heights x views c, l, r = 18 frames; written here as ``levels`` shots, 32x18, GT only):
   100 trees x 4 barks x 19 = 7,600 tasks, 136,800 frames. Planned through the CLI, then every task is
   finished by fabrication: ONE task is rendered for real by ``dataset build`` (Blender), and each of the
   7,600 tasks gets a shard written by the shard writer from that task's rows with the task's own ids (frame,
   group, tree, split, material, camera set, seed, and the same in meta_json) and a sidecar written by
   ``shard.write_sidecar`` (sha256, size, rows, config hash, frame ids): what ``status``, ``finalize`` and
   ``validate`` read, and all of it passes their checks; each new shard is then checked on its own and
   stamped as ``run_task`` does (``build.check_done_task``). Then ``dataset status``, ``status --full``,
   ``finalize`` (first: sha256 of every shard, the stamps, the cross-shard checks, then dataset.json; again:
   manifest unchanged), and with ``--cold`` / ``--validate`` a finalize without stamps and ``dataset
   validate`` (both read and check every row), each through the CLI (process start included).

    .venv/bin/python bench/scale_plan.py [--trees 100] [--skip-paper] [--plan-only] [--cold] [--validate] [--keep DIR]

Targets: plan < 10 s; status and finalize over 7,600 sidecars < 30 s.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MATERIALS = ["bark_brown", "bark_brown_02", "willow_bark", "willow_bark_02"]
#: The seed's per-position families: cam1..cam10, box_cam1..box_cam8 (with the box), box (no box object).
PER_POSITION_SETS = [(f"cam{i}", False) for i in range(1, 11)] + [(f"box_cam{i}", True) for i in range(1, 9)] \
    + [("box_ref", False)]
HEIGHTS = [0.85, 1.426465145111084, 2.002930290222168, 2.579395435333252, 3.1558605804443363, 3.73232572555542]
"""The seed's heights: ``linspace(0.85, 3.73232572555542, 6)``."""


LAST = {"cpu": 0.0}  # CPU seconds of the last cli() call (its process and the workers it waited for)


def cli(*args, check: bool = True) -> tuple[float, subprocess.CompletedProcess]:
    """Run ``orchardgen ARGS`` in a fresh process: (wall seconds, result); its CPU seconds in LAST."""
    c0 = cpu_seconds()
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "orchardgen.cli", *map(str, args)], capture_output=True, text=True,
                         cwd=ROOT)
    dt = time.perf_counter() - t0
    LAST["cpu"] = cpu_seconds() - c0
    if check and res.returncode != 0:
        raise SystemExit(f"orchardgen {' '.join(map(str, args))}: exit {res.returncode}\n{res.stderr[-3000:]}")
    return dt, res


def write_trees(out: Path, n: int, arch: str = "envy", seed: int = 7) -> Path:
    """``n`` generated trees (the recipe's ``generate``) as tree files in ``out``."""
    from orchardgen.trees import model
    from orchardgen.trees.procedural import generate

    out.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        tree = generate(arch, seed, i)
        (out / f"{tree.tree_id}.json").write_text(model.dumps(tree))
    return out


def per_position_scene(path: Path, sets=PER_POSITION_SETS, heights=HEIGHTS, stereo: bool = True) -> Path:
    """The paper's scene (blender_scenes/paper.toml, up to its camera sets) with one camera set per camera
    position: ``levels`` shots (6 heights, the seed's offset along the row normal and orientation, stereo +
    centre)."""
    text = (ROOT / "blender_scenes" / "paper.toml").read_text()
    head = text[:text.index("[camera_sets.")]
    head = head.replace('name = "paper"', 'name = "paper_per_position"')
    out = [head]
    for name, box in sets:
        out.append(f"[camera_sets.{name}]\n" + ("box = true\n" if box else ""))
        out.append(f"[[camera_sets.{name}.shots]]\ntype = \"levels\"\nheights = {json.dumps(heights)}\n"
                   "distance = 2.5\noffset_max = 0.35\noffset_mode = \"row_normal\"\norientation = \"reference\"\n"
                   "pitch_down_deg = 1.8\n"
                   + ("stereo_baseline = 0.24\nstereo_centre = true\n" if stereo else "") + "\n")
    path.write_text("".join(out))
    return path


def per_position_recipe(path: Path, scene: Path, sets=PER_POSITION_SETS, materials=MATERIALS,
                        resolution=(32, 18)) -> Path:
    """A dataset recipe of the per-position scene: every set, the four barks, tiny GT-only frames (trees:
    ``--trees DIR``)."""
    names = ", ".join(f'"{n}"' for n, _ in sets)
    mats = ", ".join(f'"{m}"' for m in materials)
    rel = os.path.relpath(scene, path.parent)
    path.write_text(f'schema = "orchardgen.dataset/1"\nname = "{path.stem}"\nscene = "{rel}"\n'
                    f"camera_sets = [{names}]\nmaterials = [{mats}]\nresolution = {list(resolution)}\n"
                    "gt_only = true\nseed = 0\n")
    return path


# ------------------------------------------------------------------------------------------- fabrication

def template(data: Path) -> tuple[dict, dict, list[dict]]:
    """The task, sidecar and rows of the one finished task of a dataset (the real render)."""
    from orchardgen.dataset import plan as plans
    from orchardgen.dataset import shard as shards

    import pyarrow.parquet as pq

    plan = plans.load_plan(data)
    for t in plan["tasks"]:
        if shards.verify_task(data, t) is None:
            rows = pq.read_table(str(shards.shard_path(data, t))).to_pylist()
            return t, shards.read_sidecar(data, t), rows
    raise SystemExit(f"{data}: no finished task to copy")


def task_rows(task: dict, tmpl_task: dict, rows: list[dict]) -> list[dict]:
    """The template's rows under ``task``'s ids (frame and group ids keep the template's shot/view suffixes
    when the frame counts agree)."""
    n = task["frames"]
    old = tmpl_task["task_id"] + "."
    out = []
    for i in range(n):
        r = dict(rows[i % len(rows)])
        same = len(rows) == n
        fid = task["task_id"] + "." + (r["frame_id"][len(old):] if same else f"{i:04d}.c")
        gid = task["task_id"] + "." + (r["group_id"][len(old):] if same else f"g{i:04d}")
        ids = {"frame_id": fid, "group_id": gid, "tree_id": task["tree_id"], "split": task["split"],
               "material": task["material"], "camera_set": task["camera_set"], "seed": task["seed"]}
        r.update(ids)
        meta = json.loads(r["meta_json"])
        meta.update({k: v for k, v in ids.items() if k in meta})
        r["meta_json"] = json.dumps(meta, sort_keys=True)
        out.append(r)
    return out


_fab: dict = {}


def _fabricate_one(task: dict) -> None:
    from orchardgen.dataset import shard as shards

    data, tmpl_task, sidecar, rows, codec = (_fab[k] for k in ("data", "task", "sidecar", "rows", "codec"))
    mine = task_rows(task, tmpl_task, rows)
    meta = json.loads(mine[0]["meta_json"])
    shards.write(shards.shard_path(data, task), iter(mine), len(mine), shards.file_metadata(task, meta, codec))
    extra = {k: v for k, v in sidecar.items() if k not in ("schema", "task_id", "task_index", "shard", "rows",
                                                            "bytes", "sha256", "config_hash", "seed")}
    extra["frames"] = [r["frame_id"] for r in mine]
    sidecar = shards.write_sidecar(data, task, len(mine), extra)
    if _fab["check"]:  # what run_task does after the sidecar: the shard's own checks, a stamp
        from orchardgen.dataset.build import check_done_task

        check_done_task(data, task, sidecar)


def fabricate(data: Path, workers: int = 2, check: bool = True, source: Path | None = None) -> int:
    """Finish every unfinished task of ``data`` from its one finished task, or from the first finished task of
    the dataset ``source`` (see the module notes); with ``check``, each new shard is checked and stamped as
    ``run_task`` does (build.check_done_task)."""
    from orchardgen.dataset import plan as plans
    from orchardgen.dataset import shard as shards

    plan = plans.load_plan(data)
    tmpl_task, sidecar, rows = template(source or data)
    codec = plan["render"].get("rgb_codec", "zstd")
    _fab.update(data=data, task=tmpl_task, sidecar=sidecar, rows=rows, codec=codec, check=check)
    todo = [t for t in plan["tasks"] if shards.verify_task(data, t, full=False) is not None]
    if workers > 1 and len(todo) > 50:
        import multiprocessing

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            list(pool.map(_fabricate_one, todo, chunksize=64))
    else:
        for t in todo:
            _fabricate_one(t)
    return len(todo)


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (less sensitive to a shared machine than wall time)."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _stamp_one(task: dict) -> int:
    from orchardgen.dataset import shard as shards
    from orchardgen.dataset.build import check_done_task

    return len(check_done_task(_fab["data"], task, shards.read_sidecar(_fab["data"], task)))


def stamp_all(data: Path, workers: int = 2) -> None:
    """build.check_done_task for every done task (what run_task does after each sidecar)."""
    import multiprocessing

    from orchardgen.dataset import plan as plans

    _fab["data"] = data
    tasks = plans.load_plan(data)["tasks"]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        bad = sum(pool.map(_stamp_one, tasks, chunksize=64))
    if bad:
        raise SystemExit(f"{data}: {bad} problems in the fabricated shards")


def render_one(recipe: Path, data: Path, trees: Path) -> float:
    """Render the first task of the plan for real (``dataset build`` of a one-task slice). Returns seconds."""
    from orchardgen.dataset import plan as plans

    n = plans.load_plan(data)["totals"]["tasks"]
    dt, res = cli("dataset", "build", recipe, "--out", data, "--trees", trees, "--task-index", 0, "--num-tasks", n)
    return dt


# ------------------------------------------------------------------------------------------------ main

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trees", type=int, default=100, help="trees (the paper's 100)")
    ap.add_argument("--skip-paper", action="store_true", help="skip part 1 (paper_spur.toml)")
    ap.add_argument("--plan-only", action="store_true", help="only the plans (no render, shards, status, finalize)")
    ap.add_argument("--cold", action="store_true", help="also finalize without stamps (reads every row: minutes)")
    ap.add_argument("--validate", action="store_true", help="also time dataset validate (every row: minutes)")
    ap.add_argument("--keep", help="work in this directory and keep it (default: a temp dir, removed)")
    args = ap.parse_args()
    from orchardgen.dataset import plan as plans
    from orchardgen.dataset import recipe as drecipes

    work = Path(args.keep or tempfile.mkdtemp(prefix="scale_plan-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        trees = write_trees(work / "trees", args.trees)
        print(f"setup: {args.trees} generated Envy trees written in {time.perf_counter() - t0:.1f} s", flush=True)
        print(f"cpus: {len(os.sched_getaffinity(0))} (planning workers: {plans.workers()}),"
              f" load average {os.getloadavg()[0]:.1f}", flush=True)
        if not args.skip_paper:
            paper = ROOT / "datasets" / "paper_spur.toml"
            t0, c0 = time.perf_counter(), cpu_seconds()
            doc, _ = plans.resolve(drecipes.load(paper))
            dt_gen, cpu_gen = time.perf_counter() - t0, cpu_seconds() - c0
            t0, c0 = time.perf_counter(), cpu_seconds()
            doc2, _ = plans.resolve(drecipes.load(paper, trees_dir=trees))
            dt_files, cpu_files = time.perf_counter() - t0, cpu_seconds() - c0
            tot = doc["totals"]
            print(f"paper plan (paper_spur.toml): {tot['tasks']} tasks, {tot['frames']} frames, {tot['trees']} trees",
                  flush=True)
            print(f"plan in-process, generated trees (from nothing): {dt_gen:.2f} s, {cpu_gen:.1f} CPU s", flush=True)
            print(f"plan in-process, --trees DIR: {dt_files:.2f} s, {cpu_files:.1f} CPU s"
                  f" (same plan: {doc2['sha256'] == doc['sha256']})",
                  flush=True)
            dt, _ = cli("dataset", "plan", paper, "--out", work / "paper", "--no-estimate")
            print(f"dataset plan CLI end to end, generated trees: {dt:.2f} s, {LAST['cpu']:.1f} CPU s", flush=True)
            dt, _ = cli("dataset", "plan", paper, "--out", work / "paper_files", "--trees", trees, "--no-estimate")
            print(f"dataset plan CLI end to end, --trees DIR: {dt:.2f} s, {LAST['cpu']:.1f} CPU s", flush=True)

        scene = per_position_scene(work / "paper_per_position_scene.toml")
        recipe = per_position_recipe(work / "paper_per_position.toml", scene)
        data = work / "per_position"
        dt, res = cli("dataset", "plan", recipe, "--out", data, "--trees", trees, "--no-estimate")
        plan = plans.load_plan(data)
        tot = plan["totals"]
        print(f"per-position plan: {tot['tasks']} tasks, {tot['frames']} frames, {tot['trees']} trees", flush=True)
        print(f"dataset plan CLI end to end, per-position set, --trees DIR: {dt:.2f} s, {LAST['cpu']:.1f} CPU s",
              flush=True)
        if args.plan_only:
            return
        dt = render_one(recipe, data, trees)
        t0 = time.perf_counter()
        n = fabricate(data, check=False)
        print(f"setup: one task rendered by dataset build in {dt:.1f} s; {n} tasks fabricated from it in"
              f" {time.perf_counter() - t0:.1f} s", flush=True)
        t0 = time.perf_counter()
        c0 = cpu_seconds()
        stamp_all(data)
        print(f"each shard checked on its own and stamped, as run_task does when a task is done (here in one pass,"
              f" 2 processes): {time.perf_counter() - t0:.1f} s, {cpu_seconds() - c0:.1f} CPU s"
              f" ({tot['frames'] / max(cpu_seconds() - c0, 1e-9):.0f} rows per CPU s)", flush=True)
        size = sum(p.stat().st_size for p in (data / "shards").rglob("*.parquet"))
        print(f"shards: {tot['tasks']} files, {size / 1e6:.0f} MB", flush=True)
        dt, res = cli("dataset", "status", data)
        print(f"dataset status ({res.stdout.splitlines()[0]}): {dt:.2f} s, {LAST['cpu']:.1f} CPU s", flush=True)
        dt, res = cli("dataset", "status", data, "--full")
        print(f"dataset status --full ({res.stdout.splitlines()[0]}): {dt:.2f} s, {LAST['cpu']:.1f} CPU s", flush=True)
        (data / "dataset.json").unlink(missing_ok=True)
        dt, res = cli("dataset", "finalize", data)
        print(f"dataset finalize, first (checks, writes dataset.json; {res.stdout.strip()[-40:]}),"
              f" shards stamped by their build: {dt:.2f} s, {LAST['cpu']:.1f} CPU s", flush=True)
        dt, res = cli("dataset", "finalize", data)
        print(f"dataset finalize, again (manifest unchanged): {dt:.2f} s, {LAST['cpu']:.1f} CPU s", flush=True)
        if args.cold:
            (data / "dataset.json").unlink()
            shutil.rmtree(data / ".validated")
            dt, res = cli("dataset", "finalize", data)
            print(f"dataset finalize, first, no stamps (every row read and checked): {dt:.2f} s,"
                  f" {LAST['cpu']:.1f} CPU s", flush=True)
        if args.validate:
            dt, res = cli("dataset", "validate", data)
            print(f"dataset validate (every row; {res.stdout.strip()[-20:]}): {dt:.2f} s, {LAST['cpu']:.1f} CPU s",
                  flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
