"""Every command that writes survives SIGKILL at its write point (issue 33): after the kill and a successful
rerun, no temp file, staging folder or lock is left under the output, and the outputs equal an
uninterrupted run's. A real subprocess is killed while its temp file (or staging folder) exists."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import DATA, ROOT, calibration_json, run_process

pytestmark = pytest.mark.blender  # the reference dataset is rendered once per session

#: Runs the CLI with ``target`` (module:function) slowed by ``delay`` seconds per call after the first.
SLOW = """
import sys, time, importlib
mod, fn, delay = sys.argv[1], sys.argv[2], float(sys.argv[3])
m = importlib.import_module(mod)
*owner, fn = fn.split(".")
for name in owner:
    m = getattr(m, name)
real = getattr(m, fn)
calls = [0]
def slow(*a, **kw):
    calls[0] += 1
    if calls[0] > 1:
        time.sleep(delay)
    return real(*a, **kw)
setattr(m, fn, slow)
from orchardgen.cli import cli
cli(sys.argv[4:], prog_name="orchardgen")
"""


def _kill_when(args, target, ready, timeout=120):
    """Start the CLI with ``target`` slowed; SIGKILL it (its whole process group) once ``ready()`` is true."""
    mod, fn = target.split(":")
    proc = subprocess.Popen([sys.executable, "-c", SLOW, mod, fn, "30", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    t0 = time.monotonic()
    try:
        while not ready():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() - t0 < timeout, "never reached the write point"
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


def _leftovers(root: Path) -> list[str]:
    """Temp files, staging folders and prediction-set locks under ``root``."""
    out = []
    for p in root.rglob("*"):
        if p.name.endswith(".tmp") or p.name == ".staging~" or "~new~" in p.name or "~old~" in p.name:
            out.append(str(p.relative_to(root)))
    return sorted(out)


def _set(d: Path, name: str) -> tuple[dict, dict]:
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(d, name)
    arrays = {fid: a.copy() for t in ps._files for fid, a in ps.iter_task(t)}
    man = {k: v for k, v in ps.manifest.items() if k not in ("generation", "seconds_per_frame")}  # per run
    return arrays, man


def _same_set(a, b) -> None:
    assert set(a[0]) == set(b[0])
    for k in a[0]:
        assert np.array_equal(a[0][k], b[0][k], equal_nan=True), k
    assert a[1] == b[1]


@pytest.fixture
def pair(ref, tmp_path):
    """Two copies of the reference dataset: one for the uninterrupted run, one to kill."""
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(ref, a)
    shutil.copytree(ref, b)
    return a, b


def _staged_parquet(d: Path):
    return lambda: bool(list((d / "predictions" / ".staging~").glob("*~new~*/*")))


def test_kill_of_dataset_build_at_the_shard_write(ref, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(ref, out)
    plan = json.loads((out / "plan.json").read_text())
    want = {}
    for t in plan["tasks"][:2]:  # two tasks to redo: the kill lands in the second one's shard write
        p = out / "shards" / t["split"] / t["tree_id"] / f"{t['task_id']}.parquet"
        want[p] = p.read_bytes()
        p.unlink()
        (out / "sidecars" / f"{t['task_id']}.json").unlink()
    (out / "dataset.json").unlink()
    shard_dirs = {p.parent for p in want}
    _kill_when(["dataset", "build", DATA / "tiny_dataset.toml", "--out", out], "orchardgen.dataset.shard:frame_row",
               lambda: any(list(d.glob(".*.parquet.*.tmp")) for d in shard_dirs))
    assert _leftovers(out)
    res = run_process("dataset", "build", DATA / "tiny_dataset.toml", "--out", out)
    assert res.returncode == 0, res.stderr
    assert _leftovers(out) == []
    for p, b in want.items():
        assert p.read_bytes() == b  # the same shard as the uninterrupted build
    assert (out / "dataset.json").read_text() == (ref / "dataset.json").read_text()
    assert run_process("dataset", "validate", out).returncode == 0


@pytest.mark.slow
def test_kill_of_a_sensor_run_at_its_write(pair):
    a, b = pair
    cmd = ["predictions", "sensor", "{d}", "--sensor", "azure_kinect_nfov", "--name", "s"]
    args = lambda d: [x.format(d=d) for x in cmd]  # noqa: E731
    assert run_process(*args(a)).returncode == 0
    _kill_when(args(b), "orchardgen.sensors.tof:measure", _staged_parquet(b))
    assert _leftovers(b)
    res = run_process(*args(b))
    assert res.returncode == 0, res.stderr
    assert _leftovers(b) == [] and _leftovers(a) == []
    _same_set(_set(a, "s"), _set(b, "s"))


def test_kill_of_predict_at_its_write(pair):
    a, b = pair
    args = lambda d: ["predictions", "infer", d, "--predictor", "test-luma", "--name", "p"]  # noqa: E731
    assert run_process(*args(a)).returncode == 0
    _kill_when(args(b), "orchardgen.depth.predictor:LumaPredictor.predict", _staged_parquet(b))
    assert _leftovers(b)
    res = run_process(*args(b))
    assert res.returncode == 0, res.stderr
    assert _leftovers(b) == []
    _same_set(_set(a, "p"), _set(b, "p"))


def test_kill_of_calibrate_apply_at_its_write(pair, tmp_path):
    a, b = pair
    (tmp_path / "calib.json").write_text(json.dumps(calibration_json(pred="p")))
    for d in (a, b):
        assert run_process("predictions", "infer", d, "--predictor", "test-luma", "--name", "p").returncode == 0
    args = lambda d: ["predictions", "calibrate", d, "--calib", tmp_path / "calib.json", "--pred", "p",  # noqa: E731
                      "--name", "c"]
    assert run_process(*args(a)).returncode == 0
    _kill_when(args(b), "orchardgen.calib.data:calibrated_depth", _staged_parquet(b))
    assert _leftovers(b)
    res = run_process(*args(b))
    assert res.returncode == 0, res.stderr
    assert _leftovers(b) == []
    _same_set(_set(a, "c"), _set(b, "c"))
