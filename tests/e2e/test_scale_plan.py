"""Planning and finishing at scale (issue 20, "Scale"): the plans of the small recipes are byte-identical to
those of the code before the speed-ups (hashes stored here, computed then), planning in worker processes
gives the plan (and the first error) of planning in-process, and status/finalize over fabricated sidecars
and shards (bench/scale_plan.py) say what they said before, quickly. The full-size figures are
bench/scale_plan.py's."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
import time
from pathlib import Path

import pytest

from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from orchardgen.errors import InputError
from tests.helpers import ROOT
from tests.helpers.recipes import EXPECTED, _hashes


def test_parallel_planning_gives_the_same_plan(monkeypatch):
    """Trees and camera checks in worker processes (thresholds lowered): the same plan, byte for byte."""
    serial = _hashes("datasets/default.toml")
    monkeypatch.setattr(plans, "PARALLEL_TREES", 1)
    monkeypatch.setattr(plans, "PARALLEL_TASKS", 1)
    monkeypatch.setattr(plans, "workers", lambda limit=8: 2)
    assert _hashes("datasets/default.toml") == serial == EXPECTED["datasets/default.toml"]


def test_parallel_planning_raises_the_first_error(tmp_path, monkeypatch):
    """A damaged tree file and a duplicated tree id: planning in workers names the same (first) problem."""
    src = ROOT / "trees"
    trees = tmp_path / "trees"
    trees.mkdir()
    for p in sorted(src.glob("[eu]*_s7_*.json")):
        shutil.copy(p, trees / p.name)
    shutil.copy(trees / "envy_s7_000.json", trees / "envy_s7_000_copy.json")  # the same tree id twice
    (trees / "zz_bad.json").write_text("{not json")
    rec = drecipes.load(ROOT / "datasets/default.toml", trees_dir=trees)

    def first_error():
        with pytest.raises(InputError) as exc:
            plans.resolve(rec)
        return str(exc.value)

    serial = first_error()
    assert "comes twice" in serial
    monkeypatch.setattr(plans, "PARALLEL_TREES", 1)
    monkeypatch.setattr(plans, "PARALLEL_TASKS", 1)
    monkeypatch.setattr(plans, "workers", lambda limit=8: 2)
    assert first_error() == serial


# ------------------------------------------------------------------------------- status and finalize

def _bench():
    spec = importlib.util.spec_from_file_location("scale_plan_bench", ROOT / "bench" / "scale_plan.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its forked workers are handed its functions by name
    spec.loader.exec_module(mod)
    return mod


def _copy_ref(ref, tmp_path) -> Path:
    out = tmp_path / "data"
    shutil.copytree(ref, out)
    return out


@pytest.mark.blender  # the session's reference dataset is rendered
def test_status_and_finalize_unchanged_on_the_session_dataset(ref, tmp_path):
    from orchardgen.dataset import build, manifest, validate

    data = _copy_ref(ref, tmp_path)
    plan = plans.load_plan(data)
    ids = [t["task_id"] for t in plan["tasks"]]
    want = {"done": ids, "failed": [], "missing": [], "tasks": len(ids), "errors": {}}
    assert build.status(data) == want and build.status(data, full=True) == want
    # The build checked and stamped every shard as it was written.
    assert sorted(p.stem for p in (data / ".validated").iterdir()) == sorted(ids)
    written = (data / "dataset.json").read_text()
    (data / "dataset.json").unlink()
    doc = manifest.finalize(data)  # through the stamps
    assert (data / "dataset.json").read_text() == written
    assert doc == json.loads(written)
    assert validate.validate(data) == [] and validate.validate(data, use_stamps=True) == []

    # A stamped shard damaged in place (same size): status (sizes) still counts it done, --full does not;
    # finalize does not trust its stamp and reports what validate reports, reading every row.
    t = plan["tasks"][1]
    from orchardgen.dataset import shard as shards

    sp = shards.shard_path(data, t)
    b = bytearray(sp.read_bytes())
    b[len(b) // 3] ^= 0xFF
    sp.write_bytes(bytes(b))
    assert build.status(data)["done"] == ids
    full = build.status(data, full=True)
    assert full["missing"] == [t["task_id"]] and full["done"] == ids[:1] + ids[2:]
    (data / "dataset.json").unlink()
    with pytest.raises(manifest.InvalidDataset) as exc:
        manifest.finalize(data)
    assert not (data / "dataset.json").exists()
    (data / "dataset.json").write_text(written)  # the same manifest (sidecars unchanged), for validate to read
    assert exc.value.problems == validate.validate(data) != []
    assert any("sha256 differs from its sidecar" in p for p in exc.value.problems)
    # A sidecar gone: the task is missing.
    shards.sidecar_path(data, plan["tasks"][2]).unlink()
    assert build.status(data)["missing"] == [plan["tasks"][2]["task_id"]]


@pytest.mark.slow
@pytest.mark.blender  # the template rows come from the session's reference dataset
def test_status_and_finalize_over_500_fabricated_tasks(ref, tmp_path, monkeypatch):
    """500 tasks (125 tiny trees x 2 barks x 2 one-frame sets), each finished with a real shard and sidecar
    made from a rendered task's rows under the task's own ids (bench/scale_plan.py): status, finalize (rows
    read, in workers) and finalize through the stamps agree with each other and with validate, quickly."""
    from orchardgen.dataset import build, manifest, validate

    bench = _bench()
    trees = bench.write_trees(tmp_path / "trees", 125, arch="tiny", seed=1)
    sets = [("one", False), ("two", True)]
    scene = bench.per_position_scene(tmp_path / "scene.toml", sets=sets, heights=[1.2], stereo=False)
    recipe = bench.per_position_recipe(tmp_path / "mid.toml", scene, sets=sets, materials=["bark_brown", "willow_bark"])
    data = tmp_path / "mid"
    build.prepare(recipe, data, trees_dir=trees)
    plan = plans.load_plan(data)
    assert plan["totals"]["tasks"] == 500 and plan["totals"]["frames"] == 500
    assert bench.fabricate(data, check=False, source=ref) == 500
    t0 = time.perf_counter()
    st = build.status(data)
    t_status = time.perf_counter() - t0
    assert len(st["done"]) == 500 and not st["missing"] and not st["failed"]
    monkeypatch.setattr(validate, "PARALLEL_SHARDS", 64)
    t0 = time.perf_counter()
    doc = manifest.finalize(data)  # no stamps yet: every row read and checked, then stamped
    t_cold = time.perf_counter() - t0
    assert doc["totals"]["shards"] == 500 and doc["totals"]["frames"] == 500
    assert len(list((data / ".validated").iterdir())) == 500
    text = (data / "dataset.json").read_text()
    (data / "dataset.json").unlink()
    t0 = time.perf_counter()
    manifest.finalize(data)
    t_warm = time.perf_counter() - t0
    assert (data / "dataset.json").read_text() == text
    assert validate.validate(data) == []
    # Generous bounds (a shared machine): the full-size figures are the bench's.
    assert t_status < 10 and t_warm < 10 and t_cold < 60, (t_status, t_cold, t_warm)
    # A failure record on a task whose sidecar is gone: status names it failed, with its cause.
    t = plan["tasks"][7]
    from orchardgen.dataset import shard as shards

    shards.sidecar_path(data, t).unlink()
    build.record_failure(data, t, RuntimeError("boom"))
    st = build.status(data)
    assert st["failed"] == [t["task_id"]] and st["errors"] == {t["task_id"]: "RuntimeError: boom"}


