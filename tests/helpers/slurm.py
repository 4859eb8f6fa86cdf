"""Helpers of the `slurm` tests (the one-node cluster itself is the ``slurm_cluster`` fixture in
tests/e2e/conftest.py): the recipes they build, a local build of one, a command that must succeed, polling, the scheduler's view."""

import subprocess
import time

from tests.helpers import DATA, run_process

RECIPE = DATA / "slurm_dataset.toml"  # 4 GT-only tasks of 2 frames
LONG = DATA / "slurm_long.toml"  # 1 task of 80 frames


def build_local(out, recipe):
    """A local build with one CPU per task, as the jobs get (the thread count is recorded in every frame)."""
    res = run_process("dataset", "build", recipe, "--out", out, env={"SLURM_CPUS_PER_TASK": "1"})
    assert res.returncode == 0, res.stderr
    return out


def sh(*argv, check=True):
    res = subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=120)
    if check:
        assert res.returncode == 0, f"{argv}: {res.stderr}"
    return res


def wait_until(what, check, timeout=240, poll=0.3):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = check()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"not within {timeout} s: {what}")


def fields(job_id) -> dict:
    from orchardgen.cluster.scheduler import job_fields

    return job_fields(job_id)


def live(out) -> list:
    from orchardgen.cluster.scheduler import ACTIVE, jobs_in

    return [j for j in jobs_in(out) if j["state"] in ACTIVE]
