"""Running a study's steps: verified outputs are skipped, everything else runs and is stamped.

A step is *verified* when ``OUT/.stamps/<id>.json`` holds its hash (command, generated files, outputs and
its dependencies' hashes) and every output it names exists. The stamp is written atomically after the
step's command succeeded and its outputs were checked, so a killed study (SIGKILL included) reruns at most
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


def expand(argv: list[str]) -> list[str]:
    """Replace ``@best=FILE`` by the sweep's preprocessing and space."""
    out = []
    for a in argv:
        if a.startswith("@best="):
            path = a[len("@best="):]
            try:
                b = json.loads(Path(path).read_text())["best"]
            except (OSError, ValueError, KeyError) as exc:
                raise InputError(f"{path}: not a calibrate sweep best.json ({exc})") from None
            out += ["--winsor", f"{b['winsor_lo']:g},{b['winsor_hi']:g}", "--erosion", str(int(b["erosion"])),
                    "--min-gt-std", repr(float(b["min_gt_std"])), "--space", b["space"]]
        else:
            out.append(a)
    return out


def _clean(step: Step) -> bool:
    """Remove a step's partial outputs; True when it should resume instead."""
    if step.resume and (Path(step.resume) / "latest").exists():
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


def run_step(out, step: Step, *, invoke, recipe=None, steps=None, fresh: bool = False) -> None:
    """Run one step (its outputs cleaned or resumed first) and stamp it. ``invoke(argv, fresh)`` runs an
    orchardgen command line (in this process, or a fresh one) and returns its exit status."""
    t0 = time.time()
    if step.kind == "stage":
        _stage(step)
    elif step.kind == "tables":
        from orchardgen.study.tables import write_all

        write_all(out, recipe, steps)
    else:
        resume = _clean(step)
        for path, text in step.files.items():
            atomic.write_text(path, text)
        argv = expand(step.argv) + (["--resume"] if resume else [])
        log.info("study: %s: %s", step.id, "orchardgen " + " ".join(argv))
        rc = invoke(argv, fresh or step.fresh)
        if rc != 0:
            raise InputError(f"study step {step.id} failed (exit {rc}): orchardgen {' '.join(argv)}")
    missing = [o for o in step.outputs if not Path(o).exists()]
    if missing:
        raise InputError(f"study step {step.id}: finished without writing {missing[0]}")
    body = {"id": step.id, "hash": step.hash, "argv": step.argv, "outputs": step.outputs,
            "seconds": round(time.time() - t0, 3)}
    atomic.write_text(stamp_path(out, step), json.dumps(body, indent=1) + "\n")


def run_local(out, steps: list[Step], recipe, *, invoke, fresh: bool = False) -> dict:
    done, ran = 0, 0
    for s in steps:
        if s.kind == "tables":  # cheap and deterministic: always written from the verified runs
            run_step(out, s, invoke=invoke, recipe=recipe, steps=steps, fresh=fresh)
            continue
        if verified(out, s):
            done += 1
            log.info("study: %s: verified, skipped", s.id)
            continue
        run_step(out, s, invoke=invoke, recipe=recipe, steps=steps, fresh=fresh)
        ran += 1
    return {"verified": done, "ran": ran}


#: steps whose commands want a GPU when the study asks for GPUs (the others are CPU work: staging, calibration)
GPU_KINDS = ("predict", "train", "refine", "ft_predict", "rf_predict")


def _slurm_job(out: str, recipe_path: str, weights, seeds, step_id: str, invoke, accepts) -> None:
    """What one SLURM job runs: plan again (cheap) and run the named step unless it is verified. A step whose
    command stopped on SIGTERM (status 75: a training run saved ``latest/``) requeues its job, which resumes."""
    from orchardgen.signals import EXIT_RESUMABLE
    from orchardgen.study import recipe as recipes
    from orchardgen.study.steps import plan

    rec = recipes.load(recipe_path, weights=weights, seeds=seeds)
    steps = plan(rec, out, accepts=accepts)
    step = next(s for s in steps if s.id == step_id)
    if verified(out, step):
        return
    codes = []

    def run(argv, fresh):
        codes.append(invoke(argv, fresh))
        return codes[-1]

    try:
        run_step(out, step, invoke=run, recipe=rec, steps=steps, fresh=True)
    except InputError:
        if codes and codes[-1] == EXIT_RESUMABLE:
            from orchardgen.cluster.scheduler import requeue_this_job

            requeue_this_job()
            raise SystemExit(EXIT_RESUMABLE) from None
        raise


def job_name(step: Step) -> str:
    return "study-" + step.id.replace(":", "-")[:60]


def submit(out, steps: list[Step], recipe_path, *, invoke, accepts, weights=None, seeds=None, executor=None,
           res=None, signal_before: int = 90) -> list:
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
        job = ex.submit(_slurm_job, str(Path(out).resolve()), str(recipe_path), weights, seeds, s.id, invoke, accepts)
        if not isinstance(ex, submitit.AutoExecutor):
            job.result()  # local/debug executors have no dependencies: wait in order
        jobs[s.id] = job
        submitted.append((s.id, job.job_id))
    return submitted
