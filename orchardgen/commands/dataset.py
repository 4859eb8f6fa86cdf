"""``orchardgen dataset``: plan, build, submit, status, finalize, validate, info, preview, view, export, rectify."""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path

import click

from orchardgen import ids
from orchardgen.commands import group as command_group
from orchardgen.commands.types import FiniteFloat, count, data_argument, jobs_option, render_device_option
from orchardgen.cluster.options import resource_options
from orchardgen.errors import InputError
from orchardgen.vocab import EXIT_FAILED

log = logging.getLogger("orchardgen.dataset")


@command_group("dataset")
def group() -> None:
    """Plan, build, check, read and export datasets.

    Tree-split Parquet datasets: plan and build (locally or as a SLURM array), then check and read.
    Every command but plan, build and submit takes the dataset directory DATA first."""


def _estimate(plan: dict, data_dir: Path) -> dict:
    """Time a short render of the plan's first task (2 frames) and scale it to the whole plan."""
    from orchardgen.dataset.build import task_job
    from orchardgen.scene import job as jobs
    from orchardgen.scene.run import run_job

    threads = jobs.cpu_threads()
    with tempfile.TemporaryDirectory(prefix=".estimate-", dir=data_dir) as tmp:
        job = task_job(data_dir, plan, plan["tasks"][0], tmp, threads)
        job = job.updated(frames=job.frames[:2])
        res = run_job(job, Path(tmp) / ".job.json")
    per_frame = sum(f["frame_s"] for f in res["frames"]) / len(res["frames"])
    per_task = res["process_s"] - sum(f["frame_s"] for f in res["frames"])
    frames, tasks = plan["totals"]["frames"], plan["totals"]["tasks"]
    wall = per_frame * frames + per_task * tasks
    return {"threads": threads, "seconds_per_frame": per_frame, "seconds_per_task_overhead": per_task,
            "cpu_hours": wall * threads / 3600.0, "wall_hours_one_process": wall / 3600.0}


_TREES_HELP = ("A folder of tree files (*.json, orchardgen.tree/1) to use instead of the recipe's [trees];"
               " give the same folder to plan, build and every array task.")


def _per_tree(plan: dict) -> str:
    """Frames per tree: one number, or the range when trees differ."""
    per: dict[str, int] = {}
    for task in plan["tasks"]:
        per[task["tree_id"]] = per.get(task["tree_id"], 0) + task["frames"]
    lo, hi = min(per.values(), default=0), max(per.values(), default=0)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


@group.command("plan")
@click.argument("recipe")
@click.option("--out", required=True, help="Dataset directory (receives plan.json and trees/).")
@click.option("--trees", "trees_dir", type=click.Path(), help=_TREES_HELP)
@click.option("--estimate/--no-estimate", default=True, show_default=True,
              help="Time a short render to estimate CPU hours.")
def plan_cmd(recipe, out, trees_dir, estimate) -> None:
    """Expand a dataset recipe into tasks (tree × material × camera set) and write DATA/plan.json."""
    from orchardgen.dataset.build import prepare

    _, plan = prepare(recipe, out, trees_dir=trees_dir)
    t = plan["totals"]
    splits = ", ".join(f"{k} {len(v)}" for k, v in plan["splits"].items())
    click.echo(f"plan {Path(out) / 'plan.json'}: {t['tasks']} tasks, {t['frames']} frames, {t['trees']} trees"
               f" ({splits}), {_per_tree(plan)} frames per tree")
    if estimate:
        e = _estimate(plan, Path(out))
        click.echo(f"estimate: {e['seconds_per_frame']:.2f} s per frame and {e['seconds_per_task_overhead']:.1f} s per"
                   f" task on {e['threads']} threads -> {e['cpu_hours']:.3g} CPU hours"
                   f" ({e['wall_hours_one_process']:.3g} h in one process)")


def _default_task_index(task_index):
    if task_index is not None:
        return task_index
    env = os.environ.get("SLURM_ARRAY_TASK_ID", "").strip()
    if env:
        n = ids.natural(env)
        if n is None:
            raise InputError(f"SLURM_ARRAY_TASK_ID: must be a non-negative integer, got {env!r}")
        return n
    return 0


@group.command("build")
@click.argument("recipe")
@click.option("--out", required=True, help="Dataset directory.")
@click.option("--task-index", type=count(0, 10 ** 7), help="This array task (default $SLURM_ARRAY_TASK_ID, else 0).")
@click.option("--num-tasks", type=count(1, 10 ** 7), default=1, show_default=True,
              help="Array size: task i runs planned tasks i, i+N, i+2N, …")
@jobs_option("local render processes at once; the CPU threads are shared between them")
@click.option("--retry-failed", is_flag=True, help="Also rerun tasks that failed before.")
@render_device_option("Cycles device (default: the scene recipe's).")
@click.option("--gpu-mode", type=click.Choice(["per-task", "all"]), default="per-task", show_default=True,
              help="With several GPUs: one GPU per local job (CUDA_VISIBLE_DEVICES), or all GPUs for each job.")
@click.option("--trees", "trees_dir", type=click.Path(), help=_TREES_HELP)
@click.option("--tasks-per-process", "tasks_per_process", default="auto", show_default=True, metavar="N|auto",
              help="Tasks one render process runs in sequence (Blender reset between them), saving the process"
                   " start and bpy import of the others; auto: 32 for small tasks (GT-only or short), else 1.")
def build_cmd(recipe, out, task_index, num_tasks, jobs, retry_failed, render_device, gpu_mode, trees_dir,
              tasks_per_process) -> None:
    """Render this array task's share of the plan into shards; resumes; finalizes when all is done. On SIGTERM
    (SLURM's warning before a kill, scancel --signal=TERM) it ends the frame it renders and exits with status 75:
    rerun to resume."""
    from orchardgen.dataset.build import build

    idx = _default_task_index(task_index)
    if idx >= num_tasks:
        raise InputError(f"--task-index: must be in 0..{num_tasks - 1}, got {idx}")
    r = build(recipe, out, task_index=idx, num_tasks=num_tasks, jobs_n=jobs, retry_failed=retry_failed,
              device=render_device, gpu_mode=gpu_mode, trees_dir=trees_dir, tasks_per_process=tasks_per_process)
    click.echo(f"array task {idx}/{num_tasks}: {r['selected']} tasks: {r['skipped']} already done, {r['ran']} rendered,"
               f" {r['failed']} failed" + (f", {r['failed_before']} failed before (use --retry-failed)"
                                           if r["failed_before"] else "")
               + (f", {r['busy']} running elsewhere (skipped)" if r["busy"] else ""))
    for tid, cause in r["errors"].items():
        click.echo(f"  failed   {tid}: {cause.splitlines()[0] if cause else '?'}", err=True)
    for line in r["problems"]:
        click.echo(f"INVALID {line}")
    if r["all_done"]:
        click.echo(f"every task is done: wrote {Path(out) / 'dataset.json'}")
    elif r["problems"]:
        click.echo(f"{out}: every task is done but the dataset does not validate ({len(r['problems'])} problem(s));"
                   " dataset.json not written", err=True)
    if r["stopped"]:
        from orchardgen.vocab import EXIT_RESUMABLE

        click.echo(f"array task {idx}/{num_tasks}: stopped by SIGTERM after a frame; rerun to resume", err=True)
        raise SystemExit(EXIT_RESUMABLE)
    if r["failed"] or r["failed_before"] or r["problems"]:  # a requeued job must not report success
        raise SystemExit(EXIT_FAILED)


@group.command("submit")
@click.argument("recipe")
@click.option("--out", required=True, help="Dataset directory.")
@click.option("--executor", type=click.Choice(["slurm", "local"]), default="slurm", show_default=True,
              help="slurm: a job array and a finalize job through submitit; local: submitit's local executor.")
@click.option("--array-size", type=count(1, 10 ** 7),
              help="Array tasks: task i runs planned tasks i, i+N, … (default: one per task, within the cluster's"
                   " MaxArraySize, else 1000). Keep it the same when resubmitting.")
@resource_options
@click.option("--parallelism", type=count(1, 10 ** 7), help="At most this many array tasks at once.")
@click.option("--emit-sbatch", type=click.Path(dir_okay=False), help="Write a plain sbatch --array script instead.")
@click.option("--wait", is_flag=True, help="Wait for the jobs and report the dataset's state.")
@click.option("--trees", "trees_dir", type=click.Path(), help=_TREES_HELP)
@click.option("--tasks-per-process", "tasks_per_process", default="auto", show_default=True, metavar="N|auto",
              help="As for dataset build: tasks one render process of an array job runs in sequence.")
def submit_cmd(recipe, out, executor, array_size, parallelism, emit_sbatch, wait, trees_dir, tasks_per_process,
               **kw) -> None:
    """Submit the plan's open tasks as a job array and a finalize job (afterok) through submitit, or write an
    sbatch script that does. Resubmitting asks only for the array tasks with tasks still to do (after a
    failure, a cancel or a time limit); every value is checked before anything is written or submitted."""
    from orchardgen.cluster import scheduler
    from orchardgen.cluster.options import pop_resources
    from orchardgen.dataset import submit
    from orchardgen.dataset.build import prepare, resolve_tasks_per_process

    res, signal_before = pop_resources(kw)
    submit.check_values(recipe, out, emit_sbatch, trees_dir)
    resolve_tasks_per_process(tasks_per_process, {"render": {}, "tasks": []})  # a bad value: before any write
    submit.build_argv(recipe, out, 1, trees_dir, tasks_per_process)
    max_array = None
    if executor == "slurm" and not emit_sbatch:
        scheduler.check(res)  # the scheduler's own word on the request, before anything is written
        max_array = scheduler.max_array_size()
        if array_size and max_array and array_size > max_array:
            raise InputError(f"--array-size: the cluster's MaxArraySize is {max_array}: at most {max_array} array"
                             " tasks (each runs several planned tasks)")
    _, plan = prepare(recipe, out, trees_dir=trees_dir)
    n = array_size or min(plan["totals"]["tasks"], max_array or 1000)
    indices = submit.open_indices(out, plan, n)
    kw = dict(res=res, signal_before=signal_before, parallelism=parallelism, trees_dir=trees_dir,
              tasks_per_process=tasks_per_process)
    if emit_sbatch:
        (Path(out) / "logs" / "slurm").mkdir(parents=True, exist_ok=True)
        submit.write_sbatch(emit_sbatch, submit.sbatch_script(recipe, out, num_tasks=n,
                                                              indices=indices or list(range(n)), **kw))
        click.echo(f"wrote {emit_sbatch}: sbatch {emit_sbatch}  ({len(indices or range(n))} of {n} array tasks for"
                   f" {plan['totals']['tasks']} tasks, then a finalize job)")
        return
    if not indices:
        from orchardgen.dataset.manifest import finalize

        if not (Path(out) / "dataset.json").is_file():
            finalize(out)
        click.echo(f"{out}: every task is done; nothing to submit")
        return
    stale = [j["id"] for j in scheduler.jobs_in(out) if j["name"] == submit.FINALIZE_NAME and j["state"] == "PENDING"]
    scheduler.cancel(stale)  # a finalize job left waiting on an array that failed
    sub = submit.submit(recipe, out, executor=executor, num_tasks=n, indices=indices, **kw)
    click.echo(f"submitted array {sub['array']} ({len(indices)} of {n} array tasks: {submit.array_spec(indices)},"
               f" {executor})" + (f" and finalize job {sub['finalize']} (afterok)" if sub["finalize"] else ""))
    if not wait:
        return
    if executor == "local":
        for j in sub["jobs"]:
            try:
                j.result()
            except Exception as exc:  # the job itself failed
                click.echo(f"  {j.job_id}: failed: {str(exc).strip().splitlines()[-1:] or exc!r}", err=True)
    else:
        scheduler.wait_for(out, [sub["array"], sub["finalize"]])
    _echo_status(out)
    if not (Path(out) / "dataset.json").is_file():
        raise SystemExit(1)


def _echo_status(data, st=None, jobs=None) -> None:
    from orchardgen.dataset.build import status

    st = st or status(data)
    click.echo(f"{st['tasks']} tasks: {len(st['done'])} done, {len(st['failed'])} failed, {len(st['missing'])} missing"
               + ("; dataset.json written" if (Path(data) / "dataset.json").is_file() else ""))
    for name in ("failed", "missing"):
        for tid in st[name]:
            cause = st["errors"].get(tid) if name == "failed" else None
            click.echo(f"  {name:8s} {tid}" + (f": {cause}" if cause else ""))
    if jobs:
        counts = jobs_summary(jobs)
        click.echo("scheduler: " + ", ".join(f"{v} {k}" for k, v in counts.items() if v))
        for j in jobs:
            if j["state"] != "COMPLETED":
                click.echo(f"  job {j['id']:12s} {j['name']:20s} {j['state']}"
                           + (f" ({j['reason']})" if j["reason"] not in ("", "None") else ""))


def jobs_summary(jobs: list[dict]) -> dict:
    """Jobs by what their state means: pending, running, failed (failed, timed out, cancelled, …), done."""
    from orchardgen.cluster import scheduler

    out = {"pending": 0, "running": 0, "failed": 0, "done": 0}
    for j in jobs:
        s = j["state"]
        key = ("pending" if s in ("PENDING", "REQUEUED", "REQUEUE_HOLD", "CONFIGURING") else
               "running" if s in scheduler.ACTIVE else "done" if s in scheduler.DONE else "failed")
        out[key] += 1
    return out


@group.command("status")
@data_argument
@click.option("--full", is_flag=True, help="Also check every shard's sha256.")
@click.option("--json", "as_json", is_flag=True)
def status_cmd(data, full, as_json) -> None:
    """Tasks done, failed and missing; with SLURM at hand, also the scheduler's view of the dataset's jobs
    (pending, running, failed, done: squeue, and sacct where the cluster keeps accounting)."""
    from orchardgen.cluster import scheduler
    from orchardgen.dataset.build import status

    st = status(data, full=full)
    jobs = scheduler.jobs_in(data) if scheduler.available() else []
    if as_json:
        click.echo(json.dumps({**st, "jobs": jobs, "scheduler": jobs_summary(jobs)}, indent=1))
        return
    _echo_status(data, st, jobs)


@group.command("finalize")
@data_argument
@click.option("--full", is_flag=True, help="Read every row of every shard (stamps of earlier checks ignored).")
def finalize_cmd(data, full) -> None:
    """Write DATA/dataset.json from the plan and the shards' sidecars (every task must be done), after every
    check of `dataset validate` passes (shards stamped by an earlier check of these exact bytes are not read row
    by row again, unless --full)."""
    from orchardgen.dataset.manifest import InvalidDataset, finalize

    try:
        doc = finalize(data, full=full)
    except InvalidDataset as exc:
        for p in exc.problems:
            click.echo(f"INVALID {p}")
        click.echo(str(exc), err=True)
        raise SystemExit(EXIT_FAILED) from None
    click.echo(f"wrote {Path(data) / 'dataset.json'}: {doc['totals']['shards']} shards, {doc['totals']['frames']} frames")


@group.command("validate")
@data_argument
@click.option("--sample-every", type=count(1, 10 ** 9), default=1, show_default=True,
              help="Check the decoded content of every k-th frame (files and checksums are always checked).")
def validate_cmd(data, sample_every) -> None:
    """Footers, sha256, row counts, page checksums, per-frame sanity, split by tree. Exit 1 if anything is wrong."""
    from orchardgen.dataset.validate import validate

    problems = validate(data, sample_every)
    if problems:
        for p in problems:
            click.echo(f"INVALID {p}")
        click.echo(f"{data}: {len(problems)} problem(s)", err=True)
        raise SystemExit(EXIT_FAILED)
    click.echo(f"{data}: valid")


@group.command("info")
@data_argument
@click.option("--json", "as_json", is_flag=True)
def info_cmd(data, as_json) -> None:
    """Frames by split, tree, camera set and material; bytes on disk."""
    from orchardgen.dataset.manifest import load

    man = load(data)
    tables = {}
    for key in ("split", "tree_id", "camera_set", "material"):
        counts = {}
        for e in man["shards"]:
            counts[e[key]] = counts.get(e[key], 0) + e["rows"]
        tables[key] = dict(sorted(counts.items()))
    t = man["totals"]
    if as_json:
        click.echo(json.dumps({"totals": t, **tables}, indent=1))
        return
    click.echo(f"{man['name']}: {t['frames']} frames in {t['shards']} shards, {t['trees']} trees,"
               f" {t['bytes'] / 1e6:.1f} MB ({t['bytes'] / max(t['frames'], 1) / 1e3:.0f} kB per frame)")
    for key, title in (("split", "split"), ("tree_id", "tree"), ("camera_set", "camera set"), ("material", "material")):
        click.echo(f"by {title}:")
        for k, v in tables[key].items():
            extra = ""
            if key == "split":
                extra = f"  ({len(man['splits'].get(k, []))} trees, {t['by_split'][k]['bytes'] / 1e6:.1f} MB)"
            click.echo(f"  {k:32s} {v:6d}{extra}")


@group.command("preview")
@data_argument
@click.option("--out", required=True, help="Directory for the panels and index.html.")
@click.option("--per-shard", type=count(1, 10000), default=2, show_default=True,
              help="Frames per shard to show.")
def preview_cmd(data, out, per_shard) -> None:
    """A gallery page (index.html): RGB | depth on one colour scale | labels | tree parts, by split, tree and camera
    set."""
    from orchardgen.dataset.gallery import write_gallery

    n = write_gallery(data, out, per_shard)
    click.echo(f"wrote previews of {n} frames: {Path(out) / 'index.html'}")


@group.command("export")
@data_argument
@click.option("--out", required=True, help="New (or empty) folder for the export; written beside it, then renamed.")
@click.option("--split", help="Only this split (validation = val).")
@click.option("--tree")
@click.option("--camera-set")
@click.option("--format", "fmt", type=click.Choice(["files", "hf", "webdataset", "coco"]), default="files",
              show_default=True,
              help="files: split folders of PNG/TIFF files and index.json; hf: Parquet with Hugging Face features and"
                   " a dataset card (datasets.load_dataset(OUT)); webdataset: tar shards per split; coco: COCO"
                   " instance segmentation of the tree parts (RLE masks, cut points as keypoints).")
@click.option("--depth-format", type=click.Choice(["tiff", "png16", "exr"]),
              help="--format files: depth as float32 TIFF (metres; the default), 16-bit PNG (millimetres) or EXR"
                   " (channel Y).")
def export_cmd(data, out, split, tree, camera_set, fmt, depth_format) -> None:
    """Export frames for other tools: per-frame files, Hugging Face Parquet, WebDataset tars or COCO."""
    from orchardgen.dataset import export

    if depth_format is not None and fmt != "files":
        raise InputError(f"--depth-format: only for --format files, not {fmt}")
    opts = {"depth_format": depth_format or "tiff"} if fmt == "files" else {}
    res = export.export(data, out, fmt, split=split, tree=tree, camera_set=camera_set, **opts)
    extra = ""
    if fmt == "coco":
        extra = (f", {res['annotations']} part annotations (at most {res['max_annotations_per_image']} per image)"
                 + (f"; {res['skipped']} frames without pruning ground truth left out" if res["skipped"] else ""))
    elif "splits" in res:
        extra = " (" + ", ".join(f"{k} {v}" for k, v in res["splits"].items()) + ")"
    click.echo(f"exported {res['frames']} frames as {fmt} to {res['path']}{extra}")


@group.command("rectify")
@data_argument
@click.option("--out", required=True, help="Directory for the pinhole views (per-frame files).")
@click.option("--fov-deg", type=FiniteFloat(lo=1, hi=179), default=90.0, show_default=True, help="Horizontal field of view.")
@click.option("--width", type=click.IntRange(min=8, max=16384), help="Output width (default: the fisheye's).")
@click.option("--height", type=click.IntRange(min=8, max=16384), help="Output height (default: the fisheye's).")
@click.option("--split")
def rectify_cmd(data, out, fov_deg, width, height, split) -> None:
    """Pinhole views of fisheye frames: RGB, planar depth, labels, part and cylinder ids and radii (nearest), the
    parts table's cut points re-projected (and re-tested for visibility), with their K and pose."""
    from orchardgen.rectify import rectify_dataset

    n = rectify_dataset(data, out, fov_deg, width, height, split)
    click.echo(f"wrote {n} rectified frames to {out}")


@group.command("view")
@data_argument
@click.option("--out", required=True, help="The Rerun recording to write (OUT.rrd).")
@click.option("--split", help="Only this split (validation = val).")
@click.option("--tree")
@click.option("--camera-set")
@click.option("--max-frames", type=count(1), help="At most this many frames.")
@click.option("--pred", help="A prediction set to show beside the ground-truth depth.")
@click.option("--spawn", is_flag=True, help="Open the recording in the Rerun viewer where one is installed.")
def view_cmd(data, out, split, tree, camera_set, max_frames, pred, spawn) -> None:
    """A Rerun recording of the frames: RGB, depth, labels, the camera (pinhole and pose) and the tree's cylinders in
    3-D, optionally a prediction set beside the depth; `rerun OUT.rrd` opens it."""
    from orchardgen.view import write_recording

    res = write_recording(data, out, split=split, tree=tree, camera_set=camera_set, max_frames=max_frames, pred=pred,
                          spawn=spawn)
    click.echo(f"wrote {res['frames']} frames of {res['trees']} trees to {res['path']}"
               + (" (viewer started)" if res["spawned"] else f"; open it with `rerun {res['path']}`"))
