"""Scale-out: a plan as a SLURM job array, through submitit or as a plain sbatch script, and a finalize job.

Array task ``i`` of ``N`` runs ``orchardgen dataset build RECIPE --out DATA --task-index i --num-tasks N``,
that is the planned tasks i, i+N, i+2N, … so any array size covers any plan (and stays within a cluster's
``MaxArraySize``). A resubmission asks only for the array indices that still have tasks to do.

Both routes run the same thing in each array task (:mod:`orchardgen.cluster.job`: the build in a job step,
requeued when a SIGTERM stopped it after a frame) and ask for the same resources
(:class:`orchardgen.cluster.resources.Resources`, with ``--requeue`` and ``--chdir=DATA``, by which
``dataset status`` finds a dataset's jobs); a finalize job waits for the whole array (``afterok``) and writes
``dataset.json``. The emitted script submits its own finalize job from its first array task.
"""

from __future__ import annotations

import shlex
from pathlib import Path

from orchardgen import atomic
from orchardgen.cluster.executor import directive as _directive
from orchardgen.cluster.executor import interpreter, job_options, slurm_executor, submitit_options
from orchardgen.cluster.resources import Resources
from orchardgen.errors import InputError

__all__ = ["interpreter"]  # and what is defined below (tests and callers use submit.interpreter)

ARRAY_NAME = "orchardgen-dataset"
FINALIZE_NAME = "orchardgen-finalize"


def _plain(option: str, value) -> str:
    """A value bound for a job script or a scheduler option: refused outright if it holds a line break or
    another control character (quoting keeps it one word; a line break would still end an #SBATCH line)."""
    text = str(value)
    bad = next((c for c in text if ord(c) < 32 or ord(c) == 127), None)
    if bad is not None:
        raise InputError(f"{option}: must not contain control characters such as a line break, got {text!r}")
    return text


def check_values(recipe_path, data_dir, script=None, trees_dir=None) -> None:
    """Refuse control characters in everything that goes into a job, before anything is written."""
    _plain("RECIPE", recipe_path)
    _plain("--out", data_dir)
    _directive("--out", Path(data_dir).resolve())
    if trees_dir is not None:
        _plain("--trees", Path(trees_dir).resolve())
    if script is not None:
        _plain("--emit-sbatch", script)
        if Path(script).exists() and Path(recipe_path).exists() and Path(script).samefile(recipe_path):
            raise InputError(f"--emit-sbatch: {script} is the recipe it reads; choose another file")


def array_spec(indices: list[int]) -> str:
    """``0-3,7,9-10``: sbatch's ``--array`` list for these indices."""
    out, run = [], []
    for i in sorted(set(indices)):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [i]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


def open_indices(data_dir, plan: dict, num_tasks: int) -> list[int]:
    """The array indices (of ``num_tasks``) with a planned task that is not done."""
    from orchardgen.dataset import plan as plans
    from orchardgen.dataset import shard as shards

    return [i for i in range(num_tasks)
            if any(shards.verify_task(data_dir, t, full=False) is not None
                   for t in plans.select(plan["tasks"], i, num_tasks))]


def build_argv(recipe_path, data_dir, num_tasks: int, trees_dir=None, tasks_per_process="auto",
               task_index: int | None = None) -> list[str]:
    """``dataset build`` as an array task runs it (absolute paths: a job runs in DATA)."""
    argv = ["dataset", "build", _plain("RECIPE", Path(recipe_path).resolve()),
            "--out", _plain("--out", Path(data_dir).resolve()), "--num-tasks", str(int(num_tasks))]
    if task_index is not None:
        argv += ["--task-index", str(int(task_index))]
    if trees_dir is not None:
        argv += ["--trees", _plain("--trees", Path(trees_dir).resolve())]
    return argv + ["--tasks-per-process", _plain("--tasks-per-process", tasks_per_process)]


def _finalize_command(data_dir) -> str:
    q = shlex.quote
    return (f"exec {q(interpreter())} -m orchardgen.cluster.job dataset finalize "
            f"{q(str(Path(data_dir).resolve()))}")


def submit(recipe_path, data_dir, *, executor: str, num_tasks: int, indices: list[int], res: Resources,
           signal_before: int = 90, parallelism=None, trees_dir=None, tasks_per_process="auto") -> dict:
    """Submit the array tasks ``indices`` (of ``num_tasks``) and a finalize job through submitit; returns
    ``{"array": job id, "finalize": job id, "jobs": submitit jobs}``. ``local``: submitit's local executor (no
    scheduler: the tasks run here, one after another's start, and the last one finalizes)."""
    ex = make_executor(data_dir, executor=executor, res=res, signal_before=signal_before,
                       parallelism=parallelism or len(indices))
    from orchardgen.cluster.job import run_for_submitit

    argvs = [build_argv(recipe_path, data_dir, num_tasks, trees_dir, tasks_per_process, task_index=i) for i in indices]
    jobs = ex.map_array(run_for_submitit, argvs)
    array_id = jobs[0].job_id.split("_")[0]
    finalize = None
    if executor == "slurm":
        ex.update_parameters(name=FINALIZE_NAME, slurm_additional_parameters={
            **submitit_options(data_dir, res, signal_before), "dependency": f"afterok:{array_id}",
            "kill-on-invalid-dep": "yes"})
        finalize = ex.submit(run_for_submitit, ["dataset", "finalize", str(Path(data_dir).resolve())]).job_id
    return {"array": array_id, "finalize": finalize, "jobs": jobs}


def make_executor(data_dir, *, executor: str, res: Resources | None = None, signal_before: int = 90,
                  parallelism: int = 1):
    """The submitit executor, running this environment's interpreter (:func:`interpreter`), asking for ``res``
    with the options every job shares (:func:`orchardgen.cluster.executor.job_options`)."""
    res = res or Resources()
    folder = Path(data_dir).resolve() / "logs" / "submitit"
    if executor == "slurm":
        return slurm_executor(folder, data_dir, res, signal_before, ARRAY_NAME, parallelism)
    if executor == "local":
        import submitit

        ex = submitit.LocalExecutor(folder=str(folder / "%j"), python=shlex.quote(interpreter()))
        ex.update_parameters(timeout_min=res.submitit_parameters().get("timeout_min", 600))
        return ex
    raise InputError(f"--executor: must be slurm or local, got {executor!r}")


def sbatch_script(recipe_path, data_dir, *, num_tasks: int, indices: list[int] | None = None,
                  res: Resources | None = None, signal_before: int = 90, parallelism=None, trees_dir=None,
                  tasks_per_process="auto") -> str:
    """A plain ``sbatch --array`` script. Every value in it is checked for control characters and
    shell-quoted; the command is this environment's own interpreter (:func:`interpreter`). Its first array
    task submits the finalize job (``afterok`` on the array); each task runs the build as a job step, so that
    ``scancel --signal=TERM`` reaches it, and passes a SIGTERM the batch shell gets (``--signal=B:TERM@N``,
    ``scancel -b``) on to the step."""
    q = shlex.quote
    res = res or Resources()
    exe = _plain("python", interpreter())
    data = _directive("--out", Path(data_dir).resolve())
    logs = Path(data) / "logs" / "slurm"
    spec = array_spec(indices if indices is not None else list(range(int(num_tasks))))
    opts = job_options(data, res, signal_before)
    lines = ["#!/bin/bash", f"#SBATCH --job-name={ARRAY_NAME}",
             f"#SBATCH --array={spec}" + (f"%{int(parallelism)}" if parallelism else ""),
             f"#SBATCH --output={q(_directive('--out', logs / '%A_%a.out'))}"]
    lines += [f"#SBATCH {o.split('=', 1)[0]}={q(o.split('=', 1)[1])}" if "=" in o else f"#SBATCH {o}" for o in opts]
    build = " ".join(q(a) for a in build_argv(recipe_path, data_dir, num_tasks, trees_dir, tasks_per_process))
    fin_opts = " ".join(q(o) for o in [f"--job-name={FINALIZE_NAME}", "--dependency=afterok:${SLURM_ARRAY_JOB_ID}",
                                       "--kill-on-invalid-dep=yes", f"--output={logs / 'finalize_%j.out'}", *opts])
    fin_opts = fin_opts.replace("'--dependency=afterok:${SLURM_ARRAY_JOB_ID}'",
                                '"--dependency=afterok:${SLURM_ARRAY_JOB_ID}"')
    lines += [
        "set -uo pipefail",
        f"mkdir -p {q(str(logs))}",
        "# The first array task submits the job that writes dataset.json once every array task succeeded.",
        'if [ -n "${SLURM_ARRAY_JOB_ID:-}" ] && [ "${SLURM_ARRAY_TASK_ID:-}" = "${SLURM_ARRAY_TASK_MIN:-}" ] &&'
        ' [ "${SLURM_RESTART_COUNT:-0}" = 0 ]; then',
        f"  sbatch --parsable {fin_opts} --wrap {q(_finalize_command(data))} ||"
        f" echo 'could not submit the finalize job: run orchardgen dataset finalize {data}' >&2",
        "fi",
        f"# Task $SLURM_ARRAY_TASK_ID of {int(num_tasks)} runs planned tasks i, i+{int(num_tasks)}, ...; a rerun"
        " resumes. On SIGTERM it ends its frame, exits 75 and is requeued.",
        f"cmd=({q(exe)} -m orchardgen.cluster.job {build})",
        'if [ -n "${SLURM_JOB_ID:-}" ] && command -v srun >/dev/null; then',
        '  cmd=(srun --ntasks=1 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" "${cmd[@]}")',
        "  trap 'scancel --signal=TERM \"$SLURM_JOB_ID\"' TERM",
        "fi",
        '"${cmd[@]}" &',
        "pid=$!",
        'while :; do wait "$pid"; rc=$?; kill -0 "$pid" 2>/dev/null || break; done',
        'exit "$rc"',
        "",
    ]
    return "\n".join(lines)


def write_sbatch(path, text: str) -> None:
    atomic.write_text(path, text)
    Path(path).chmod(0o755)
