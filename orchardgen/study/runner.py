"""Running a study's steps: verified outputs are skipped, everything else runs and is stamped.

A step is *verified* when ``OUT/.stamps/<id>.json`` holds its hash (its job's type and settings, outputs and
its dependencies' hashes) and every output it names exists. The stamp is written atomically after the
step's job succeeded and its outputs were checked, so a killed study (SIGKILL included) reruns at most
the step it was in: that step's partial outputs are removed first (a training or refiner run with a
``latest/`` checkpoint is resumed instead, bit for bit).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path

from orchardgen import atomic
from orchardgen.errors import InputError
from orchardgen.vocab import EXIT_RESUMABLE
from orchardgen.study.steps import Step

log = logging.getLogger("orchardgen.study")


def stamp_path(out, step: Step) -> Path:
    return Path(out) / ".stamps" / (step.id.replace(":", "__").replace("/", "_") + ".json")


def verified(out, step: Step) -> bool:
    p = stamp_path(out, step)
    try:
        st = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return st.get("hash") == step.hash and all(Path(o).exists() for o in step.outputs)


def _run_job(job, resume: bool):
    from orchardgen.train import predictors

    predictors.register()  # the DA2 predictor family (the study predicts with tiny, local or trained models)
    return job.run(resume=True) if resume else job.run()


def _fresh_child(job, resume: bool, level: int) -> None:
    """A fresh process's body: the job, logging at the parent's level, with the CLI's one-line errors."""
    import sys

    root = logging.getLogger("orchardgen")
    root.setLevel(level)
    root.addHandler(logging.StreamHandler(sys.stderr))
    root.propagate = False
    try:
        _run_job(job, resume)
    except InputError as exc:
        print(f"orchardgen: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def call(step: Step, resume: bool, fresh: bool) -> None:
    """Run the step's job here, or in a fresh (spawned) process."""
    if not fresh:
        _run_job(step.job, resume)
        return
    import multiprocessing as mp

    p = mp.get_context("spawn").Process(target=_fresh_child,
                                        args=(step.job, resume, logging.getLogger("orchardgen").getEffectiveLevel()))
    p.start()
    p.join()
    if p.exitcode != 0:
        raise SystemExit(p.exitcode if p.exitcode and p.exitcode > 0 else 1)


#: In a learner's run folder: the hash of the step that started the run (a changed step starts it again).
STARTED = ".study_step"


def _clean(step: Step) -> bool:
    """Remove a step's partial outputs; True when it should resume instead (a ``latest/`` checkpoint of a run
    this very step started: a run of a changed configuration is removed, not resumed)."""
    if step.resume and (Path(step.resume) / "latest").exists():
        try:
            same = (Path(step.resume) / STARTED).read_text().strip() == step.hash
        except OSError:  # a run started without the record: resumed, as before it was kept
            same = True
        if same:
            return True
    for o in step.outputs:
        p = Path(o)
        if step.kind in ("predict", "import", "apply", "ft_predict", "rf_predict"):
            p = p.parent  # the prediction set's folder
        if step.kind in ("train", "refine") and step.resume:
            p = Path(step.resume)
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
    return False


def _stage(step: Step) -> None:
    """A built dataset seen through symlinks, so the study's prediction sets stay in the study."""
    src = Path(step.meta["source"])
    if not (src / "dataset.json").is_file():
        raise InputError(f"{src}: not a built dataset (no dataset.json)")
    dst = Path(step.outputs[0]).parent
    dst.mkdir(parents=True, exist_ok=True)
    for e in sorted(src.iterdir()):
        if e.name in ("predictions", ".work", "dataset.json") or e.name.startswith("."):
            continue
        link = dst / e.name
        if not link.is_symlink():
            link.symlink_to(e.resolve())
    if (src / "predictions").is_dir():  # sets made beside the dataset stay usable (e.g. imported ones)
        (dst / "predictions").mkdir(exist_ok=True)
        for e in sorted((src / "predictions").iterdir()):
            if not (dst / "predictions" / e.name).exists():
                (dst / "predictions" / e.name).symlink_to(e.resolve())
    # dataset.json last: its presence means the stage is complete
    link = dst / "dataset.json"
    tmp = dst / ".dataset.json.tmp"
    if tmp.is_symlink():
        tmp.unlink()
    tmp.symlink_to((src / "dataset.json").resolve())
    os.replace(tmp, link)


def run_step(out, step: Step, *, recipe=None, steps=None, fresh: bool = False) -> None:
    """Run one step (its outputs cleaned or resumed first) and stamp it."""
    t0 = time.time()
    if step.kind == "stage":
        _stage(step)
    elif step.kind == "tables":
        from orchardgen.study.tables import write_all

        write_all(out, recipe, steps)
    else:
        resume = _clean(step)
        if step.resume and not resume:
            atomic.write_text(Path(step.resume) / STARTED, step.hash + "\n")
        log.info("study: %s: %s%s", step.id, step.describe(), " (resumed)" if resume else "")
        try:
            call(step, resume, fresh or step.fresh)
        except InputError as exc:
            raise InputError(f"study step {step.id}: {exc}") from None
        except SystemExit as exc:
            if exc.code == EXIT_RESUMABLE:
                raise StoppedResumable(f"study step {step.id} stopped (exit {exc.code}): {step.describe()}"
                                       " (rerun the study to resume it)") from None
            if exc.code not in (0, None):
                raise InputError(f"study step {step.id} stopped (exit {exc.code}): {step.describe()}") from None
    missing = [o for o in step.outputs if not Path(o).exists()]
    if missing:
        raise InputError(f"study step {step.id}: finished without writing {missing[0]}")
    body = {"id": step.id, "hash": step.hash, "job": step.describe(), "outputs": step.outputs,
            "seconds": round(time.time() - t0, 3)}
    atomic.write_text(stamp_path(out, step), json.dumps(body, indent=1) + "\n")


def run_local(out, steps: list[Step], recipe, *, fresh: bool = False) -> dict:
    done, ran = 0, 0
    for s in steps:
        if s.kind == "tables":  # cheap and deterministic: always written from the verified runs
            run_step(out, s, recipe=recipe, steps=steps, fresh=fresh)
            continue
        if verified(out, s):
            done += 1
            log.info("study: %s: verified, skipped", s.id)
            continue
        run_step(out, s, recipe=recipe, steps=steps, fresh=fresh)
        ran += 1
    return {"verified": done, "ran": ran}


#: steps whose jobs want a GPU when the study asks for GPUs (the others are CPU work: staging, calibration)
GPU_KINDS = ("predict", "train", "refine", "ft_predict", "rf_predict")


class StoppedResumable(InputError):
    """A step's job stopped on SIGTERM at a safe point (exit :data:`~orchardgen.vocab.EXIT_RESUMABLE`: a training
    run saved ``latest/``): rerunning the study (or requeuing its SLURM job) resumes it."""


def _slurm_job(out: str, recipe_path: str, weights, seeds, step_id: str) -> None:
    """What one SLURM job runs: plan again (cheap) and run the named step unless it is verified. A step that
    stopped on SIGTERM requeues its job, which resumes."""
    from orchardgen.study import recipe as recipes
    from orchardgen.study.steps import plan

    rec = recipes.load(recipe_path, weights=weights, seeds=seeds)
    steps = plan(rec, out)
    step = next(s for s in steps if s.id == step_id)
    if verified(out, step):
        return
    try:
        run_step(out, step, recipe=rec, steps=steps, fresh=True)
    except StoppedResumable:
        from orchardgen.cluster.scheduler import requeue_this_job

        requeue_this_job()
        raise SystemExit(EXIT_RESUMABLE) from None


def job_name(step: Step) -> str:
    return "study-" + step.id.replace(":", "-")[:60]


def submit(out, steps: list[Step], recipe_path, *, weights=None, seeds=None, executor=None, res=None,
           signal_before: int = 90) -> list:
    """Send every unverified step to SLURM through submitit, each job depending (afterok) on its dependencies'
    jobs (a job whose dependency failed or was cancelled is removed: ``--kill-on-invalid-dep``; rerun the study
    to resubmit what is not verified). ``res``: the resources of every job (GPUs only for :data:`GPU_KINDS`).
    ``executor`` (a submitit executor) is for tests; default a SLURM executor. Refused while jobs of this study
    are still queued or running (a second submission would run their steps twice)."""
    import submitit

    from orchardgen.cluster import scheduler
    from orchardgen.cluster.executor import slurm_executor, submitit_options
    from orchardgen.cluster.resources import Resources

    res = res or Resources()
    cpu_res = Resources(**{**res.__dict__, "gpus": None})
    if executor is None:
        live = [j["id"] for j in scheduler.jobs_in(out) if j["state"] in scheduler.ACTIVE]
        if live:
            raise InputError(f"--out: {out}: {len(live)} jobs of this study are still queued or running"
                             f" ({', '.join(live[:5])}); wait for them or scancel them, then rerun")
    Path(out).mkdir(parents=True, exist_ok=True)
    ex = executor or slurm_executor(Path(out) / ".submitit", out, res, signal_before, "study")
    jobs: dict[str, object] = {}
    submitted = []
    for s in steps:
        if verified(out, s) and s.kind != "tables":
            continue
        after = [jobs[d].job_id for d in s.deps if d in jobs]
        if isinstance(ex, submitit.AutoExecutor):
            extra = submitit_options(out, res if s.kind in GPU_KINDS else cpu_res, signal_before)
            if after:
                extra.update({"dependency": "afterok:" + ":".join(after), "kill-on-invalid-dep": "yes"})
            ex.update_parameters(name=job_name(s), slurm_additional_parameters=extra)
        job = ex.submit(_slurm_job, str(Path(out).resolve()), str(recipe_path), weights, seeds, s.id)
        if not isinstance(ex, submitit.AutoExecutor):
            job.result()  # local/debug executors have no dependencies: wait in order
        jobs[s.id] = job
        submitted.append((s.id, job.job_id))
    return submitted
