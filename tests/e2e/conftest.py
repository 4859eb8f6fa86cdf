"""Fixtures of the e2e tests. ``slurm_cluster``: a one-node SLURM cluster for the whole test run
(tools/slurm_local.py, the same code as `make slurm-up`), with ``SLURM_CONF`` pointing at it for the tests and the
processes they start. Tests that use it are marked ``slurm``; without the packages (or without root, which the
daemons need here) they skip, naming what is missing. ``slurm_ref``/``long_ref``: the local builds the SLURM
routes must reproduce. ``inputs``: the refiners' input prediction set on the session ``ref`` dataset."""

import os
import shutil

import pytest

from tests.helpers.slurm import LONG, RECIPE, build_local
from tests.helpers.stereo import noisy_metric_set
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


@pytest.fixture(scope="session")
def slurm_ref(tmp_path_factory):
    """tests/data/slurm_dataset.toml built locally: what every SLURM route must reproduce byte for byte."""
    return build_local(tmp_path_factory.mktemp("slurm_ref") / "data", RECIPE)


@pytest.fixture(scope="session")
def long_ref(tmp_path_factory):
    """tests/data/slurm_long.toml built locally, uninterrupted."""
    return build_local(tmp_path_factory.mktemp("long_ref") / "data", LONG)


@pytest.fixture(scope="module")
def inputs(ref):
    """A noisy, biased metric input set (``refine_resume_in``) for every frame of the tiny dataset."""
    name = noisy_metric_set(ref, "refine_resume_in")
    yield name
    shutil.rmtree(ref / "predictions" / name, ignore_errors=True)


@pytest.fixture(scope="module")
def cli_module():
    """The CLI in this process, with one torch thread (as the subprocesses), restored afterwards."""
    from click.testing import CliRunner

    from orchardgen.cli import cli as group

    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    runner = CliRunner()
    yield lambda *args: runner.invoke(group, [str(a) for a in args], catch_exceptions=False)
    torch.set_num_threads(threads)
