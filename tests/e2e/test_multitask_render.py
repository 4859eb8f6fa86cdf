"""Several tasks in one render process (``dataset build --tasks-per-process``, the worker's ``--serve``):
the shards are byte for byte those of one process per task, also after a SIGKILL during the second task
and a rerun; the process protocol's answers; option errors."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import DATA, ROOT, run_process

RECIPE = f"""# three tiny trees, one camera set: three tasks of two frames
schema = "orchardgen.dataset/1"
name = "multitask"
scene = "{DATA / 'small_scene.toml'}"
camera_sets = ["front"]
materials = ["bark_brown"]
samples = 2
seed = 3

[trees]
generate = [{{arch = "tiny", count = 3, seed = 5}}]

[split]
fractions = {{train = 0.67, val = 0.33}}
"""


def _shards(data: Path) -> list[tuple[str, int, str]]:
    return [(s["path"], s["rows"], s["sha256"]) for s in json.loads((data / "dataset.json").read_text())["shards"]]


def _sidecars(data: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((data / "sidecars").glob("*.json"))}


@pytest.fixture(scope="module")
def recipe(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("multitask") / "multitask.toml"
    p.write_text(RECIPE)
    return p


@pytest.fixture(scope="module")
def one_per_task(recipe) -> Path:
    """The reference: every task in a fresh render process."""
    out = recipe.parent / "one_per_task"
    res = run_process("dataset", "build", recipe, "--out", out, "--tasks-per-process", "1")
    assert res.returncode == 0, res.stderr
    assert all(sc["job_in_process"] == 1 for sc in _sidecars(out).values())
    return out


@pytest.mark.blender
def test_three_tasks_in_one_process_make_the_same_shards(recipe, one_per_task):
    out = recipe.parent / "one_process"
    res = run_process("dataset", "build", recipe, "--out", out, "--tasks-per-process", "3")
    assert res.returncode == 0, res.stderr
    assert "3 rendered" in res.stdout
    assert sorted(sc["job_in_process"] for sc in _sidecars(out).values()) == [1, 2, 3]  # one process for all
    assert _shards(out) == _shards(one_per_task)
    assert run_process("dataset", "validate", out).returncode == 0


def _build_and_kill(recipe: Path, out: Path, predicate, timeout=180):
    """Start a build with three tasks per process in its own process group and SIGKILL the group (the build
    and its render process, as a dying job would) once ``predicate()`` holds."""
    proc = subprocess.Popen([sys.executable, "-m", "orchardgen.cli", "dataset", "build", str(recipe), "--out",
                             str(out), "--tasks-per-process", "3"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.time()
    try:
        while not predicate():
            assert proc.poll() is None, "build finished before it could be killed"
            assert time.time() - t0 < timeout
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.mark.blender
def test_sigkill_during_the_second_task_then_rerun_gives_the_same_shards(recipe, one_per_task, tmp_path):
    out = tmp_path / "data"

    def second_task_started():
        done = list((out / "sidecars").glob("*.json")) if (out / "sidecars").exists() else []
        frames = list((out / ".work").glob("*/*.json")) if (out / ".work").exists() else []
        return len(done) == 1 and any(not p.name.startswith(".") for p in frames)

    _build_and_kill(recipe, out, second_task_started)
    assert not (out / "dataset.json").exists()
    assert len(_sidecars(out)) == 1  # the first task is kept, the second is not finished
    res = run_process("dataset", "build", recipe, "--out", out, "--tasks-per-process", "3")
    assert res.returncode == 0, res.stderr
    assert "1 already done, 2 rendered" in res.stdout
    assert _shards(out) == _shards(one_per_task)
    assert run_process("dataset", "validate", out).returncode == 0
    assert not list(out.rglob("*.tmp"))
    assert not (out / ".work").exists() or not any((out / ".work").iterdir())


@pytest.mark.blender
def test_a_bad_or_failed_job_is_answered_and_the_next_one_renders(tmp_path):
    """In --serve mode a job with bad input is answered (InputError, same process), a job that fails is
    answered (RenderFailed, the process replaced), and the next job renders."""
    from dataclasses import replace

    from orchardgen.errors import InputError
    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as scene_recipes
    from orchardgen.scene.objects import TreeObject
    from orchardgen.scene.run import RenderFailed, RenderProcess
    from orchardgen.trees import model
    from tests.helpers import TINY

    rec = scene_recipes.load(DATA / "small_scene.toml")
    job = jobs.build(rec, model.load(TINY), TINY, rec.camera_sets["front"], out_dir=tmp_path / "f", seed=0,
                     samples=1, gt_only=True)
    job = job.updated(frames=job.frames[:1])
    no_tree = job.updated(out_dir=str(tmp_path / "g"), objects=tuple(
        replace(o, tree=str(tmp_path / "missing.json")) if isinstance(o, TreeObject) else o for o in job.objects))
    (tmp_path / "a_file").write_text("x")
    blocked = job.updated(out_dir=str(tmp_path / "a_file" / "out"))  # cannot be made: not input, a failure
    with RenderProcess() as rp:
        first = rp.run(job, tmp_path / "1.json")
        assert first["started"] and len(first["frames"]) == 1 and first["scene"]["job_in_process"] == 1
        with pytest.raises(InputError, match="missing.json"):
            rp.run(no_tree, tmp_path / "2.json")
        second = rp.run(job.updated(out_dir=str(tmp_path / "h")), tmp_path / "3.json")
        assert not second["started"] and second["scene"]["job_in_process"] == 3
        with pytest.raises(RenderFailed, match="failed"):
            rp.run(blocked, tmp_path / "4.json")
        third = rp.run(job.updated(out_dir=str(tmp_path / "i")), tmp_path / "5.json")
        assert third["started"] and third["scene"]["job_in_process"] == 1 and rp.processes_started == 2
    assert rp.proc is None
    # job files are removed once answered, as run_job does, but a failed job's is kept to look at
    assert sorted(p.name for p in tmp_path.glob("[1-5].json")) == ["4.json"]
    import numpy as np

    from orchardgen import frames

    fid = job.frames[0].frame_id
    a, b = frames.read(tmp_path / "f", fid), frames.read(tmp_path / "i", fid)
    assert np.array_equal(a["depth"], b["depth"]) and np.array_equal(a["labels"], b["labels"])
    assert np.array_equal(a["rgb"], b["rgb"])


def test_bad_tasks_per_process_is_one_line_and_writes_nothing(tmp_path, recipe):
    for bad in ("0", "two", "-3", "1.5"):
        res = run_process("dataset", "build", recipe, "--out", tmp_path / "d", "--tasks-per-process", bad)
        assert res.returncode == 2 and "--tasks-per-process: must be" in res.stderr, res.stderr
        assert not (tmp_path / "d").exists()


