"""The ``slurm_cluster`` fixture: a one-node SLURM cluster for the whole test run (tools/slurm_local.py, the same
code as `make slurm-up`), with ``SLURM_CONF`` pointing at it for the tests and the processes they start. Tests
that use it are marked ``slurm``; without the packages (or without root, which the daemons need here) they
skip, naming what is missing."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools import slurm_local

DATA = Path(__file__).resolve().parent / "data"
RECIPE = DATA / "slurm_dataset.toml"  # 4 GT-only tasks of 2 frames
LONG = DATA / "slurm_long.toml"  # 1 task of 80 frames


@pytest.fixture(scope="session")
def slurm_cluster(tmp_path_factory):
    missing = slurm_local.missing()
    if missing:
        pytest.skip(f"SLURM is not installed: no {', '.join(missing)} (apt-get install {' '.join(slurm_local.PACKAGES)})")
    if os.geteuid() != 0:
        pytest.skip("the one-node SLURM cluster runs its daemons as root (tools/slurm_local.py)")
    d = tmp_path_factory.mktemp("slurm")
    slurm_local.start(d)
    mp = pytest.MonkeyPatch()
    mp.setenv("SLURM_CONF", str(d / "slurm.conf"))
    try:
        yield d
    finally:
        mp.undo()
        slurm_local.stop(d)


def _local(tmp_path_factory, recipe, name):
    """A local build with one CPU per task, as the jobs get (the thread count is recorded in every frame)."""
    out = tmp_path_factory.mktemp(name) / "data"
    res = subprocess.run([sys.executable, "-m", "orchardgen.cli", "dataset", "build", str(recipe), "--out", str(out)],
                         capture_output=True, text=True, env={**os.environ, "SLURM_CPUS_PER_TASK": "1"})
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="session")
def slurm_ref(tmp_path_factory):
    """tests/data/slurm_dataset.toml built locally: what every SLURM route must reproduce byte for byte."""
    return _local(tmp_path_factory, RECIPE, "slurm_ref")


@pytest.fixture(scope="session")
def long_ref(tmp_path_factory):
    """tests/data/slurm_long.toml built locally, uninterrupted."""
    return _local(tmp_path_factory, LONG, "long_ref")
