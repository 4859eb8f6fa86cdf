"""Self-supervised depth from sequences: view synthesis, losses, networks, sequences, a short training run
on rendered tiny-tree sequences (predicted and ground-truth poses), predict → eval, the CLI.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_selfsup.py.
"""


import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

from tests.helpers import ROOT, run_process  # noqa: E402

W, H = 64, 48


# ---------------------------------------------------------------------- view synthesis


# ---------------------------------------------------------------------- losses and networks


# ---------------------------------------------------------------------- sequences and poses


# ---------------------------------------------------------------------- rendered sequences



def test_help_does_not_import_torch():
    res = run_process("selfsup", "train", "--help")
    assert res.returncode == 0 and "--poses" in res.stdout
    import subprocess
    import sys

    code = "import sys; from orchardgen.cli import cli; import orchardgen.commands.selfsup; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.strip() == "False", out.stderr


def test_the_sequence_dataset_recipe_plans(tmp_path):
    res = run_process("dataset", "plan", ROOT / "datasets" / "sequence.toml", "--out", tmp_path / "d", "--no-estimate")
    assert res.returncode == 0, res.stderr
    assert "12 tasks, 96 frames" in res.stdout + res.stderr
