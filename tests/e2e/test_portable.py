"""Portable datasets: no machine path is written under DATA; a dataset copied elsewhere (and its recipe
copied anywhere) validates, reads and resumes without re-rendering."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from orchardgen import dataset
from tests.helpers import ROOT, run_process
from tests.helpers.recipes import _copy_recipe


def _texts(root: Path):
    """(file, text) for every file under root; for Parquet the file metadata and every string column."""
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        if p.suffix == ".parquet":
            pf = pq.ParquetFile(p)
            kv = pf.schema_arrow.metadata or {}
            parts = [k.decode(errors="replace") + v.decode(errors="replace") for k, v in kv.items()]
            table = pf.read()
            for name in table.column_names:
                if str(table.schema.field(name).type) in ("string", "large_string"):
                    parts += [v for v in table.column(name).to_pylist() if v]
            yield p, "\n".join(parts)
        else:
            yield p, p.read_bytes().decode(errors="replace")


@pytest.mark.blender
def test_no_machine_path_is_written(ref):
    needles = {str(ref.parent), str(ROOT)}
    found = [(str(p.relative_to(ref)), n) for p, text in _texts(ref) for n in needles if n in text]
    assert not found, found
    plan = json.loads((ref / "plan.json").read_text())
    assert plan["scene"]["path"] == "small_scene.toml"
    assert all(t["tree_file"] == f"trees/{t['tree_id']}.json" for t in plan["tasks"])
    man = json.loads((ref / "dataset.json").read_text())
    assert all(not Path(s["path"]).is_absolute() for s in man["shards"])
    meta = next(dataset.open(ref).frames())["meta"]
    assert meta["recipe"]["path"] == "small_scene.toml" and len(meta["recipe"]["sha256"]) == 64


@pytest.mark.blender
def test_copied_dataset_validates_reads_and_resumes(ref, tmp_path):
    moved = tmp_path / "elsewhere" / "data"
    shutil.copytree(ref, moved)
    recipe = _copy_recipe(tmp_path / "recipes")
    stamps = {p.relative_to(moved): p.stat().st_mtime_ns for p in moved.rglob("*.parquet")}
    plan_text = (moved / "plan.json").read_text()

    res = run_process("dataset", "validate", moved)
    assert res.returncode == 0 and "valid" in res.stdout, res.stdout + res.stderr

    a = {f["frame_id"]: f for f in dataset.open(ref).frames()}
    b = {f["frame_id"]: f for f in dataset.open(moved).frames()}
    assert sorted(a) == sorted(b) and len(b) == 12
    for fid, f in b.items():
        assert np.array_equal(f["depth"], a[fid]["depth"]) and np.array_equal(f["rgb"], a[fid]["rgb"])

    # The copied recipe by a relative path from another working directory: every task is done.
    res = run_process("dataset", "build", Path("a") / "b" / recipe.name, "--out", moved, cwd=tmp_path / "recipes")
    assert res.returncode == 0, res.stderr
    assert "6 already done, 0 rendered, 0 failed" in res.stdout
    assert {p.relative_to(moved): p.stat().st_mtime_ns for p in moved.rglob("*.parquet")} == stamps
    assert (moved / "plan.json").read_text() == plan_text


@pytest.mark.blender
def test_copied_dataset_renders_a_missing_task_from_the_copied_recipe(ref, tmp_path):
    moved = tmp_path / "data"
    shutil.copytree(ref, moved)
    recipe = _copy_recipe(tmp_path / "recipes")
    task = json.loads((moved / "plan.json").read_text())["tasks"][0]
    (moved / "sidecars" / f"{task['task_id']}.json").unlink()
    (moved / "dataset.json").unlink()
    res = run_process("dataset", "build", recipe, "--out", moved)
    assert res.returncode == 0, res.stderr
    assert "5 already done, 1 rendered, 0 failed" in res.stdout
    res = run_process("dataset", "validate", moved)
    assert res.returncode == 0, res.stdout + res.stderr
    found = [str(p.relative_to(moved)) for p, text in _texts(moved)
             if str(tmp_path) in text or str(ROOT) in text or str(ref.parent) in text]
    assert not found, found
