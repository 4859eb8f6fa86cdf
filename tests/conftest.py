"""Fixtures every folder shares, and the hooks that mark each test by its folder.

tests/unit (no Blender, no process), tests/render (starts Blender), tests/e2e (the CLI in processes, the study,
kill-and-resume, SLURM): a test gets the marker of its folder; `blender` goes to every render test and to every
test that takes a fixture that renders (RENDERING); the `slow` and `slurm` markers stay where the tests set them."""

import logging
import sys

import pytest
from click.testing import CliRunner

from tests.helpers import DATA, run_process

FOLDERS = ("unit", "render", "e2e")
# the session fixtures that start Blender (tests/unit/test_test_layout.py finds the same from the sources)
RENDERING = {"ref", "seq", "inputs", "slurm_ref", "long_ref"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        parts = item.path.relative_to(config.rootpath).parts if item.path.is_relative_to(config.rootpath) else ()
        kind = parts[1] if len(parts) > 2 and parts[0] == "tests" and parts[1] in FOLDERS else None
        if kind:
            item.add_marker(kind)
        if kind == "render" or RENDERING & set(item.fixturenames):
            item.add_marker("blender")
        # pytest-xdist (`make test`, `make test-fast`: --dist loadgroup): a file's tests stay on one worker (its
        # module fixtures are built once), and every test of the one-node SLURM cluster on one worker (one cluster)
        item.add_marker(pytest.mark.xdist_group("slurm" if "slurm_cluster" in item.fixturenames else str(item.path)))
    if getattr(config.option, "numprocesses", None):
        # the workers take the groups in this order: the long ones first (SLURM, then e2e, render, unit), so that
        # the many short unit files fill the end of the run rather than one long file holding it up
        rank = {"slurm": 0, "e2e": 1, "render": 2, "unit": 3}
        items.sort(key=lambda it: rank.get("slurm" if "slurm_cluster" in it.fixturenames else
                                           next((m.name for m in it.iter_markers() if m.name in FOLDERS), ""), 4))


@pytest.fixture(autouse=True)
def _orchardgen_logger_as_it_was():
    """The CLI (in-process: the ``cli`` fixture, a study, a command's main) sets up the "orchardgen" logger for a
    terminal and turns its propagation off; every test gets it back as it was, so caplog sees later records."""
    log = logging.getLogger("orchardgen")
    saved = (log.propagate, log.level, list(log.handlers))
    # and it starts from the default: a module or session fixture that ran the CLI in-process may have set it up
    log.propagate, log.handlers[:] = True, []
    log.setLevel(logging.NOTSET)
    yield
    log.propagate, log.handlers[:] = saved[0], saved[2]
    log.setLevel(saved[1])


@pytest.fixture
def one_torch_thread():
    """One torch thread while a test runs (where torch is loaded): tensors in tests are tiny, and on a shared 2-core
    machine several threads spin against each other (a test took 4 s with one thread, 255 s with two). Every unit
    test has it; a render or e2e file that trains in-process asks for it (``pytest.mark.usefixtures``)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def cli():
    """Run the CLI in-process; returns the click Result (stdout and stderr kept apart)."""
    from orchardgen.cli import cli as group

    runner = CliRunner()

    def run(*args):
        return runner.invoke(group, [str(a) for a in args], catch_exceptions=False, prog_name="orchardgen")

    return run


@pytest.fixture(scope="session")
def tiny_tree():
    from orchardgen.trees.procedural import generate

    return generate("tiny", 0, 0)


@pytest.fixture(scope="session")
def ref(tmp_path_factory):
    """The tiny test dataset (tests/data/tiny_dataset.toml), built once per session through the CLI."""
    out = tmp_path_factory.mktemp("ref") / "data"
    res = run_process("dataset", "build", DATA / "tiny_dataset.toml", "--out", out)
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="session")
def seq(tmp_path_factory):
    """Rendered sequences of the tiny tree (tests/data/selfsup): 6 frames per tree, 2 trees for training, 1 for
    validation; built once per session for the self-supervised tests and the kill-and-resume harness."""
    out = tmp_path_factory.mktemp("selfsup") / "data"
    res = run_process("dataset", "build", DATA / "selfsup" / "dataset.toml", "--out", out)
    assert res.returncode == 0, res.stderr
    return out
