"""`orchardgen refine train` survives a killed job and selects on validation RMSE: latest/ every N steps,
SIGKILL or SIGTERM then --resume gives the uninterrupted run's weights bit for bit; resume leaves out consumed
groups without decoding their shards; an existing run is refused unless --resume/--overwrite; invalid
refined depths are scored at the floor; working-size and full-resolution scoring."""

import json
import os
import shutil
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

PRED = "refine_resume_in"  # the input prediction set of the `inputs` fixture (tests/e2e/conftest.py)
EPOCHS = 4
CONFIG = f"""schema = "orchardgen.refine/1"
base = 8
levels = 2
width = 80
height = 56
lr = 3e-3
warmup_steps = 2
epochs = {EPOCHS}
patience = {EPOCHS}
checkpoint_every = 1
"""
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # the same numerics in and out of process


@pytest.fixture(scope="module")
def setup(ref, inputs, tmp_path_factory, cli_module):
    d = tmp_path_factory.mktemp("refine_resume")
    cfg = d / "refine.toml"
    cfg.write_text(CONFIG)
    base = d / "base"
    res = cli_module("refine", "train", ref, "--pred", inputs, "--config", cfg, "--out", base)
    assert res.exit_code == 0, res.output
    return cfg, base


def start(ref, cfg, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "orchardgen.cli", "refine", "train", str(ref), "--pred",
                             PRED, "--config", str(cfg), "--out", str(out), *extra],
                            cwd=ROOT, env={**os.environ, **ONE_THREAD}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_checkpoint(proc, run, timeout=120):
    t0 = time.monotonic()
    while not (run / "latest" / "train_state.json").is_file():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.005)


def total_steps(base):
    return json.loads((base / "summary.json").read_text())["step"]


def assert_same_run(a, b):
    from safetensors.torch import load_file

    for name in ("latest/model.safetensors", "best/model.safetensors"):
        x, y = load_file(str(a / name)), load_file(str(b / name))
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]), (name, k)
    assert read_epochs(a) == read_epochs(b)
    sa, sb = (json.loads((r / "latest" / "train_state.json").read_text()) for r in (a, b))
    assert sa == sb and sa["step"] == total_steps(a) and sa["epoch"] == EPOCHS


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
    assert json.loads((d / "train_state.json").read_text())["step"] < total_steps(base)
    res = cli_module("refine", "train", ref, "--pred", PRED, "--config", cfg, "--out", run, "--resume")
    assert res.exit_code == 0, res.output
    assert_same_run(base, run)


def test_sigterm_saves_exits_75_and_resumes_bit_equal(ref, setup, cli_module, tmp_path):
    from orchardgen.commands.refine import EXIT_RESUMABLE
    from orchardgen import vocab

    assert EXIT_RESUMABLE == vocab.EXIT_RESUMABLE == 75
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
    assert summary["stopped"] == "sigterm" and 1 <= state["step"] == summary["step"] < total_steps(base)
    res = cli_module("refine", "train", ref, "--pred", PRED, "--config", cfg, "--out", run, "--resume")
    assert res.exit_code == 0, res.output
    assert_same_run(base, run)
    assert "75" in cli_module("refine", "train", "--help").output


def test_existing_run_refused_unless_resume_or_overwrite(ref, setup, cli_module, tmp_path):
    cfg, base = setup
    run = tmp_path / "again"
    shutil.copytree(base, run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    res = cli_module("refine", "train", ref, "--pred", PRED, "--config", cfg, "--out", run, "--lr", "0.5")
    assert res.exit_code == 2 and "already holds a refinement run; use --resume" in res.output, res.output
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing touched
    res = cli_module("refine", "train", ref, "--pred", PRED, "--config", cfg, "--out", run, "--resume",
                     "--lr", "0.5")
    assert res.exit_code == 2 and "was started with lr = 0.003" in res.output, res.output
    (run / "stray.txt").write_text("mine")
    res = cli_module("refine", "train", ref, "--pred", PRED, "--config", cfg, "--out", run, "--overwrite")
    assert res.exit_code == 0, res.output
    assert_same_run(base, run)
    assert (run / "stray.txt").read_text() == "mine"  # --overwrite removes the run's files only


def test_history_and_selection_on_rmse(setup):
    _, base = setup
    hist = read_epochs(base)
    summary = json.loads((base / "summary.json").read_text())
    assert summary["select"] == "rmse" and summary["record"]["score_at"] == "working" and len(hist) == EPOCHS
    for h in hist:
        for k in ("train_loss", "val_loss", "val_rmse_per_view", "val_rmse_pooled", "invalid_pixels",
                  "invalid_fraction", "val_selected", "best_epoch", "score_at"):
            assert k in h, k
        assert h["val_selected"] == h["val_rmse_per_view"] and h["val_pixels"] > 0 and h["val_frames"] == 2
        assert h["score_at"] == "working" and h["invalid_pixels"] == 0
    best = min(hist, key=lambda h: h["val_rmse_per_view"])
    assert summary["best_epoch"] == best["epoch"] == hist[-1]["best_epoch"]
    assert summary["best_value"] == best["val_rmse_per_view"]
    header = set(hist[0])
    assert {"val_rmse_per_view", "val_rmse_pooled", "invalid_fraction", "best_epoch"} <= set(header)


def test_resume_leaves_out_consumed_groups_without_decoding(ref, inputs, monkeypatch):
    from orchardgen.dataset import shard
    from orchardgen.refine.data import GroupPlan

    def plan():
        return GroupPlan(ref, "train", inputs, 1, (80, 56))

    p = plan()
    n = len(p)
    assert n == 4 and len(p.shards) == 2  # 2 training trees, one stereo pair each, both views as targets
    rng = lambda: np.random.default_rng(7)  # noqa: E731
    full = list(p.stream(rng()))
    assert sorted(g["frame_ids"][0] for g in full) == sorted(f for _, sp in p.shards for g in sp for f in g[:1])
    for s in range(n + 1):
        q = plan()
        decoded = []
        real = shard.decode_row
        monkeypatch.setattr(shard, "decode_row", lambda row: decoded.append(row["frame_id"]) or real(row))
        rest = list(q.stream(rng(), skip=s))
        monkeypatch.undo()
        assert [g["frame_ids"] for g in rest] == [g["frame_ids"] for g in full[s:]]
        assert all(np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(a["depth_in"], b["depth_in"])
                   for a, b in zip(rest, full[s:]))
        shards = {g["tree_id"] for g in full[s:]}
        assert q.decoded == len(shards)  # a shard whose groups were all consumed is never decoded
        assert {fid.split(".")[0] for fid in decoded} == shards
    assert q.decoded == 0 and not decoded


def _refined_half_nan(rgb, d):
    """A 'refiner' that gives 2 m, NaN on the left half of every view."""
    p = torch.full(d.shape[:2] + d.shape[3:], 2.0)
    p[..., : p.shape[-1] // 2] = float("nan")
    return p


def _expected(ref, inputs, score_at):
    """RMSE per view and pooled, invalid pixels, pixels: the half-NaN refiner scored by hand."""
    import cv2

    from orchardgen import dataset
    from orchardgen.depth.metrics import FLOOR_M
    from orchardgen.vocab import MASKS

    ds = dataset.open(ref)
    per, sq, n, bad = [], 0.0, 0, 0
    for f in ds.frames(split="val", camera_set="box_stereo"):
        gt = f["depth"].astype(np.float64)
        tree = np.isin(f["labels"], MASKS["tree"])
        p = np.full((56, 80), 2.0)
        p[:, :40] = np.nan
        if score_at == "working":
            gt = cv2.resize(f["depth"], (80, 56), interpolation=cv2.INTER_NEAREST).astype(np.float64)
            tree = cv2.resize(f["labels"], (80, 56), interpolation=cv2.INTER_NEAREST)
            tree = np.isin(tree, MASKS["tree"])
        else:
            p = cv2.resize(p, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
        m = tree & (gt > 0)
        bad += int(np.count_nonzero(m & np.isnan(p)))
        e = (np.where(np.isnan(p), FLOOR_M, p) - gt)[m]
        sq, n = sq + e @ e, n + e.size
        per.append(np.sqrt(e @ e / e.size))
    return float(np.mean(per)), float(np.sqrt(sq / n)), bad, n, len(per)


@pytest.mark.parametrize("score_at", ["working", "full"])
def test_validation_scores_invalid_refined_depth_at_the_floor(ref, inputs, score_at):
    from orchardgen.refine.config import RefineConfig
    from orchardgen.refine.train import validate

    class HalfNaN(torch.nn.Module):
        def forward(self, rgb, d):
            return _refined_half_nan(rgb, d)

    cfg = RefineConfig(pred=inputs, width=80, height=56, score_at=score_at)
    v = validate(HalfNaN(), ref, cfg)
    per, pooled, bad, n, frames = _expected(ref, inputs, score_at)
    assert bad > 0 and v["invalid_pixels"] == bad and v["val_pixels"] == n and v["val_frames"] == frames == 2
    assert v["invalid_fraction"] == pytest.approx(bad / n)
    assert v["val_rmse_pooled"] == pytest.approx(pooled, rel=1e-9)
    assert v["val_rmse_per_view"] == pytest.approx(per, rel=1e-9)
    assert v["score_at"] == score_at


def test_predict_reports_its_score_and_full_resolution_matches_eval(ref, setup, cli_module, tmp_path):
    _, base = setup
    hist = read_epochs(base)
    last = hist[-1]
    try:
        res = cli_module("refine", "predict", ref, "--run", base, "--name", "refine_resume_out", "--split",
                         "val")
        assert res.exit_code == 0, res.output
        doc = json.loads((ref / "predictions" / "refine_resume_out" / "predictions.json").read_text())
        work = doc["refine_score"]["val"]
        assert work["score_at"] == "working" and "working size" in res.output and "per view" in res.output
        # The last epoch's validation, from the last weights; best/ is the best epoch's.
        best = next(h for h in hist if h["epoch"] == last["best_epoch"])
        assert work["rmse_per_view"] == pytest.approx(best["val_rmse_per_view"], rel=1e-6)
        assert work["rmse_pooled"] == pytest.approx(best["val_rmse_pooled"], rel=1e-6)
        res = cli_module("refine", "predict", ref, "--run", base, "--name", "refine_resume_out", "--split",
                         "val", "--score-at", "full")
        assert res.exit_code == 0, res.output
        full = json.loads((ref / "predictions" / "refine_resume_out" / "predictions.json")
                          .read_text())["refine_score"]["val"]
        assert full["score_at"] == "full" and full["pixels"] > work["pixels"]
        res = cli_module("predictions", "eval", ref, "--pred", "refine_resume_out", "--mask", "tree", "--no-plots", "--out",
                         tmp_path / "e.json")
        assert res.exit_code == 0, res.output
        e = json.loads((tmp_path / "e.json").read_text())
        assert e["pixels"] == full["pixels"] and e["invalid_pixels"] == full["invalid_pixels"]
        assert e["per_image"]["rmse"] == pytest.approx(full["rmse_per_view"], rel=1e-9)
        assert e["pooled"]["rmse"] == pytest.approx(full["rmse_pooled"], rel=1e-9)
    finally:
        shutil.rmtree(ref / "predictions" / "refine_resume_out", ignore_errors=True)


def test_calib_provenance_is_checked(ref, setup, cli_module, tmp_path):
    from orchardgen.depth import provenance
    from orchardgen.depth.predictions import PredictionSet

    cfg, _ = setup
    prov = provenance.record(ref, PredictionSet(ref, PRED), mask="tree", space="depth")
    from tests.helpers import calibration_json

    calib = calibration_json(alpha=1.0, beta=0.0, pred=PRED, mask="tree")
    good, other = tmp_path / "good.json", tmp_path / "other.json"
    good.write_text(json.dumps({**calib, "provenance": prov}))
    other.write_text(json.dumps({**calib, "provenance": {**prov, "pred": {**prov["pred"], "name": "another_set"}}}))
    args = ("refine", "train", ref, "--pred", PRED, "--config", cfg, "--max-steps", "1")
    res = cli_module(*args, "--out", tmp_path / "a", "--calib", other)
    assert res.exit_code == 2 and "made from prediction set 'another_set'" in res.output, res.output
    assert not (tmp_path / "a").exists()
    res = cli_module(*args, "--out", tmp_path / "b", "--calib", other, "--force")
    assert res.exit_code == 0, res.output
    res = cli_module(*args, "--out", tmp_path / "c", "--calib", good)
    assert res.exit_code == 0, res.output
    predict = ("refine", "predict", ref, "--run", tmp_path / "b", "--name", "refine_prov", "--split", "val")
    try:
        res = cli_module(*predict)
        assert res.exit_code == 2 and "made from prediction set 'another_set'" in res.output, res.output
        assert not (ref / "predictions" / "refine_prov").exists()
        res = cli_module(*predict, "--force")
        assert res.exit_code == 0, res.output
    finally:
        shutil.rmtree(ref / "predictions" / "refine_prov", ignore_errors=True)
