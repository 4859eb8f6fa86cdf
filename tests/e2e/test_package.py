import subprocess
import sys

from tests.helpers import ROOT, run_process


def test_import_and_help_do_not_load_bpy_or_torch():
    code = ("import sys, orchardgen, orchardgen.cli; from click.testing import CliRunner; "
            "r = CliRunner().invoke(orchardgen.cli.cli, ['--help']); assert r.exit_code == 0; "
            "r = CliRunner().invoke(orchardgen.cli.cli, ['trees', '--help']); assert r.exit_code == 0; "
            "print(' '.join(m for m in ('bpy', 'torch', 'transformers') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == ""


def test_version_and_help():
    from orchardgen import __version__

    res = run_process("--version")
    assert res.returncode == 0 and __version__ in res.stdout
    res = run_process("--help")
    assert res.returncode == 0 and "trees" in res.stdout


