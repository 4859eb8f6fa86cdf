"""A dataset build cannot be silently wrong (issue 15, build part; the neighbour rule of issue 14):
resumed frames come from the same resolved task, bad cameras are refused before rendering, a dataset that
validate rejects is never finalized, a refused build changes nothing, what killed runs leave is cleaned,
failed tasks keep their cause and keep the exit status non-zero, a neighbour tree never crosses a split."""

import errno
import fcntl
import hashlib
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

from orchardgen import atomic, dataset, frames
from orchardgen.dataset import build as builds
from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from orchardgen.errors import InputError
from tests.helpers import ROOT, TINY, run_process
from tests.helpers.process import _one_line_error
from tests.helpers.recipes import RECIPE, _neighbour_case, _recipes


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_file()}


def _copy(ref, tmp_path, drop_task: int | None = None) -> tuple[Path, dict]:
    """A copy of the reference dataset; with ``drop_task`` that task's shard and sidecar and dataset.json
    are removed (a build renders that task again). Returns the copy and the plan."""
    out = tmp_path / "data"
    shutil.copytree(ref, out)
    plan = json.loads((out / "plan.json").read_text())
    if drop_task is not None:
        t = plan["tasks"][drop_task]
        (out / "sidecars" / f"{t['task_id']}.json").unlink()
        (out / "shards" / t["split"] / t["tree_id"] / f"{t['task_id']}.parquet").unlink()
        (out / "dataset.json").unlink()
    return out, plan


# --- resumed frames come from the same resolved task ----------------------------------------------------


@pytest.mark.blender
def test_interrupted_build_then_changed_scene_keeps_no_frame_of_the_old_scene(tmp_path):
    """SIGKILL a build once its first frame is in .work, move the cameras from 2.5 m to 1.5 m, delete
    plan.json as the error says, rebuild: every frame is of the new scene (before: the old frame was
    reused and the mixed dataset validated)."""
    recipe = _recipes(tmp_path / "r", lambda s: s.replace('["front", "box_stereo"]', '["front"]').replace("[trees]", "gt_only = true\n[trees]"),
                      lambda s: s.replace("distance = 2.0", "distance = 2.5"))
    out = tmp_path / "data"
    proc = subprocess.Popen([sys.executable, "-m", "orchardgen.cli", "dataset", "build", str(recipe), "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.time()
    try:
        while not [p for p in out.glob(".work/*/*.json") if not p.name.startswith(".")]:
            assert proc.poll() is None, "the build finished before it could be killed"
            assert time.time() - t0 < 120
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the build and its Blender worker, as a dying job would
        proc.wait()
    scene = recipe.parent / "small_scene.toml"
    scene.write_text(scene.read_text().replace("distance = 2.5", "distance = 1.5"))
    res = run_process("dataset", "build", recipe, "--out", out)
    _one_line_error(res, "holds a plan made from a different recipe", "delete")
    (out / "plan.json").unlink()
    res = run_process("dataset", "build", recipe, "--out", out)
    assert res.returncode == 0, res.stderr
    dist = {f["frame_id"]: float(np.hypot(*f["cam2world"][:2, 3])) for f in dataset.open(out).frames()}
    assert len(dist) == 6
    assert all(abs(d - 1.5) <= 0.31 for d in dist.values()), dist  # offsets up to 0.3 m
    assert not (out / ".work").exists() or not any((out / ".work").iterdir())
    assert run_process("dataset", "validate", out).returncode == 0


# --- bad cameras are refused before rendering -----------------------------------------------------------

BAD_SETS = {
    "position_is_target": ('[[camera_sets.bad.shots]]\ntype = "fixed"\npositions = [[0.0, -2.0, 1.0]]\n'
                           'targets = [[0.0, -2.0, 1.0]]\n', "position equals the target"),
    "position_1e300": ('[[camera_sets.bad.shots]]\ntype = "fixed"\npositions = [[1e300, -2.0, 1.0]]\n'
                       'targets = [[0.0, 0.0, 1.0]]\n', "no rigid pose"),
    "degenerate_fisheye": ('[camera_sets.bad.intrinsics]\nmodel = "fisheye_polynomial"\n'
                           'polynomial = [0.0, 0.0, 0.0, 0.0, 0.0]\n'
                           '[[camera_sets.bad.shots]]\ntype = "levels"\nheights = [1.0]\ndistance = 2.0\n',
                           "degenerate fisheye polynomial"),
    "shift_far_off_image": ('[camera_sets.bad.intrinsics]\nshift = [2.0, 0.0]\n'
                            '[[camera_sets.bad.shots]]\ntype = "levels"\nheights = [1.0]\ndistance = 2.0\n',
                            "principal point"),
}


@pytest.mark.parametrize("case", sorted(BAD_SETS))
def test_bad_camera_is_refused_before_rendering_naming_the_camera_set(tmp_path, case):
    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as scene_recipes
    from orchardgen.trees import model

    body, fragment = BAD_SETS[case]
    recipe = _recipes(tmp_path / "r", lambda s: s.replace('["front", "box_stereo"]', '["front", "bad"]'),
                      lambda s: s + "\n[camera_sets.bad]\n" + body)
    rec = scene_recipes.load(recipe.parent / "small_scene.toml")
    with pytest.raises(InputError) as e:
        jobs.build(rec, model.load(TINY), TINY, rec.camera_sets["bad"], out_dir=tmp_path / "o", seed=0, samples=1)
    msg = str(e.value)
    assert "\n" not in msg and "camera_sets.bad" in msg and fragment in msg and "small_scene.toml" in msg, msg
    assert not (tmp_path / "o").exists()
    if case in ("position_is_target", "degenerate_fisheye"):  # the same through the CLI: nothing written
        res = run_process("dataset", "build", recipe, "--out", tmp_path / "data")
        _one_line_error(res, "camera_sets.bad", fragment)
        assert not (tmp_path / "data").exists()


# --- never finalize what validate rejects ---------------------------------------------------------------


@pytest.mark.blender
def test_build_never_finalizes_a_dataset_that_validate_rejects(ref, tmp_path, monkeypatch, cli):
    out, plan = _copy(ref, tmp_path, drop_task=1)
    victim = plan["tasks"][1]
    real = builds.run_job

    def render_then_damage(job, path, *a, **kw):  # a frame with a label id no class has
        r = real(job, path, *a, **kw)
        fid = job.frames[0].frame_id
        labels = frames.decode_png(frames.paths(path.parent, fid)["labels"].read_bytes(), rgb=False)
        labels[0, 0] = 9
        atomic.write_bytes(frames.paths(path.parent, fid)["labels"], frames.encode_png(labels))
        return r

    monkeypatch.setattr(builds, "run_job", render_then_damage)
    res = cli("dataset", "build", RECIPE, "--out", out)
    assert res.exit_code == 1, res.output
    assert "INVALID" in res.stdout and "unknown label ids [9]" in res.stdout and victim["task_id"] in res.stdout
    assert "dataset.json not written" in res.stderr
    assert not (out / "dataset.json").exists()
    res = cli("dataset", "finalize", out)
    assert res.exit_code == 1 and "unknown label ids [9]" in res.stdout
    assert not (out / "dataset.json").exists()


# --- a refused build changes nothing; what killed runs leave is cleaned ---------------------------------


def test_refused_build_changes_nothing(ref, tmp_path, monkeypatch):
    out, _ = _copy(ref, tmp_path)
    before = _snapshot(out)
    more_trees = _recipes(tmp_path / "r", lambda s: s.replace("count = 3", "count = 4"))
    res = run_process("dataset", "build", more_trees, "--out", out)
    _one_line_error(res, "holds a plan made from a different recipe")
    assert _snapshot(out) == before  # before: trees/tiny_s5_003.json was written, then the build refused
    # A device Cycles does not report: refused before the plan is written.
    monkeypatch.setattr(builds, "list_devices", lambda env=None: {"CPU": ["cpu"]})
    with pytest.raises(InputError, match="--render-device optix: Cycles reports no OPTIX device"):
        builds.build(_recipes(tmp_path / "r2"), tmp_path / "fresh", device="optix")
    assert not (tmp_path / "fresh").exists()


@pytest.mark.blender
def test_sigkill_during_the_shard_write_leaves_nothing_a_rerun_does_not_clean(ref, tmp_path):
    out, plan = _copy(ref, tmp_path, drop_task=2)
    task = plan["tasks"][2]
    shard_dir = out / "shards" / task["split"] / task["tree_id"]
    # A build whose shard write stalls on its first row: the temp shard exists when it is killed.
    slow = ("import sys, time; from orchardgen.dataset import shard as s; real = s.frame_row;"
            "s.frame_row = lambda *a: (time.sleep(60), real(*a))[1];"
            "from orchardgen.cli import main; sys.argv = ['orchardgen'] + sys.argv[1:]; main()")
    proc = subprocess.Popen([sys.executable, "-c", slow, "dataset", "build", str(RECIPE), "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.time()
    try:
        while not list(shard_dir.glob(".*.tmp")):
            assert proc.poll() is None, "the build ended before its shard write"
            assert time.time() - t0 < 120
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert list(shard_dir.glob(".*.tmp"))
    res = run_process("dataset", "build", RECIPE, "--out", out)
    assert res.returncode == 0 and "5 already done, 1 rendered, 0 failed" in res.stdout, res.stderr
    assert not list(out.rglob("*.tmp"))
    res = run_process("dataset", "validate", out)
    assert res.returncode == 0, res.stdout  # before: "file under shards/ that the manifest does not list"


def test_leftover_work_folders_and_temp_files_are_removed_by_the_next_run(ref, tmp_path):
    out, plan = _copy(ref, tmp_path)
    done = plan["tasks"][0]
    for name in (done["task_id"], "tiny_s5_000.bark_brown.unplanned"):  # killed after its sidecar; another plan's
        (out / ".work" / name).mkdir(parents=True)
        (out / ".work" / name / f"{name}.0000.c.json").write_text("{}")
    stale = out / "sidecars" / f".{done['task_id']}.json.abc123.tmp"
    stale.write_text("{")
    held = plan["tasks"][3]  # a task another process holds: its temp file is left alone
    busy_tmp = out / "shards" / held["split"] / held["tree_id"] / f".{held['task_id']}.parquet.xyz789.tmp"
    busy_tmp.write_bytes(b"PAR1")
    (out / ".locks").mkdir(exist_ok=True)
    fd = os.open(out / ".locks" / f"{held['task_id']}.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        r = builds.build(RECIPE, out)
        assert busy_tmp.exists()
    finally:
        os.close(fd)
    assert r["all_done"] and r["skipped"] == 6
    assert not (out / ".work").exists() or not any((out / ".work").iterdir())
    assert not stale.exists()
    builds.build(RECIPE, out)
    assert not busy_tmp.exists()
    assert (out / "dataset.json").exists()


# --- failed tasks: exit status, causes, tasks running elsewhere -----------------------------------------


def _crash_on(monkeypatch, task_id, exc):
    real = builds.run_task

    def run_task(data, plan, t, *a, **kw):
        if t["task_id"] == task_id:
            raise exc
        return real(data, plan, t, *a, **kw)

    monkeypatch.setattr(builds, "run_task", run_task)


def test_rerun_exits_nonzero_while_a_failed_task_remains(ref, tmp_path, monkeypatch, cli):
    out, plan = _copy(ref, tmp_path, drop_task=1)
    victim = plan["tasks"][1]["task_id"]
    _crash_on(monkeypatch, victim, OSError(errno.ENOSPC, "No space left on device"))
    res = cli("dataset", "build", RECIPE, "--out", out)
    assert res.exit_code == 1 and "1 failed" in res.stdout
    assert f"{victim}: OSError: [Errno 28] No space left on device" in res.stderr
    rec = json.loads((out / "status" / f"{victim}.failed.json").read_text())
    assert rec["error"].startswith("OSError: [Errno 28] No space left on device")
    res = cli("dataset", "build", RECIPE, "--out", out)  # a requeued job: the failure is not rerun
    assert res.exit_code == 1, res.output  # before: 0, with no dataset.json
    assert "1 failed before" in res.stdout and "OSError: [Errno 28]" in res.stderr
    assert not (out / "dataset.json").exists()
    res = cli("dataset", "status", out)
    assert f"failed   {victim}: OSError: [Errno 28] No space left on device" in res.stdout


def test_failure_cause_survives_when_recording_it_fails(ref, tmp_path, monkeypatch):
    out, plan = _copy(ref, tmp_path, drop_task=4)
    victim = plan["tasks"][4]["task_id"]
    _crash_on(monkeypatch, victim, OSError(errno.ENOSPC, "No space left on device"))
    real_write = atomic.write_text

    def full_disk_for_status(path, text):
        if Path(path).parent.name == "status":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, text)

    monkeypatch.setattr(atomic, "write_text", full_disk_for_status)
    r = builds.build(RECIPE, out)  # before: the OSError of the record escaped, the task's cause was lost
    assert r["failed"] == 1 and not r["all_done"]
    assert r["errors"][victim].startswith("OSError: [Errno 28] No space left on device")
    assert not (out / "status" / f"{victim}.failed.json").exists()


def test_summary_counts_tasks_running_elsewhere(ref, tmp_path, cli):
    out, plan = _copy(ref, tmp_path, drop_task=0)
    held = plan["tasks"][0]["task_id"]
    (out / ".locks").mkdir(exist_ok=True)
    fd = os.open(out / ".locks" / f"{held}.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another array task is rendering it
        res = cli("dataset", "build", RECIPE, "--out", out)
    finally:
        os.close(fd)
    assert res.exit_code == 0, res.output
    assert "5 already done, 0 rendered, 0 failed, 1 running elsewhere (skipped)" in res.stdout
    assert not (out / "dataset.json").exists()


# --- neighbour trees never cross a split (issue 14) -----------------------------------------------------


@pytest.mark.parametrize("rename", [None, "renamed_copy"])
def test_neighbour_from_another_split_is_refused_at_plan_time(tmp_path, rename):
    recipe = _neighbour_case(tmp_path, 2, rename)  # tiny_s5_002 is the val tree
    with pytest.raises(InputError) as e:
        plans.make_plan(drecipes.load(recipe), tmp_path / "data")
    msg = str(e.value)
    assert "\n" not in msg and str(recipe) in msg and "neighbours.trees[0]" in msg and "neighbour.json" in msg
    assert "'tiny_s5_002'" in msg and "'val'" in msg and "'train'" in msg, msg
    if rename is None:
        res = run_process("dataset", "plan", recipe, "--out", tmp_path / "data", "--no-estimate")
        _one_line_error(res, "neighbours.trees[0]", "'val'", "'train'")
        assert not (tmp_path / "data").exists()


