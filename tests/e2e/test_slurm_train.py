"""A learner submitted with ``orchardgen cluster submit`` (the one way for train, refine train and selfsup train): on
``scancel --signal=TERM`` it saves latest/, exits 75, its job is requeued, and the requeued job resumes with
--resume to the weights of an uninterrupted local run, bit for bit."""

import json
import re

import pytest

from tests.helpers import run_process
from tests.helpers.slurm import fields, sh, wait_until

torch = pytest.importorskip("torch")
pytestmark = [pytest.mark.slurm, pytest.mark.blender]

CONFIG = """schema = "orchardgen.train/1"
[model]
init = "tiny"
[data]
size = 56
batch_size = 2
shuffle_buffer = 4
[optim]
lr = 3e-4
[train]
epochs = 12
patience = 12
checkpoint_every = 1
"""
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def test_submitted_training_is_preempted_requeued_and_resumes(slurm_cluster, slurm_ref, tmp_path):
    from safetensors.torch import load_file

    cfg = tmp_path / "train.toml"
    cfg.write_text(CONFIG)
    args = ["da2", "train", slurm_ref, "--config", cfg, "--init", "tiny", "--device", "cpu"]
    base = tmp_path / "base"
    res = run_process(*args, "--out", base, env=ONE_THREAD)
    assert res.returncode == 0, res.stderr
    run = tmp_path / "run"
    res = run_process("cluster", "submit", "--cpus-per-task", "1", "--", *args, "--out", run, env=ONE_THREAD)
    assert res.returncode == 0, res.stderr
    job = re.search(r"submitted job (\d+)", res.stdout).group(1)
    wait_until("the first checkpoint", lambda: (run / "latest" / "train_state.json").is_file(), poll=0.01)
    sh("scancel", "--signal=TERM", job)
    wait_until("the requeue", lambda: (lambda f: f.get("Restarts") == "1" and f.get("JobState") == "PENDING")(
        fields(job)), timeout=90)
    log = (run / f"slurm-{job}.out").read_text()
    assert "SIGTERM" in log and "requeued" in log, log[-2000:]
    stopped_at = json.loads((run / "latest" / "train_state.json").read_text())["step"]
    wait_until("the node to release the stopped run", lambda: sh("sinfo", "-h", "-o", "%T").stdout.strip() == "idle")
    # it starts again by itself once its old credential expires (cred_expire = 10 s): starting it by hand
    # sooner makes slurmd refuse it ("Job credential revoked")
    wait_until("the job's end", lambda: fields(job).get("JobState") in ("COMPLETED", "FAILED", None), timeout=300)
    f = fields(job)
    log = (run / f"slurm-{job}.out").read_text()
    assert f.get("JobState") == "COMPLETED", ({k: f.get(k) for k in ("Reason", "ExitCode", "Restarts")},
                                              log.splitlines()[-25:])
    final = json.loads((run / "latest" / "train_state.json").read_text())["step"]
    assert stopped_at < final
    for sub in ("latest", "best"):
        x, y = load_file(str(run / sub / "model.safetensors")), load_file(str(base / sub / "model.safetensors"))
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x), sub
