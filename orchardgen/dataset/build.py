"""Building a dataset: run planned tasks, each in a fresh Blender process, each writing one shard and
its sidecar atomically; skip tasks that verify; record failures; finalize when every task is done.

Everything is checked before anything is written (:func:`prepare`: the recipe, the plan against the one in
the directory, every task's cameras, the render device), so a refused build changes nothing.

A task renders its frames into ``DATA/.work/<task_id>/`` (each frame's files atomic, its JSON last), so a
task killed mid-way resumes at the next unrendered frame. The work folder holds ``.task.json`` with the
task's config hash, written before rendering: frames left there by a task of another configuration (a
changed scene, a deleted and remade plan) are discarded, never put in a shard, and the worker reuses only
frames whose JSON records what the job would write (:func:`orchardgen.render.worker.reusable`). The shard
is written from those frames as ``*.tmp`` and renamed; the sidecar (sha256, rows, config hash) is written
last; then the work directory is removed. A task is done exactly when its shard and sidecar verify.

Every run first removes, for tasks no other process holds (``DATA/.locks/``), the temp files a killed
shard, sidecar or failure write left and the work folders of finished (or unplanned) tasks. A failed task
is recorded in ``DATA/status/<task_id>.failed.json`` with its cause (exception type and message); the
dataset is finalized (``dataset.json``) only when every task is done and :mod:`orchardgen.dataset.validate`
accepts the shards.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import shutil
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from orchardgen import __version__, atomic, frames, ids
from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from orchardgen.dataset import shard as shards
from orchardgen.errors import InputError
from orchardgen.scene import job as jobs
from orchardgen.scene import recipe as scene_recipes
from orchardgen.scene.run import RenderProcess, Stopped, list_devices, run_job
from orchardgen.signals import StopOnSignal
from orchardgen.trees import model
from orchardgen.vocab import RENDER_GPU_DEVICES

log = logging.getLogger("orchardgen.dataset")

WORK_STAMP = ".task.json"  # in DATA/.work/<task_id>/: which configuration rendered the frames there


def check_device(wanted: str | None) -> None:
    """A GPU device that Cycles does not report is refused before anything is written (one worker process
    lists the devices; ``auto`` and ``cpu`` need no check)."""
    if wanted not in RENDER_GPU_DEVICES:
        return
    found = list_devices()
    if wanted.upper() not in found:
        seen = ", ".join(f"{k} ({len(v)})" for k, v in found.items() if k != "CPU") or "no GPU"
        raise InputError(f"--render-device {wanted}: Cycles reports no {wanted.upper()} device here (it reports: {seen})")


def prepare(recipe_path, data_dir, *, device: str | None = None, check_render_device: bool = False,
            trees_dir=None) -> tuple[drecipes.DatasetRecipe, dict]:
    """Load the recipe, make the plan and write it (or check it against the one already there).

    Every check comes before the first write: the recipe, the plan (trees, split, neighbours, every task's
    cameras), the plan already in the directory and, with ``check_render_device``, the render device
    (``device``, else the scene recipe's). Then the trees and the plan are written.

    The plan file records the scene recipe relative to the dataset recipe; in the plan returned here
    ``plan["scene"]["path"]`` is the scene recipe this recipe finds now (same content: the plans agree),
    so a dataset and its recipes copied elsewhere render from where they are."""
    recipe = drecipes.load(recipe_path, trees_dir)  # trees_dir: --trees DIR instead of the recipe's [trees]
    data = Path(data_dir)
    if data.exists() and not data.is_dir():
        raise InputError(f"--out: {data_dir} exists and is not a directory")
    plan, trees = plans.resolve(recipe)
    plans.check_plan(plan, data)
    if check_render_device:
        check_device(device or scene_recipes.load(recipe.scene).render.device)
    plans.write_plan(plan, data, trees)
    plan = plans.load_plan(data)
    plan["scene"]["path"] = recipe.scene
    return recipe, plan


def failure_path(data_dir, task) -> Path:
    return ids.join(Path(data_dir) / "status", "task", task["task_id"], ".failed.json", where="task_id")


def work_path(data_dir, task) -> Path:
    """``DATA/.work/<task_id>/``: where a task renders its frames."""
    return ids.join(Path(data_dir) / ".work", "task", task["task_id"], where="task_id")


@contextlib.contextmanager
def task_lock(data_dir, task):
    """An exclusive, non-blocking lock per task (a plan's task, or a task id; released by the OS if the
    process dies). Yields whether this process got it."""
    tid = task["task_id"] if isinstance(task, dict) else str(task)
    p = ids.join(Path(data_dir) / ".locks", "task", tid, ".lock", where="task_id")
    with atomic.dir_lock(p, wait=False) as held:
        yield held


def task_job(data_dir, plan: dict, task: dict, out_dir, threads: int, device: str | None = None) -> jobs.RenderJob:
    """The render job of one planned task (its scene, camera set at the plan's resolution, tree, seed and
    render settings), writing its frames to ``out_dir``."""
    data = Path(data_dir)
    scene = scene_recipes.load(plan["scene"]["path"])
    if plans.scene_identity(scene) != plan["scene"]["sha256"]:
        raise InputError(f"{plan['scene']['path']}: the scene recipe changed since {data / 'plan.json'} was made")
    render = plan["render"]
    cs = scene.camera_sets[task["camera_set"]]
    if render.get("resolution"):
        cs = replace(cs, resolution=tuple(render["resolution"]))
    tree_path = plans.tree_path(data, task)
    job = jobs.build(scene, model.load(tree_path), tree_path, cs, out_dir=out_dir, seed=task["seed"],
                     samples=render["samples"], gt_only=render["gt_only"], material=task["material"],
                     denoise=render["denoise"], threads=threads, device=device)
    if len(job.frames) != task["frames"]:
        raise RuntimeError(f"task {task['task_id']}: {len(job.frames)} frames, the plan says {task['frames']}")
    return job


def run_task(data_dir, plan: dict, task: dict, threads: int, on_frame=None, device: str | None = None,
             env: dict | None = None, renderer: RenderProcess | None = None, stop=None) -> dict:
    """Render one task and write its shard and sidecar. Returns the sidecar. ``renderer``: a render process
    that renders several tasks in sequence (its own ``env``); without it the task gets a fresh process.
    ``stop`` (an event): when set, the render ends after its current frame (:class:`Stopped` raised; the
    frames so far stay in the work folder for the rerun)."""
    data = Path(data_dir)
    codec = plan["render"].get("rgb_codec", drecipes.DEFAULT_RGB_CODEC)
    if codec not in frames.RGB_CODECS:
        raise InputError(f"{data / 'plan.json'}: render.rgb_codec: must be one of"
                         f" {', '.join(frames.RGB_CODECS)}, got {codec!r}"[:300])
    work = work_path(data, task)
    job = task_job(data, plan, task, work, threads, device)
    # Each frame records its task's config hash: the worker reuses a frame only when it matches.
    job = job.updated(resume=True, frames=[replace(f, meta={**f.meta, "config_hash": task["config_hash"]})
                                           for f in job.frames])
    claim_work(work, task)
    t0 = time.perf_counter()
    timing = run_job(job, work / ".job.json", on_frame, env=env, renderer=renderer, stop=stop)
    ids = [f.frame_id for f in job.frames]
    metas = [json.loads(frames.paths(work, fid)["meta"].read_text()) for fid in ids]
    stray = [fid for fid, m in zip(ids, metas) if m.get("config_hash") != task["config_hash"]]
    if stray:
        raise RuntimeError(f"task {task['task_id']}: frame {stray[0]} in {work} was rendered from another"
                           " configuration")
    first = metas[0]
    sp = shards.shard_path(data, task)
    remove_temp_files(sp.parent, task["task_id"])  # of a shard write killed before (we hold the task's lock)
    shards.write(sp, (shards.frame_row(work, fid, task["split"], codec) for fid in ids), len(ids),
                 shards.file_metadata(task, first, codec))
    sidecar = shards.write_sidecar(data, task, len(ids), {
        "versions": {"orchardgen": __version__, "bpy": first["versions"]["bpy"]},
        "device": sorted({m["render"]["device"] for m in metas}),
        "device_info": first["render"].get("device_info"),
        "threads": threads,
        "frames": ids,
        "render_seconds": round(time.perf_counter() - t0, 3),
        "frames_rendered_now": len(timing["frames"]),
        "job_in_process": timing["scene"].get("job_in_process", 1),
        "host": os.uname().nodename,
        "slurm_job": os.environ.get("SLURM_ARRAY_JOB_ID") or os.environ.get("SLURM_JOB_ID"),
    })
    shutil.rmtree(work, ignore_errors=True)
    failure_path(data, task).unlink(missing_ok=True)
    check_done_task(data, task, sidecar)  # rows checked (and stamped) now: finalize need not read them again
    return sidecar


def _stamp_of(work: Path) -> str | None:
    try:
        rec = json.loads((work / WORK_STAMP).read_text())
    except (OSError, ValueError):
        return None
    return rec.get("config_hash") if isinstance(rec, dict) else None


def claim_work(work: Path, task: dict) -> None:
    """Make ``work`` the task's work folder for its configuration: a folder left by another configuration
    (or without a record of one) is emptied first, then the config hash is recorded in it."""
    if work.exists() and _stamp_of(work) != task["config_hash"]:
        if any(p.name != WORK_STAMP for p in work.iterdir()):
            log.info(f"task {task['task_id']}: discarding frames in {work} rendered from another configuration")
        shutil.rmtree(work)
    if not (work / WORK_STAMP).is_file():
        atomic.write_json(work / WORK_STAMP, {"task_id": task["task_id"], "config_hash": task["config_hash"]}, None)


def temp_owner(p: Path) -> str | None:
    """The task id of a temp file left by an atomic write of a task's file (``.<task_id>.parquet.<random>.tmp``,
    a sidecar's or stamp's ``.<task_id>.json.<random>.tmp``, a failure record's
    ``.<task_id>.failed.json.<random>.tmp``)."""
    target = atomic.temp_target(p)
    for suffix in (".parquet", ".failed.json", ".json"):
        if target is not None and target.endswith(suffix):
            tid = target[: -len(suffix)]
            return tid if ids.valid("task", tid) else None
    return None


def task_busy(data_dir, task_id: str) -> bool:
    """Whether another process holds the task's lock now (its writes are in progress)."""
    return atomic.lock_busy(ids.join(Path(data_dir) / ".locks", "task", task_id, ".lock", where="task_id"))


def temp_busy(data_dir, p: Path) -> bool:
    """Whether the atomic write that made the temp file ``p`` may be in progress: its writer holds the lock
    every such write takes (a task's files: the task's; the plan, trees and manifest: the dataset's), or the
    file is gone (renamed into place meanwhile)."""
    data = Path(data_dir)
    owner = temp_owner(p)
    if p.parent in (data, data / "trees"):
        busy = atomic.lock_busy(data / ".locks" / "dataset.lock")
    else:
        busy = owner is not None and task_busy(data, owner)
    return busy or not p.exists()  # checked after the lock: a file still there was left by a killed writer


def remove_temp_files(directory: Path, task_id: str) -> None:
    """Remove the temp files a killed atomic write of this task's files left in ``directory`` (the caller
    holds the task's lock)."""
    if directory.is_dir():
        for p in directory.iterdir():
            if p.is_file() and temp_owner(p) == task_id:
                p.unlink(missing_ok=True)


def clean_leftovers(data_dir, plan: dict) -> dict:
    """What killed runs left, for tasks no other process holds: temp files of task files under shards/,
    sidecars/, status/ and .validated/, and the work folders of tasks that are done or no longer planned.
    Returns the counts removed."""
    data = Path(data_dir)
    tasks = {t["task_id"]: t for t in plan["tasks"]}
    removed = {"temp_files": 0, "work_folders": 0}
    for sub in ("shards", "sidecars", "status", ".validated"):
        for p in atomic.stray_temps(data / sub):
            tid = temp_owner(p)
            if tid is None:
                continue
            with task_lock(data, tid) as locked:
                if locked:
                    p.unlink(missing_ok=True)
                    removed["temp_files"] += 1
    with atomic.dir_lock(data / ".locks" / "dataset.lock", wait=False) as locked:
        if locked:  # no plan, trees or manifest write under way: their temp files are left over
            for p in [*atomic.stray_temps(data / "trees"), *(q for q in atomic.stray_temps(data) if q.parent == data)]:
                p.unlink(missing_ok=True)
                removed["temp_files"] += 1
    work_root = data / ".work"
    for w in sorted(work_root.iterdir()) if work_root.is_dir() else []:
        if not ids.valid("task", w.name):
            continue  # not a work folder this code made
        t = tasks.get(w.name)
        if t is not None and shards.verify_task(data, t, full=False) is not None:
            continue  # a task still to do: its frames are kept for resuming
        with task_lock(data, w.name) as locked:
            if locked and (t is None or shards.verify_task(data, t, full=False) is None):
                shutil.rmtree(w, ignore_errors=True)
                removed["work_folders"] += 1
    if any(removed.values()):
        log.info(f"removed what interrupted runs left: {removed['temp_files']} temp files,"
                 f" {removed['work_folders']} work folders of finished or unplanned tasks")
    return removed


def describe(exc: BaseException) -> str:
    """An exception as ``Type: message``, with the exceptions it came from (``; from Type: message``)."""
    out, seen = [], set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        msg = str(e)
        out.append(f"{type(e).__name__}: {msg}" if msg else type(e).__name__)
        e = e.__cause__ if e.__cause__ is not None else (None if e.__suppress_context__ else e.__context__)
    return "; from ".join(out)


def record_failure(data_dir, task: dict, exc: BaseException) -> str:
    """Record a failed task in ``DATA/status/`` (its cause: :func:`describe`, and the traceback) and log
    it. If the record cannot be written (a full disk), the log line keeps the task's cause and says why the
    record is missing. Returns the cause."""
    cause = describe(exc)
    first = cause.splitlines()[0] if cause else type(exc).__name__
    p = failure_path(data_dir, task)
    try:
        atomic.write_json(p, {
            "task_id": task["task_id"], "error": cause, "traceback": "".join(traceback.format_exception(exc)),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": os.uname().nodename})
    except OSError as rec_exc:
        log.error(f"task {task['task_id']} failed: {first}; and its failure could not be recorded in {p}:"
                  f" {describe(rec_exc)}")
    else:
        log.error(f"task {task['task_id']} failed: {first}")
    return cause


def failure_cause(data_dir, task) -> str:
    """The recorded cause of a failed task (first line), or why it cannot be read."""
    try:
        rec = json.loads(failure_path(data_dir, task).read_text())
        return str(rec["error"]).splitlines()[0]
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        return f"(failure record unreadable: {describe(exc)})"


def _progress(total_frames: int):
    """A tqdm bar on a terminal, plain log lines otherwise. Returns (on_frame, close)."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total_frames, unit="frame", dynamic_ncols=True)
        return (lambda *a: bar.update(1)), bar.close, bar
    return None, (lambda: None), None


def gpu_slots(jobs_n: int, mode: str) -> list[dict | None]:
    """Per local job, the environment that pins it to GPUs: with ``per-task``, job k sees GPU k mod n
    (CUDA_VISIBLE_DEVICES / HIP_VISIBLE_DEVICES); with ``all``, every job sees every GPU."""
    if mode == "all":
        return [None] * jobs_n
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible:
        ids = [v for v in visible.split(",") if v.strip()]
    else:
        import subprocess

        ids = []
        if shutil.which("nvidia-smi"):
            out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True)
            ids = [str(i) for i, line in enumerate(out.stdout.splitlines()) if line.startswith("GPU")]
    if not ids:
        return [None] * jobs_n
    return [{"CUDA_VISIBLE_DEVICES": ids[k % len(ids)], "HIP_VISIBLE_DEVICES": ids[k % len(ids)]}
            for k in range(jobs_n)]


def resolve_tasks_per_process(value, plan: dict) -> int:
    """How many tasks one render process runs in sequence: a positive number, or ``auto``: 1 for tasks that
    take long anyway (the process start and ``import bpy``, about a second, are then noise), else up to
    :data:`AUTO_TASKS_PER_PROCESS` (small tasks: GT-only or under :data:`SMALL_TASK_SAMPLE_PIXELS` pixel samples
    per task)."""
    if value != "auto":
        try:
            n = int(value)
        except (TypeError, ValueError):
            n = 0
        if n < 1 or str(n) != str(value).strip():
            raise InputError(f"--tasks-per-process: must be a positive whole number or auto, got {value!r}"[:200])
        return n
    render, tasks = plan["render"], plan["tasks"]
    if not tasks:
        return 1
    width, height = render.get("resolution") or (1920, 1080)
    frames = max(t["frames"] for t in tasks)
    work = frames * width * height * (1 if render["gt_only"] else max(1, int(render["samples"])))
    return AUTO_TASKS_PER_PROCESS if render["gt_only"] or work <= SMALL_TASK_SAMPLE_PIXELS else 1


AUTO_TASKS_PER_PROCESS = 32  # then a fresh process: bounds what a long-lived Blender may accumulate
SMALL_TASK_SAMPLE_PIXELS = 50_000_000  # frames x pixels x samples: about a minute of CPU rendering or less


def build(recipe_path, data_dir, *, task_index: int = 0, num_tasks: int = 1, jobs_n: int = 1,
          retry_failed: bool = False, threads: int | None = None, device: str | None = None,
          gpu_mode: str = "per-task", trees_dir=None, tasks_per_process: int | str = "auto") -> dict:
    """Run this array task's share of the plan; finalize when every task is done and the shards validate.

    ``tasks_per_process`` (N or ``auto``, :func:`resolve_tasks_per_process`): each local job renders up to N
    tasks in sequence in one render process (Blender reset between them) before starting a fresh one; every
    task's shard and sidecar are still written, verified and skipped on rerun one by one, so a killed build
    loses only the task it was rendering (and keeps that task's finished frames).

    Returns counts: ``selected``, ``skipped`` (done before or by another process meanwhile), ``ran``,
    ``failed`` (now), ``failed_before`` (not rerun without ``retry_failed``), ``busy`` (held by another
    process: skipped as running elsewhere), ``errors`` (task id → cause, of both kinds of failure),
    ``problems`` (what validation found when finalizing; then nothing is finalized) and ``all_done``
    (every task done and ``dataset.json`` written)."""
    from orchardgen.dataset.manifest import InvalidDataset, finalize

    plans.select([], task_index, num_tasks)  # bad array arguments are refused before anything is written
    resolve_tasks_per_process(tasks_per_process, {"render": {}, "tasks": []})  # so is a bad --tasks-per-process
    _, plan = prepare(recipe_path, data_dir, device=device, check_render_device=True, trees_dir=trees_dir)
    data = Path(data_dir)
    clean_leftovers(data, plan)
    mine = plans.select(plan["tasks"], task_index, num_tasks)
    todo, skipped, failed_before = [], 0, []
    for t in mine:
        if shards.verify_task(data, t) is None:
            skipped += 1
        elif failure_path(data, t).exists() and not retry_failed:
            failed_before.append(t)
        else:
            todo.append(t)
    errors = {}
    for t in failed_before:
        errors[t["task_id"]] = failure_cause(data, t)
        log.warning(f"task {t['task_id']} failed before ({errors[t['task_id']]}); not rerun (use --retry-failed)")
    log.info(f"{len(mine)} tasks for array task {task_index}/{num_tasks}: {skipped} done, {len(todo)} to run")
    per_job = max(1, (threads or jobs.cpu_threads()) // max(1, jobs_n))
    total_frames = sum(t["frames"] for t in todo)
    on_frame, close, bar = _progress(total_frames)
    done_frames = [0]
    started = time.perf_counter()
    results = {"done": 0, "failed": 0, "busy": 0, "elsewhere": 0, "stopped": 0}
    stopper = StopOnSignal()
    per_process = resolve_tasks_per_process(tasks_per_process, plan)
    slots: queue.Queue = queue.Queue()  # per local job: its GPU environment and, amortising, its render process
    renderers = []
    for env in gpu_slots(jobs_n, gpu_mode):
        renderer = RenderProcess(env, max_jobs=per_process) if per_process > 1 else None
        if renderer is not None:
            renderers.append(renderer)
        slots.put((env, renderer))

    def one(t):
        if stopper.event.is_set():
            results["stopped"] += 1
            return
        with task_lock(data, t) as locked:
            if not locked:
                log.warning(f"task {t['task_id']} is running in another process; skipped")
                results["busy"] += 1
                return
            if shards.verify_task(data, t) is None:  # finished by someone else meanwhile
                results["elsewhere"] += 1
                return
            try:
                t0 = time.perf_counter()
                slot = slots.get()
                try:
                    run_task(data, plan, t, per_job, on_frame, device=device, env=slot[0], renderer=slot[1],
                             stop=stopper.event)
                except Stopped:
                    results["stopped"] += 1
                    log.warning(f"task {t['task_id']}: stopped by SIGTERM after a frame; a rerun resumes it")
                    if slot[1] is not None:
                        slot[1].close()
                    return
                finally:
                    slots.put(slot)
                done_frames[0] += t["frames"]
                results["done"] += 1
                if bar is None:
                    rate = done_frames[0] / max(time.perf_counter() - started, 1e-9)
                    eta = (total_frames - done_frames[0]) / max(rate, 1e-9)
                    log.info(f"done {t['task_id']} ({t['frames']} frames, {time.perf_counter() - t0:.1f} s);"
                             f" {done_frames[0]}/{total_frames} frames, ETA {eta / 60:.1f} min")
            except InputError:
                raise
            except Exception as exc:  # a render crash, a full disk: record it, go on with the other tasks
                results["failed"] += 1
                errors[t["task_id"]] = record_failure(data, t, exc)

    try:
        with stopper:
            if jobs_n <= 1:
                for t in todo:
                    one(t)
            else:
                with ThreadPoolExecutor(max_workers=jobs_n) as pool:
                    list(pool.map(one, todo))
    finally:
        close()
        for renderer in renderers:
            renderer.close()
    st = status(data)
    out = {"selected": len(mine), "skipped": skipped + results["elsewhere"], "ran": results["done"],
           "failed": results["failed"], "failed_before": len(failed_before), "busy": results["busy"],
           "errors": errors, "problems": [], "all_done": False, "stopped": bool(results["stopped"])}
    if not st["missing"] and not st["failed"]:
        try:
            finalize(data)
            out["all_done"] = True
        except InvalidDataset as exc:
            out["problems"] = exc.problems
            for p in exc.problems:
                log.error(f"INVALID {p}")
    return out


def status(data_dir, full: bool = False) -> dict:
    """Tasks done (shard and sidecar verify), failed (a failure record: ``errors`` holds each one's cause),
    and missing (neither)."""
    plan = plans.load_plan(data_dir)
    out = {"done": [], "failed": [], "missing": [], "tasks": len(plan["tasks"]), "errors": {}}
    for t in plan["tasks"]:
        why = shards.verify_task(data_dir, t, full=full)
        if why is None:
            out["done"].append(t["task_id"])
        elif failure_path(data_dir, t).exists():
            out["failed"].append(t["task_id"])
            out["errors"][t["task_id"]] = failure_cause(data_dir, t)
        else:
            out["missing"].append(t["task_id"])
    return out


def check_done_task(data_dir, task: dict, sidecar: dict) -> list[str]:
    """The checks of ``dataset validate`` on a task's new shard on its own (every frame), stamping it when it
    passes (:func:`orchardgen.dataset.validate.check_shard`), so that finalizing a large dataset reads each
    shard's rows once, when it is made. Problems are logged, not raised: the task is done, and finalize
    reports them (and refuses the dataset); so is a check that cannot run (finalize then reads the rows).
    Returns the problems."""
    from orchardgen.dataset.manifest import entry_of
    from orchardgen.dataset.validate import check_shard

    try:
        problems = check_shard(data_dir, entry_of(task, sidecar))
    except Exception as exc:  # the shard is written and verified: only its stamp is missing
        log.warning(f"task {task['task_id']}: its shard could not be checked now ({describe(exc)})")
        return []
    for p in problems[:5]:
        log.warning(f"task {task['task_id']}: {p}")
    return problems
