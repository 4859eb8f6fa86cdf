"""How every orchardgen job is submitted, both routes: the interpreter it runs (this environment's own), the sbatch
options all its jobs share (``--chdir`` to the folder of the work, ``--requeue``, appended logs, the resources,
a SIGTERM warning before the time limit) and the submitit executor that asks for exactly those."""

from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path

from orchardgen.cluster.resources import Resources
from orchardgen.errors import InputError


def interpreter() -> str:
    """The Python of the environment orchardgen runs in, as the environment names it.

    ``sys.executable`` is *not* resolved: in a virtualenv it is ``.venv/bin/python``, a link whose target (the
    base interpreter) does not see the venv's packages. Both the sbatch script and submitit run this one."""
    exe = sys.executable
    if not exe:
        raise InputError("cannot tell which Python runs orchardgen (sys.executable is empty); run it as"
                         " `python -m orchardgen.cli`")
    return os.path.abspath(exe)


def directive(option: str, value) -> str:
    """A value for an ``#SBATCH`` line: no control characters (a line break would end the line) and no backslash
    (sbatch reads it as an escape even inside single quotes)."""
    text = str(value)
    bad = next((c for c in text if ord(c) < 32 or ord(c) == 127), None)
    if bad is not None:
        raise InputError(f"{option}: must not contain control characters such as a line break, got {text!r}")
    if "\\" in text:
        raise InputError(f"{option}: must not contain a backslash (sbatch reads it as an escape), got {text!r}")
    return text


def job_options(workdir, res: Resources, signal_before: int, option: str = "--out") -> list[str]:
    """The sbatch options every job of one piece of work shares (not its name, array, output or dependency)."""
    where = directive(option, Path(workdir).resolve())
    return [f"--chdir={where}", "--requeue", "--open-mode=append", *res.sbatch_options()] + \
        ([f"--signal=TERM@{int(signal_before)}"] if signal_before else [])


def submitit_options(workdir, res: Resources, signal_before: int, option: str = "--out") -> dict:
    """:func:`job_options` as submitit's ``slurm_additional_parameters``."""
    extra = {o[2:].split("=", 1)[0]: (o.split("=", 1)[1] if "=" in o else True)
             for o in job_options(workdir, res, signal_before, option)}
    # submitit always asks for a warning signal (USR2@90 unless told): ours is SIGTERM (commands stop at a safe
    # point on it), and with --signal-before 0 the harmless SIGCONT stands in for none.
    extra.setdefault("signal", "CONT@1")
    return extra


def slurm_executor(folder, workdir, res: Resources, signal_before: int, name: str, parallelism: int = 1,
                   option: str = "--out"):
    """A submitit SLURM executor for this work, running :func:`interpreter`; logs in ``folder/%j``."""
    import submitit

    ex = submitit.AutoExecutor(folder=str(Path(folder).resolve() / "%j"), cluster="slurm",
                               slurm_python=shlex.quote(interpreter()))
    params = {"slurm_array_parallelism": parallelism,
              "slurm_additional_parameters": submitit_options(workdir, res, signal_before, option)}
    if res.time_s:
        params["timeout_min"] = res.submitit_parameters()["timeout_min"]
    ex.update_parameters(name=name, **params)
    return ex
