import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
LAB_TREES = ROOT.parent / "shared" / "lab-trees"


@pytest.fixture
def cli():
    """Run the CLI in-process; returns the click Result (stdout and stderr kept apart)."""
    from orchardgen.cli import cli as group

    runner = CliRunner()

    def run(*args):
        return runner.invoke(group, [str(a) for a in args], catch_exceptions=False)

    return run


def run_process(*args, **kw):
    """Run ``python -m orchardgen.cli ...`` in a fresh process."""
    env = dict(os.environ, **kw.pop("env", {}))
    return subprocess.run([sys.executable, "-m", "orchardgen.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=kw.pop("cwd", ROOT), **kw)


@pytest.fixture(scope="session")
def tiny_tree():
    from orchardgen.trees.procedural import generate

    return generate("tiny", 0, 0)
