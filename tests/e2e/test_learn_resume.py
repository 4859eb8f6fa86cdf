"""One kill-and-resume harness for the three learners (DA2 fine-tuning, refiners, self-supervised): each CLI is
SIGKILLed mid-epoch as a real subprocess, resumed with --resume, and its best weights, metrics (epochs.jsonl,
steps.jsonl, summary.json) and predictions equal an uninterrupted run's bit for bit."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tests.helpers import ROOT  # noqa: E402

pytestmark = [pytest.mark.blender, pytest.mark.slow]  # rendered datasets, several subprocesses a learner

ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclasses.dataclass
class Case:
    """A learner as the harness drives it: its train and predict command lines and its configuration."""

    name: str
    data: object
    train: list  # argv after `orchardgen`, without --out
    predict: list  # argv after `orchardgen`, without --run and --name
    config: str


def cli(*args, check=True):
    res = subprocess.run([sys.executable, "-m", "orchardgen.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                         text=True, env={**os.environ, **ONE_THREAD}, timeout=600)
    assert not check or res.returncode == 0, res.stderr[-3000:]
    return res


def kill_mid_epoch(argv, run, timeout=300):
    """Start the training CLI, SIGKILL it once latest/ holds a step inside an epoch; the state it left."""
    proc = subprocess.Popen([sys.executable, "-m", "orchardgen.cli", *map(str, argv)], cwd=ROOT,
                            env={**os.environ, **ONE_THREAD}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while True:
        p = run / "latest" / "train_state.json"
        try:
            state = json.loads(p.read_text())
            if state["step_in_epoch"] > 0:
                break
        except (OSError, ValueError):
            pass
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    return state


def jsonl(path, drop=("seconds",)):
    return [{k: v for k, v in json.loads(line).items() if k not in drop} for line in path.read_text().splitlines()]


def predictions(data, name):
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(data, name)
    return {(e["task_id"], fid): a for e in dataset.open(data).shards if e["split"] == "val"
            for fid, a in ps.iter_task(e["task_id"])}


def assert_same(case: Case, a, b):
    from safetensors.torch import load_file

    x, y = load_file(str(a / "best" / "model.safetensors")), load_file(str(b / "best" / "model.safetensors"))
    assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x), case.name
    assert jsonl(a / "epochs.jsonl") == jsonl(b / "epochs.jsonl")
    summary = json.loads((a / "summary.json").read_text())
    assert summary == json.loads((b / "summary.json").read_text())
    assert jsonl(a / "steps.jsonl") == jsonl(b / "steps.jsonl") and len(jsonl(a / "steps.jsonl")) == summary["step"]
    got = []
    for run in (a, b):
        name = f"learn_resume_{case.name}_{run.name}"
        cli(*case.predict, "--run", run, "--name", name)
        got.append(predictions(case.data, name))
        shutil.rmtree(case.data / "predictions" / name)
    assert got[0].keys() == got[1].keys() and got[0]
    for k in got[0]:
        assert np.array_equal(got[0][k], got[1][k]), k


def case(name, ref, seq, pred, cfg) -> Case:
    if name == "da2-bins":  # paper 001's two stages in one run: killed in stage 1 (no bins module yet)
        return Case(name, ref, ["da2", "train", ref, "--config", cfg, "--init", "tiny", "--device", "cpu"],
                    ["da2", "predict", ref, "--split", "val", "--input-size", "56", "--device", "cpu"],
                    'schema = "orchardgen.train/1"\n[model]\ninit = "tiny"\nhead = "bins"\nbins = 16\n'
                    'bins_relative_epochs = 1\n[data]\nsize = 28\nbatch_size = 2\nshuffle_buffer = 4\n[optim]\n'
                    'lr = 3e-4\n[train]\nepochs = 2\npatience = 2\ncheckpoint_every = 1\n')
    if name == "selfsup-mogadepth":  # paper 003's networks as published (MambaSync, ResNet-18 pose), tiny input
        return Case(name, seq, ["selfsup", "train", seq, "--config", cfg, "--size", "64x48", "--device",
                                "cpu"], ["selfsup", "predict", seq, "--split", "val", "--device", "cpu"],
                    'schema = "orchardgen.selfsup/1"\ndepth_net = "mogadepth"\npose_net = "resnet18"\n'
                    'moga_widths = [8, 8, 16, 16]\nmoga_n = 1\nstate_dim = 8\nbatch = 2\nepochs = 2\n'
                    'lr = 2e-3\npatience = 2\ncheckpoint_every = 1\n')
    if name == "da2":
        return Case(name, ref, ["da2", "train", ref, "--config", cfg, "--init", "tiny", "--device", "cpu"],
                    ["da2", "predict", ref, "--split", "val", "--input-size", "56", "--device", "cpu"],
                    'schema = "orchardgen.train/1"\n[model]\ninit = "tiny"\n[data]\nsize = 28\nbatch_size = 2\n'
                    'shuffle_buffer = 4\n[optim]\nlr = 3e-4\n[train]\nepochs = 2\npatience = 2\ncheckpoint_every = 1\n')
    if name == "refine":
        return Case(name, ref, ["refine", "train", ref, "--pred", pred, "--config", cfg],
                    ["refine", "predict", ref, "--split", "val"],
                    'schema = "orchardgen.refine/1"\nbase = 8\nlevels = 2\nwidth = 80\nheight = 56\nlr = 3e-3\n'
                    'warmup_steps = 2\nepochs = 3\npatience = 3\ncheckpoint_every = 1\n')
    return Case(name, seq, ["selfsup", "train", seq, "--config", cfg, "--size", "64x48", "--device", "cpu"],
                ["selfsup", "predict", seq, "--split", "val", "--device", "cpu"],
                'schema = "orchardgen.selfsup/1"\nbase = 8\npose_base = 8\nbatch = 2\nepochs = 2\nlr = 2e-3\n'
                'patience = 2\ncheckpoint_every = 1\n')


@pytest.mark.parametrize("learner", ["da2", "refine", "selfsup", "da2-bins", "selfsup-mogadepth"])
def test_sigkill_mid_epoch_then_resume_equals_an_uninterrupted_run(learner, request, tmp_path):
    ref = request.getfixturevalue("ref") if not learner.startswith("selfsup") else None
    seq = request.getfixturevalue("seq") if learner.startswith("selfsup") else None
    pred = request.getfixturevalue("inputs") if learner == "refine" else None
    cfg = tmp_path / "learner.toml"
    c = case(learner, ref, seq, pred, cfg)
    cfg.write_text(c.config)
    base, run = tmp_path / "base", tmp_path / "killed"
    cli(*c.train, "--out", base)
    state = kill_mid_epoch([*c.train, "--out", run], run)
    steps = json.loads((base / "summary.json").read_text())["step"]
    assert 0 < state["step"] < steps and not (run / "summary.json").exists()  # it really was cut short
    cli(*c.train, "--out", run, "--resume")
    assert_same(c, base, run)
    # nothing the killed run was writing is left: no temp file, half-swapped checkpoint or staging folder
    left = [p for p in run.rglob("*") if p.name.startswith((".tmp-", ".old-")) or p.name.endswith((".tmp", "~"))]
    assert left == [], left
    # resuming with a setting the stage does not let change is refused, naming the setting
    res = cli(*c.train, "--out", run, "--resume", *(["--seed", "7"] if not learner.startswith("da2") else ["--split-seed", "3"]),
              check=False)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert ("seed = " in res.stderr) and "--resume" in res.stderr
