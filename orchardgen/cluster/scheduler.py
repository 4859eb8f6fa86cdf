"""The SLURM commands orchardgen uses (sbatch, squeue, sacct, scontrol, scancel), through their ordinary command
lines: submit, check a request without submitting it, read the scheduler's view of a folder's jobs, requeue the
job this process runs in. ``SLURM_CONF`` and the other SLURM variables of the environment apply as usual."""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess

from orchardgen.cluster.resources import Resources
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.cluster")

#: squeue/sacct states, by what they mean for the work
ACTIVE = {"PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "REQUEUED", "REQUEUE_FED", "REQUEUE_HOLD",
          "RESIZING", "SUSPENDED", "STAGE_OUT", "SIGNALING", "RESV_DEL_HOLD", "STOPPED"}
FAILED = {"FAILED", "TIMEOUT", "CANCELLED", "NODE_FAIL", "OUT_OF_MEMORY", "BOOT_FAIL", "DEADLINE", "PREEMPTED"}
DONE = {"COMPLETED"}


def available() -> bool:
    """Whether the SLURM client commands are on PATH."""
    return all(shutil.which(c) for c in ("sbatch", "squeue", "scontrol"))


def _run(argv: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)


def _require() -> None:
    if not available():
        raise InputError("--executor slurm: no SLURM here (sbatch, squeue and scontrol must be on PATH); see"
                         " docs/cluster.md")


_WHICH = (("partition", "--partition"), ("gres", "--gpus/--gres"), ("generic resource", "--gpus/--gres"),
          ("account", "--account"), ("qos", "--qos"), ("time limit", "--time"), ("memory", "--mem"))


def check(res: Resources, extra: list[str] = ()) -> None:
    """Ask the scheduler whether it would accept a job with this request (``sbatch --test-only``: nothing is
    submitted). A refusal is an :class:`InputError` naming the option(s) it is about."""
    _require()
    opts = res.sbatch_options() + list(extra)
    r = _run(["sbatch", "--test-only", *opts, "--wrap", "true"])
    if r.returncode == 0:
        return
    said = " ".join(line.strip() for line in r.stderr.splitlines() if line.strip()) or f"exit {r.returncode}"
    said = said.replace("sbatch: error: ", "")
    low = said.lower()
    named = [opt for key, opt in _WHICH if key in low]
    if not named:  # "Requested node configuration is not available": find the options it is about, one by one
        named = [o.split("=")[0] for o in opts if _run(["sbatch", "--test-only", o, "--wrap", "true"]).returncode]
        named = [{"--gres": "--gpus/--gres"}.get(n, n) for n in named]
    where = "/".join(dict.fromkeys(named)) or "resources"
    raise InputError(f"{where}: the scheduler refuses it: {said}"[:300])


def sbatch(options: list[str], script: str | None = None, wrap: str | None = None) -> str:
    """Submit (``sbatch --parsable``) a script file or a one-line command; returns the job id."""
    _require()
    argv = ["sbatch", "--parsable", *options] + (["--wrap", wrap] if wrap is not None else [str(script)])
    r = _run(argv)
    if r.returncode != 0:
        raise InputError(f"sbatch: {(r.stderr.strip() or r.stdout.strip()).splitlines()[-1:]}"[:300])
    return r.stdout.strip().split(";")[0]


def cancel(job_ids) -> None:
    ids = [str(j) for j in job_ids]
    if ids:
        _run(["scancel", *ids])


def _split(line: str, n: int) -> list[str] | None:
    parts = line.split("|")
    return parts if len(parts) == n else None


def jobs_in(folder) -> list[dict]:
    """The jobs the scheduler knows that run in ``folder`` (their working directory): squeue's view (pending,
    running, and finished jobs it still holds: ``MinJobAge``), then sacct's where accounting is kept. Each:
    ``id`` (``123_4`` for an array task), ``state``, ``reason``, ``name``, ``source`` (squeue or sacct)."""
    want = os.path.realpath(folder)
    seen: dict[str, dict] = {}
    if shutil.which("sacct"):
        r = _run(["sacct", "-n", "-P", "-X", "-S", "now-14days", "-o", "JobID,State,Reason,JobName,WorkDir"])
        if r.returncode == 0:
            for line in r.stdout.splitlines():
                p = _split(line, 5)
                if p and os.path.realpath(p[4]) == want:
                    seen[p[0]] = {"id": p[0], "state": p[1].split()[0], "reason": p[2], "name": p[3],
                                  "source": "sacct"}
    if shutil.which("squeue"):
        r = _run(["squeue", "-h", "-r", "-t", "all", "-o", "%i|%T|%r|%j|%Z"])
        if r.returncode == 0:
            for line in r.stdout.splitlines():
                p = _split(line, 5)
                if p and os.path.realpath(p[4]) == want:
                    seen[p[0]] = {"id": p[0], "state": p[1], "reason": p[2], "name": p[3], "source": "squeue"}
    return sorted(seen.values(), key=lambda j: [int(x) if x.isdigit() else 0 for x in re.split(r"[_\[\]]", j["id"])])


def this_job() -> str | None:
    """The id this process's job has for scontrol (``ARRAYID_TASK`` for an array task), or None outside a job."""
    arr, task = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    if arr and task:
        return f"{arr}_{task}"
    return os.environ.get("SLURM_JOB_ID") or None


def _seconds(text: str) -> int | None:
    m = re.match(r"^(?:(\d+)-)?(\d+):(\d+):(\d+)$", text or "")
    if not m:
        return None
    d, h, mi, s = (int(x or 0) for x in m.groups())
    return ((d * 24 + h) * 60 + mi) * 60 + s


def job_fields(job_id: str) -> dict:
    """``scontrol show job -o``'s fields of one job (empty when the scheduler does not know it)."""
    r = _run(["scontrol", "show", "job", "-o", str(job_id)])
    if r.returncode != 0 or not r.stdout.strip():
        return {}
    out = {}
    for tok in r.stdout.split("\n")[0].split():
        if "=" in tok:
            k, v = tok.split("=", 1)
            out.setdefault(k, v)
    return out


def requeue_this_job() -> bool:
    """Put the job this process runs in back in the queue after a stop on SIGTERM (exit status 75): only when
    the scheduler still counts it as running (a plain ``scancel`` makes it COMPLETING: cancelled, not requeued)
    and within its time limit (a job stopped by its ``--time`` is a failure: ``dataset submit`` resubmits it).
    Returns whether it was requeued."""
    jid = this_job()
    if jid is None or not shutil.which("scontrol"):
        return False
    f = job_fields(jid)
    state = f.get("JobState", "")
    run_s, limit_s = _seconds(f.get("RunTime", "")), _seconds(f.get("TimeLimit", ""))
    if state != "RUNNING":
        log.warning(f"job {jid} is {state or 'unknown to the scheduler'}: not requeued")
        return False
    if limit_s is not None and run_s is not None and run_s >= limit_s:
        log.warning(f"job {jid} reached its time limit ({f.get('TimeLimit')}): not requeued; resubmit it")
        return False
    r = _run(["scontrol", "requeue", jid])
    if r.returncode != 0:
        log.warning(f"job {jid}: scontrol requeue failed: {r.stderr.strip()}")
        return False
    log.warning(f"job {jid} stopped on SIGTERM and requeued: it resumes when it runs again")
    return True


def max_array_size() -> int | None:
    """The cluster's ``MaxArraySize`` (array indices run from 0 to one less), or None when it cannot be read."""
    r = _run(["scontrol", "show", "config"])
    m = re.search(r"^MaxArraySize\s*=\s*(\d+)", r.stdout, re.M) if r.returncode == 0 else None
    return int(m.group(1)) if m else None


def wait_for(folder, job_ids, poll_s: float = 2.0, timeout_s: float | None = None) -> list[dict]:
    """Wait until none of these jobs (array ids cover their tasks) is pending or running; returns the last view
    of the folder's jobs."""
    import time

    ids = [str(j) for j in job_ids if j]
    end = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        jobs = jobs_in(folder)
        live = [j for j in jobs if j["state"] in ACTIVE and any(j["id"] == i or j["id"].startswith(i + "_")
                                                                 for i in ids)]
        if not live or (end is not None and time.monotonic() > end):
            return jobs
        time.sleep(poll_s)
