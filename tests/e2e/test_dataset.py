"""Datasets: build, resume after SIGKILL, array tasks, validation, readers."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from orchardgen import dataset
from tests.helpers import DATA, ROOT, run_process

pytestmark = pytest.mark.blender
RECIPE = DATA / "tiny_dataset.toml"


def build(out, *extra, check=True):
    res = run_process("dataset", "build", RECIPE, "--out", out, *extra)
    if check:
        assert res.returncode == 0, res.stderr
    return res




def _frames(data):
    ds = dataset.open(data)
    return {f["frame_id"]: f for f in ds.frames()}


def _shard_table(data):
    return [(s["path"], s["rows"], s["sha256"]) for s in json.loads((Path(data) / "dataset.json").read_text())["shards"]]


def test_layout_manifest_and_validate(ref):
    man = json.loads((ref / "dataset.json").read_text())
    assert man["totals"]["frames"] == 12 and man["totals"]["shards"] == 6
    assert sorted(man["splits"]) == ["train", "val"]
    assert sum(len(v) for v in man["splits"].values()) == 3
    # every Parquet file of the dataset is a shard (the shared dataset also holds other tests' prediction sets)
    parquet = sorted(p.relative_to(ref) for p in ref.rglob("*.parquet") if p.relative_to(ref).parts[0] != "predictions")
    assert all(p.parts[0] == "shards" for p in parquet) and len(parquet) == 6
    for s in man["shards"]:
        assert s["path"] == f"shards/{s['split']}/{s['tree_id']}/{s['task_id']}.parquet"
        sc = json.loads((ref / "sidecars" / f"{s['task_id']}.json").read_text())
        assert sc["sha256"] == s["sha256"] and sc["rows"] == s["rows"]
        for key in ("config_hash", "seed", "versions", "device"):
            assert key in sc
    assert sorted(p.name for p in (ref / "trees").iterdir()) == [f"tiny_s5_00{i}.json" for i in range(3)]
    res = run_process("dataset", "validate", ref)
    assert res.returncode == 0 and "valid" in res.stdout
    res = run_process("dataset", "info", ref)
    assert res.returncode == 0 and "by camera set" in res.stdout and "box_stereo" in res.stdout


def test_rerun_skips_everything_and_keeps_the_manifest(ref):
    before = (ref / "dataset.json").read_text()
    (ref / "dataset.json").unlink()
    res = build(ref)
    assert "6 already done, 0 rendered" in res.stdout
    assert (ref / "dataset.json").read_text() == before


def test_status(ref):
    res = run_process("dataset", "status", ref)
    assert res.returncode == 0 and "6 done, 0 failed, 0 missing" in res.stdout


def test_shard_columns_and_plain_readers(ref):
    path = next((ref / "shards").rglob("*box_stereo.parquet"))  # not another test's prediction set
    t = pq.read_table(path)
    for col in ("frame_id", "tree_id", "split", "material", "camera_set", "shot", "view", "group_id", "width",
                "height", "rgb_png", "depth", "labels_png", "K", "cam2world", "tree_to_world", "box_present",
                "box_to_world", "seed"):
        assert col in t.column_names
    md = json.loads(pq.ParquetFile(path).schema_arrow.metadata[b"orchardgen"])
    assert md["conventions"]["depth"].startswith("planar") and md["label_ids"]["spur"] == 3
    assert md["box_size_m"] == [0.07, 0.07, 0.15]
    import pandas as pd

    df = pd.read_parquet(path)
    assert len(df) == 2 and set(df["view"]) == {"l", "r"}
    import datasets

    hf = datasets.load_dataset("parquet", data_files=[str(p) for p in sorted((ref / "shards").rglob("*.parquet"))],
                               split="train", cache_dir=str(ref.parent / "hf-cache"))
    assert len(hf) == 12
    row = hf[0]
    depth = np.frombuffer(row["depth"], dtype="<f4").reshape(row["height"], row["width"])
    assert depth.shape == (120, 160) and np.all(np.isfinite(depth))


def test_open_filter_get_groups(ref):
    ds = dataset.open(ref)
    assert len(ds) == 12
    val_tree = ds.splits["val"][0]
    val = list(ds.frames(split="val"))
    assert len(val) == 4 and {f["tree_id"] for f in val} == {val_tree}
    f = ds.get(val[1]["frame_id"])
    assert np.array_equal(f["depth"], val[1]["depth"]) and f["K"].shape == (3, 3)
    assert f["rgb"].shape == (120, 160, 3) and f["labels"].dtype == np.uint8
    groups = list(ds.groups(camera_set="box_stereo"))
    assert len(groups) == 3 and all([g["view"] for g in grp] == ["l", "r"] for grp in groups for g in [grp[0]])
    assert all(len(grp) == 2 and grp[0]["group_id"] == grp[1]["group_id"] for grp in groups)
    assert all(f["box_present"] and (f["labels"] == 4).any() for grp in groups for f in grp)
    with pytest.raises(KeyError):
        ds.get("nope")


def _kill_when(out, predicate, timeout=120):
    proc = subprocess.Popen([sys.executable, "-m", "orchardgen.cli", "dataset", "build", str(RECIPE), "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.time()
    try:
        while not predicate():
            assert proc.poll() is None, "build finished before it could be killed"
            assert time.time() - t0 < timeout
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the build and its Blender worker, as a dying job would
        proc.wait()


@pytest.mark.slow
def test_sigkill_mid_task_then_rerun_completes_identically(ref, tmp_path):
    out = tmp_path / "data"
    # Kill once a shard is done and the next task has rendered a frame but not finished.
    def mid_task():
        done = list((out / "sidecars").glob("*.json")) if (out / "sidecars").exists() else []
        work = list((out / ".work").glob("*/*.json")) if (out / ".work").exists() else []
        return len(done) >= 1 and any(not p.name.startswith(".") for p in work)

    _kill_when(out, mid_task)
    assert not (out / "dataset.json").exists()
    st = run_process("dataset", "status", out)
    assert "missing" in st.stdout
    build(out)
    assert run_process("dataset", "validate", out).returncode == 0
    a, b = _frames(ref), _frames(out)
    assert sorted(a) == sorted(b)
    for fid in a:
        assert np.array_equal(a[fid]["depth"], b[fid]["depth"]), fid
        assert np.array_equal(a[fid]["labels"], b[fid]["labels"]), fid
    assert not list(out.rglob("*.tmp"))


@pytest.mark.slow
def test_three_array_tasks_make_the_same_dataset(ref, tmp_path):
    out = tmp_path / "data"
    for i in range(3):
        res = build(out, "--task-index", str(i), "--num-tasks", "3")
        assert "2 tasks" in res.stdout
    assert (out / "dataset.json").exists()
    assert _shard_table(out) == _shard_table(ref)


def test_task_index_from_slurm_env(tmp_path):
    out = tmp_path / "data"
    res = run_process("dataset", "build", RECIPE, "--out", out, "--num-tasks", "6", env={"SLURM_ARRAY_TASK_ID": "4"})
    assert res.returncode == 0, res.stderr
    plan = json.loads((out / "plan.json").read_text())
    assert [p.name for p in (out / "sidecars").iterdir()] == [plan["tasks"][4]["task_id"] + ".json"]
    assert not (out / "dataset.json").exists()


def _copy(ref, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(ref, out)
    return out


def test_flipped_byte_fails_validation_naming_the_shard(ref, tmp_path):
    out = _copy(ref, tmp_path)
    shard = sorted((out / "shards").rglob("*.parquet"))[0]  # a shard, not a prediction set's file
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x40
    shard.write_bytes(bytes(data))
    res = run_process("dataset", "validate", out)
    assert res.returncode == 1
    assert str(shard.relative_to(out)) in res.stdout


def test_tree_in_two_splits_fails_validation(ref, tmp_path):
    out = _copy(ref, tmp_path)
    man = json.loads((out / "dataset.json").read_text())
    tree = man["splits"]["train"][0]
    man["splits"]["val"].append(tree)
    (out / "dataset.json").write_text(json.dumps(man))
    res = run_process("dataset", "validate", out)
    assert res.returncode == 1 and f"tree {tree} is in more than one split" in res.stdout


@pytest.mark.parametrize("edit,fragment", [
    (lambda s: s.replace('materials = ["bark_brown"]', 'materials = ["oak"]'), "materials[0]: must be one of"),
    (lambda s: s.replace('camera_sets = ["front", "box_stereo"]', 'camera_sets = ["front", "nope"]'),
     "camera_sets[1]: "),
    (lambda s: s.replace("val = 0.33", "val = 0.5"), "split.fractions: must add up to 1"),
    (lambda s: s.replace("samples = 2", "samples = 0"), "samples: must be an integer >= 1"),
    (lambda s: s.replace("count = 3", "count = \"3\""), "trees.generate[0].count: must be an integer"),
    (lambda s: "resolutoin = [10, 10]\n" + s, "resolutoin: unknown key"),
])
def test_bad_recipe_is_one_line_and_writes_nothing(tmp_path, edit, fragment):
    bad = DATA / f"bad_{os.getpid()}.toml"  # beside small_scene.toml, which it names relatively
    bad.write_text(edit(RECIPE.read_text()))
    try:
        out = tmp_path / "data"
        for cmd in ("plan", "build"):
            res = run_process("dataset", cmd, bad, "--out", out)
            assert res.returncode == 2, res.stderr
            assert res.stderr.count("\n") == 1 and fragment in res.stderr and str(bad) in res.stderr
            assert not out.exists()
    finally:
        bad.unlink()


def test_plan_refuses_a_different_recipe_in_the_same_directory(ref, tmp_path):
    other = DATA / f"other_{os.getpid()}.toml"
    other.write_text(RECIPE.read_text().replace("seed = 3", "seed = 4"))
    try:
        res = run_process("dataset", "build", other, "--out", ref)
        assert res.returncode == 2 and "holds a plan made from a different recipe" in res.stderr
    finally:
        other.unlink()


def test_export_and_preview(ref, tmp_path):
    from orchardgen import frames

    import cv2

    res = run_process("dataset", "export", ref, "--out", tmp_path / "exp", "--split", "val")
    assert res.returncode == 0 and "exported 4 frames" in res.stdout
    index = json.loads((tmp_path / "exp" / "index.json").read_text())["frames"]
    assert len(index) == 4
    g = dataset.open(ref).get(index[0]["frame_id"])
    depth = cv2.imread(str(tmp_path / "exp" / index[0]["files"]["depth"]), cv2.IMREAD_UNCHANGED)
    rgb = frames.decode_png((tmp_path / "exp" / index[0]["files"]["rgb"]).read_bytes(), rgb=True)
    assert np.array_equal(depth, g["depth"]) and np.array_equal(rgb, g["rgb"])
    res = run_process("dataset", "preview", ref, "--out", tmp_path / "pv", "--per-shard", "1")
    assert res.returncode == 0
    page = (tmp_path / "pv" / "index.html").read_text()
    # 6 frames x 4 panels (RGB, depth, labels, parts) and the page's depth scale
    assert page.count("<img") == 25 and len(list((tmp_path / "pv").glob("*.png"))) == 25


@pytest.mark.slow
def test_submit_local_executor_and_sbatch(ref, tmp_path):
    out = tmp_path / "data"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--executor", "local", "--array-size", "2", "--wait")
    assert res.returncode == 0, res.stderr + res.stdout
    assert _shard_table(out) == _shard_table(ref)
    script = tmp_path / "job.sbatch"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--emit-sbatch", script, "--array-size", "4",
                      "--cpus", "8", "--time", "120", "--partition", "cpu")
    assert res.returncode == 0, res.stderr
    text = script.read_text()
    assert "#SBATCH --array=0-3" in text and "#SBATCH --cpus-per-task=8" in text and "--num-tasks 4" in text
    assert "#SBATCH --partition=cpu" in text and "#SBATCH --time=02:00:00" in text


def test_failed_task_is_recorded_skipped_and_retried(ref, tmp_path, monkeypatch):
    """A render that crashes is recorded in DATA/status/, the other tasks go on, a rerun skips it and
    --retry-failed renders it."""
    from orchardgen.dataset import build as builds
    from orchardgen.scene.run import RenderFailed

    out = tmp_path / "data"
    shutil.copytree(ref, out)
    plan = json.loads((out / "plan.json").read_text())
    victim = plan["tasks"][1]
    (out / "dataset.json").unlink()
    for p in (out / "sidecars" / f"{victim['task_id']}.json",):
        p.unlink()
    real = builds.run_job

    def crash(job, path, *a, **kw):
        if victim["task_id"] in str(path.parent):
            raise RenderFailed("render worker exited with status -11 (simulated crash)")
        return real(job, path, *a, **kw)

    monkeypatch.setattr(builds, "run_job", crash)
    r = builds.build(RECIPE, out)
    assert r["failed"] == 1 and r["skipped"] == 5 and not r["all_done"]
    rec = json.loads((out / "status" / f"{victim['task_id']}.failed.json").read_text())
    assert "simulated crash" in rec["error"]
    st = builds.status(out)
    assert st["failed"] == [victim["task_id"]] and not st["missing"]
    assert builds.build(RECIPE, out)["failed_before"] == 1  # not rerun by default
    monkeypatch.setattr(builds, "run_job", real)
    r = builds.build(RECIPE, out, retry_failed=True)
    assert r["ran"] == 1 and r["all_done"] and not (out / "status" / f"{victim['task_id']}.failed.json").exists()
    assert _shard_table(out) == _shard_table(ref)
