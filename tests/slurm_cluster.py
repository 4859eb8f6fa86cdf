"""The ``slurm_cluster`` fixture: a one-node SLURM cluster for the whole test run (tools/slurm_local.py, the same
code as `make slurm-up`), with ``SLURM_CONF`` pointing at it for the tests and the processes they start. Tests
that use it are marked ``slurm``; without the packages (or without root, which the daemons need here) they
skip, naming what is missing."""

import os

import pytest

from tools import slurm_local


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
