"""What a SLURM job of orchardgen runs: one orchardgen command line, in a child process, requeued when it stops on
SIGTERM with status 75 (:data:`orchardgen.vocab.EXIT_RESUMABLE`: a render that ended its frame, a training run
that saved ``latest/``) while its job is still running and within its time limit
(:func:`orchardgen.cluster.scheduler.requeue_this_job`). The requeued job runs the same command, which resumes.

    python -m orchardgen.cluster.job dataset build RECIPE --out DATA --num-tasks N     # the sbatch scripts
    orchardgen.cluster.job.run_for_submitit(["da2", "train", ...])                     # submitit's jobs

The commands of one job route are the same for both routes, so they requeue and resume the same way."""

from __future__ import annotations

import signal
import subprocess
import sys

from orchardgen.vocab import EXIT_RESUMABLE


def out_of(argv: list[str]) -> str | None:
    """The value of ``--out`` in a command line (``--out X`` or ``--out=X``)."""
    for i, a in enumerate(argv):
        if a == "--out" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--out="):
            return a.split("=", 1)[1]
    return None


def resumed(argv: list[str]) -> list[str]:
    """``argv`` with ``--resume`` added when this is a requeued job (``SLURM_RESTART_COUNT`` > 0) and its ``--out``
    holds a checkpoint to resume (``latest/``: only the learners write one, and each takes ``--resume``)."""
    import os
    from pathlib import Path

    if int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0) < 1 or "--resume" in argv:
        return argv
    out = out_of(argv)
    if out and any((Path(out) / d).exists() for d in ("latest", ".old-latest")):
        return [*argv, "--resume"]
    return argv


def run(argv: list[str], python: str | None = None) -> int:
    """Run ``orchardgen ARGV`` in a child process and return its exit status; requeue this job on status 75. A
    SIGTERM to this process is passed on to the child (SLURM signals every process of a step, so the child may
    see it twice: it stops once). A requeued job resumes (:func:`resumed`)."""
    argv = resumed([str(a) for a in argv])
    child = subprocess.Popen([python or sys.executable, "-m", "orchardgen.cli", *map(str, argv)])

    def forward(signum, frame):
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)

    old = signal.signal(signal.SIGTERM, forward)
    try:
        rc = child.wait()
        if rc == EXIT_RESUMABLE:  # (the requeue ends this job with another SIGTERM: still taken by `forward`)
            from orchardgen.cluster.scheduler import requeue_this_job

            requeue_this_job()
    finally:
        signal.signal(signal.SIGTERM, old)
    return rc


def run_for_submitit(argv: list[str]) -> int:
    """The function submitit runs in a job: :func:`run`; status 75 leaves without a result (the job was requeued
    or is ending: submitit reruns the same call when it runs again), another failure raises."""
    rc = run(argv)
    if rc == EXIT_RESUMABLE:
        raise SystemExit(rc)
    if rc != 0:
        raise RuntimeError(f"orchardgen {' '.join(map(str, argv))} exited with status {rc}")
    return rc


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
