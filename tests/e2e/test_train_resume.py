"""`orchardgen da2 train` survives a killed job: latest/ every N steps, SIGKILL or SIGTERM then --resume gives the
uninterrupted run's weights bit for bit; resume skips consumed rows without decoding; selection on RMSE."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from orchardgen.learn.logs import read_epochs  # noqa: E402

torch = pytest.importorskip("torch")

from tests.helpers import ROOT  # noqa: E402

pytestmark = pytest.mark.blender  # the session `ref` dataset is rendered

STEPS = 8  # 8 training frames, batch 2: 4 steps an epoch, 2 epochs
CONFIG = """schema = "orchardgen.train/1"
[model]
init = "tiny"
[data]
size = 28
batch_size = 2
shuffle_buffer = 4
[optim]
lr = 3e-4
[train]
epochs = 2
patience = 2
checkpoint_every = 1
"""
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # the same numerics in and out of process


@pytest.fixture(scope="module")
def setup(ref, tmp_path_factory, cli_module):
    d = tmp_path_factory.mktemp("resume")
    cfg = d / "train.toml"
    cfg.write_text(CONFIG)
    base = d / "base"
    res = cli_module("da2", "train", ref, "--config", cfg, "--out", base, "--init", "tiny", "--device", "cpu")
    assert res.exit_code == 0, res.output
    return cfg, base


def start(ref, cfg, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "orchardgen.cli", "da2", "train", str(ref), "--config",
                             str(cfg), "--out", str(out), "--init", "tiny", "--device", "cpu", *extra],
                            cwd=ROOT, env={**os.environ, **ONE_THREAD}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_checkpoint(proc, run, timeout=120):
    t0 = time.monotonic()
    while not (run / "latest" / "train_state.json").is_file():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.01)


def assert_same_run(a, b):
    from safetensors.torch import load_file

    for sub in ("latest", "best"):
        x = load_file(str(a / sub / "model.safetensors"))
        y = load_file(str(b / sub / "model.safetensors"))
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]), (sub, k)
    ha, hb = (read_epochs(r) for r in (a, b))
    assert [{k: v for k, v in h.items() if k != "seconds"} for h in ha] == \
           [{k: v for k, v in h.items() if k != "seconds"} for h in hb]
    sa, sb = (json.loads((r / "latest" / "train_state.json").read_text()) for r in (a, b))
    assert sa["step"] == sb["step"] == STEPS and sa["stage"]["scheduler"] == sb["stage"]["scheduler"]


def test_sigkill_after_first_checkpoint_then_resume_is_bit_equal(ref, setup, cli_module, tmp_path):
    cfg, base = setup
    run = tmp_path / "killed"
    proc = start(ref, cfg, run)
    wait_for_checkpoint(proc, run)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "summary.json").exists()  # it really was cut short
    d = run / "latest" if (run / "latest").is_dir() else run / ".old-latest"  # a kill between two renames
    assert json.loads((d / "train_state.json").read_text())["step"] < STEPS
    res = cli_module("da2", "train", ref, "--config", cfg, "--out", run, "--init", "tiny", "--device", "cpu",
                     "--resume")
    assert res.exit_code == 0, res.output
    assert_same_run(base, run)


def test_sigterm_saves_exits_75_and_resumes_bit_equal(ref, setup, cli_module, tmp_path):
    from orchardgen.vocab import EXIT_RESUMABLE

    assert EXIT_RESUMABLE == 75
    cfg, base = setup
    run = tmp_path / "termed"
    proc = start(ref, cfg, run)
    wait_for_checkpoint(proc, run)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 75, err
    assert "SIGTERM" in err and "--resume" in err
    summary = json.loads((run / "summary.json").read_text())
    state = json.loads((run / "latest" / "train_state.json").read_text())
    assert summary["stopped"] == "sigterm" and 1 <= state["step"] == summary["step"] < STEPS
    res = cli_module("da2", "train", ref, "--config", cfg, "--out", run, "--init", "tiny", "--device", "cpu",
                     "--resume")
    assert res.exit_code == 0, res.output
    assert_same_run(base, run)
    assert "75" in cli_module("da2", "train", "--help").output


def test_history_and_selection_on_rmse(setup):
    _, base = setup
    hist = read_epochs(base)
    summary = json.loads((base / "summary.json").read_text())
    assert summary["select"] == "rmse" and len(hist) == 2
    for h in hist:
        for k in ("train_loss", "val_rmse_per_image", "val_rmse_pooled", "val_silog", "invalid_pixels",
                  "invalid_fraction", "val_selected", "best_epoch"):
            assert k in h, k
        assert h["val_selected"] == h["val_rmse_per_image"] and h["invalid_pixels"] == 0 and h["val_pixels"] > 0
    best = min(hist, key=lambda h: h["val_rmse_per_image"])
    assert summary["best_epoch"] == best["epoch"] == hist[-1]["best_epoch"]
    info = json.loads((base / "best" / "orchardgen.json").read_text())
    assert info["model_info"]["epoch"] == best["epoch"] and info["val"]["select"] == "rmse"
    header = set(hist[0])
    assert {"val_rmse_per_image", "val_rmse_pooled", "invalid_fraction", "best_epoch"} <= set(header)


def test_validation_scores_invalid_predictions_at_the_floor(ref):
    from orchardgen.depth.metrics import FLOOR_M
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.data import ShardFrames
    from orchardgen.train.loop import validate

    class Const(torch.nn.Module):  # predicts NaN on the left half, 2 m elsewhere
        def forward(self, pixel_values):
            p = torch.full(pixel_values.shape[:1] + pixel_values.shape[2:], 2.0)
            p[..., : p.shape[-1] // 2] = float("nan")
            return type("Out", (), {"predicted_depth": p})()

    ds = ShardFrames(ref, "val", 28, 0, False)
    cfg = TrainConfig(size=28)
    v = validate(Const(), ds, cfg, "cpu")
    sq, n, bad, per = 0.0, 0, 0, []
    for s in ds:
        gt = s["depth"].numpy().astype(np.float64)
        m = s["masks"].numpy()[0] & (gt > 0)
        if not m.any():
            continue
        p = np.full(gt.shape, 2.0)
        p[:, : gt.shape[1] // 2] = FLOOR_M
        e = (p - gt)[m]
        sq, n, bad = sq + e @ e, n + e.size, bad + int(m[:, : gt.shape[1] // 2].sum())
        per.append(np.sqrt(e @ e / e.size))
    assert bad > 0 and v["invalid_pixels"] == bad and v["val_pixels"] == n
    assert v["invalid_fraction"] == pytest.approx(bad / n)
    assert v["val_rmse_pooled"] == pytest.approx(np.sqrt(sq / n), rel=1e-9)
    assert v["val_rmse_per_image"] == pytest.approx(np.mean(per), rel=1e-9)


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_skips_consumed_batches_without_decoding(ref, workers, monkeypatch):
    from orchardgen.dataset import shard
    from orchardgen.train.data import ShardFrames

    def loader(ds, bs):
        return torch.utils.data.DataLoader(ds, batch_size=bs, num_workers=workers, drop_last=True)

    for bs in (1, 3):
        full = [(b["frame_id"], b["image"]) for b in loader(ShardFrames(ref, "train", 28, 0, True, None, 4), bs)]
        for s in range(len(full) + 1):
            ds = ShardFrames(ref, "train", 28, 0, True, None, 4)
            ds.skip_batches(s, bs)
            rest = [(b["frame_id"], b["image"]) for b in loader(ds, bs)]
            assert [r[0] for r in rest] == [f[0] for f in full[s:]], (bs, s)
            assert all(torch.equal(a[1], b[1]) for a, b in zip(rest, full[s:]))
    # In one process: each remaining sample is decoded once, a skipped one never.
    calls = []
    real = shard.decode_row
    monkeypatch.setattr(shard, "decode_row", lambda row: calls.append(row["frame_id"]) or real(row))
    ds = ShardFrames(ref, "train", 28, 0, True, None, 4)
    ds.skip_batches(3, 2)
    got = [s["frame_id"] for s in ds]
    assert len(got) == len(ds) - 6 and sorted(calls) == sorted(got)
