"""The resource options of every command that submits to SLURM (``dataset submit``, ``study --executor slurm``),
one definition: ``resource_options`` adds them to a click command and ``Resources.of(**kw)`` checks them."""

from __future__ import annotations

import click

OPTIONS = (
    click.option("--partition", help="SLURM partition (or a comma-separated list)."),
    click.option("--time", "time", metavar="LIMIT",
                 help="Time limit per job: minutes, MM:SS, HH:MM:SS or D-HH:MM:SS."),
    click.option("--cpus-per-task", "--cpus", "cpus_per_task", type=click.IntRange(1, 4096), help="CPUs per job."),
    click.option("--mem", metavar="SIZE", help="Memory per job: GB (16) or with a unit (16G, 500M)."),
    click.option("--gpus", type=click.IntRange(0, 1024), help="GPUs per job (asked for as --gres=gpu:N)."),
    click.option("--gres", help="Generic resources, e.g. gpu:a100:1 (GPUs of a type) or other names."),
    click.option("--account", help="SLURM account to charge."),
    click.option("--qos", help="SLURM quality of service."),
    click.option("--signal-before", "signal_before", type=click.IntRange(0, 86400), default=90, show_default=True, metavar="SECONDS",
                 help="SIGTERM this long before the time limit: the job stops at a safe point, exits 75 and is"
                      " requeued to resume (0: no warning; the limit then ends it as failed)."),
)

RESOURCE_KEYS = ("partition", "time", "cpus_per_task", "mem", "gpus", "gres", "account", "qos")


def resource_options(f):
    for opt in reversed(OPTIONS):
        f = opt(f)
    return f


def pop_resources(kw: dict):
    """Take the resource options out of a command's keyword arguments; returns (Resources, signal_before)."""
    from orchardgen.cluster.resources import Resources

    from orchardgen.errors import InputError

    res = Resources.of(**{k: kw.pop(k) for k in RESOURCE_KEYS})
    signal_before = kw.pop("signal_before")
    if signal_before < 0:
        raise InputError(f"--signal-before: must be 0 (no warning) or more seconds, got {signal_before}")
    if signal_before and res.time_s is not None and signal_before >= res.time_s:
        raise InputError(f"--signal-before: {signal_before} s is not before the end of --time ({res.time_s} s):"
                         " the job would be told to stop as it starts")
    return res, signal_before
