"""``study --executor slurm`` on the one-node cluster: one job per step in an afterok chain; a step's job
cancelled takes its dependents with it (--kill-on-invalid-dep), and a rerun resubmits only what is not verified
and ends with the same tables as a local run."""

import re
from pathlib import Path

import pytest

from tests.helpers import run_process
from tests.helpers.slurm import live, sh, wait_until

pytestmark = [pytest.mark.slurm, pytest.mark.blender]


def _recipe(tmp_path, data):
    p = tmp_path / "micro.toml"
    p.write_text(f'''schema = "orchardgen.study/1"
name = "slurm"
seeds = [0]

[datasets.TRUNK]
path = "{data}"
[datasets.SPUR]
path = "{data}"

[[models]]
name = "rel"
predictor = "test-relative"

[calibration]
winsor = "0,100"
erosion = "0"
min_gt_std = "0"
eval_masks = ["trunk"]

[finetune]
enabled = false
[refine]
enabled = false
''')
    return p


def _tables(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_text().replace(str(out), "OUT")
            for p in sorted((out / "tables").glob("*")) if p.is_file()}


def test_study_chain_cancel_and_rerun(slurm_cluster, slurm_ref, tmp_path):
    recipe = _recipe(tmp_path, slurm_ref)
    local = tmp_path / "local"
    res = run_process("study", "run", recipe, "--out", local)
    assert res.returncode == 0, res.stderr
    out = tmp_path / "slurm"
    res = run_process("study", "run", recipe, "--out", out, "--executor", "slurm", "--cpus-per-task", "1")
    assert res.returncode == 0, res.stderr
    jobs = dict(reversed(line.split()) for line in res.stdout.splitlines() if re.match(r"^\d+  \S+$", line))
    assert len(jobs) == 15 and "tables" in jobs
    victim = jobs["fit:TRUNK:rel:s0"]
    sh("scancel", victim)  # waiting on its sweep: its own dependents can never run
    wait_until("the study's jobs to end", lambda: not live(out), timeout=300, poll=1)
    assert not (out / "tables" / "index.json").exists()
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / ".stamps").glob("*.json")}
    assert 6 <= len(stamps) < 15  # the SPUR chain and the TRUNK steps before the cancelled one
    res = run_process("study", "run", recipe, "--out", out, "--executor", "slurm", "--cpus-per-task", "1", "--wait",
                      timeout=600)
    assert res.returncode == 0, res.stderr + res.stdout
    resubmitted = [line.split()[1] for line in res.stdout.splitlines() if re.match(r"^\d+  \S+$", line)]
    assert "fit:TRUNK:rel:s0" in resubmitted and "predict:SPUR:rel" not in resubmitted
    assert len(resubmitted) == 15 - len(stamps)  # what was not verified (the tables always run)
    assert all((out / ".stamps" / k).stat().st_mtime_ns == v for k, v in stamps.items())
    assert _tables(out) == _tables(local)
