"""``orchardgen cluster submit [resources] -- COMMAND ...``: one orchardgen command as a SLURM job, the one way to
send the learners (``da2 train``, ``refine train``, ``selfsup train``) or any other command to the scheduler."""

from __future__ import annotations

import shlex
from pathlib import Path

import click

from orchardgen.cluster.job import out_of
from orchardgen.cluster.options import resource_options
from orchardgen.commands import group as command_group
from orchardgen.errors import InputError


def _command(argv: list[str]):
    """The click command ``argv`` names and how many words name it (``refine train``: 2)."""
    from orchardgen.cli import cli

    cmd, words = cli, 0
    for word in argv:
        sub = cmd.commands.get(word) if isinstance(cmd, click.Group) else None
        if sub is None:
            break
        cmd, words = sub, words + 1
    if words == 0 or isinstance(cmd, click.Group):
        raise InputError(f"COMMAND: not an orchardgen command: {' '.join(argv[:2]) or '(none)'}")
    return cmd, words


@command_group("cluster")
def group() -> None:
    """Send any command to SLURM as one requeued job.

    A learner stopped by SIGTERM saves latest/, the job is requeued and resumes with --resume."""


@group.command("submit", context_settings={"ignore_unknown_options": True, "allow_interspersed_args": False})
@resource_options
@click.option("--job-name", "job_name", help="SLURM job name (default: orchardgen-COMMAND).")
@click.option("--wait", is_flag=True, help="Wait for the job (requeues included) and exit with its outcome.")
@click.argument("command", nargs=-1, type=click.UNPROCESSED, required=True)
def submit_cmd(command, job_name, wait, **kw) -> None:
    """Submit `orchardgen COMMAND ...` as one SLURM job (e.g. `orchardgen cluster submit --gpus 1 --time 8:00:00 --
    da2 train DATA --config C --out RUN`). The command runs as a job step in the folder of its --out; on SIGTERM (the
    --signal-before warning, preemption, scancel --signal=TERM) a learner saves latest/ and exits 75, the job is
    requeued, and the requeued job runs it again with --resume. The resources are checked with the scheduler
    before anything is submitted."""
    from orchardgen.cluster import scheduler
    from orchardgen.cluster.executor import directive, interpreter, job_options
    from orchardgen.cluster.options import pop_resources

    argv = list(command)
    res, signal_before = pop_resources(kw)
    cmd, words = _command(argv)
    out = out_of(argv)
    if out is None:
        raise InputError(f"COMMAND: orchardgen {' '.join(argv[:words])} has no --out: the job runs in that folder")
    run = Path(out).resolve()
    directive("--out", run)
    label = job_name or "orchardgen-" + "-".join(argv[:words])
    directive("--job-name", label)
    scheduler.check(res)
    run.mkdir(parents=True, exist_ok=True)
    opts = [f"--job-name={label}", f"--output={run}/slurm-%j.out", *job_options(run, res, signal_before)]
    q = shlex.quote
    wrap = ('exec srun --ntasks=1 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" '
            + " ".join(q(a) for a in [interpreter(), "-m", "orchardgen.cluster.job", *argv]))
    job = scheduler.sbatch(opts, wrap=wrap)
    click.echo(f"submitted job {job}: orchardgen {' '.join(q(a) for a in argv)}  (log {run}/slurm-{job}.out)")
    if wait:
        scheduler.wait_for(run, [job])
        state = scheduler.job_fields(job).get("JobState", "gone")
        click.echo(f"job {job}: {state}")
        if state != "COMPLETED":
            raise SystemExit(1)
