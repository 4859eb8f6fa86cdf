"""Planning and finishing at scale (issue 20, "Scale"): the plans of the small recipes are byte-identical to
those of the code before the speed-ups (hashes stored here, computed then), planning in worker processes
gives the plan (and the first error) of planning in-process, and status/finalize over fabricated sidecars
and shards (bench/scale_plan.py) say what they said before, quickly. The full-size figures are
bench/scale_plan.py's."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from orchardgen.errors import InputError

ROOT = Path(__file__).resolve().parents[1]

#: recipe → (plan sha256, sha256 of plan.json's text, sha256 of the trees' canonical texts), made by the code
#: before the planning speed-ups (commit d62a62f). The tiny recipe's were made again when the generator's
#: lengths stopped going through the BLAS dot product (tests/test_procedural.py): the old values were those of
#: a machine whose BLAS fuses multiply-adds (plan 4d0a48c8…); these are every machine's.
EXPECTED = {
    "datasets/default.toml": ("aae5c2e28887de9402fb1400cb58c96eb321ee5dc47cae16105117e539da3209",
                              "7fca7e33e3eb05dc9d1e6d5b951e4f45526d1eff7e0b0d8995d3da6c183d0ab1",
                              "42ad815d84371e41d5bc62420daf9fc61c17e013f4dc4d408ef698bb48d7ff6e"),
    "datasets/fisheye.toml": ("937ff139cd260874ea5bd5115b9ef268ce0f588559a908a6577c4c4529d7b904",
                              "22860538b423a084c6aeb4b0616a6c9bb75a3b88b49a7da2eb66b900b05e93e8",
                              "42ad815d84371e41d5bc62420daf9fc61c17e013f4dc4d408ef698bb48d7ff6e"),
    "tests/data/tiny_dataset.toml": ("a5e8987d45db009a8e1b0d9b71674ae48fb15dc9532f3e03cea5589004cb9171",
                                     "5c3142fdf74257bab552be4fb6cea6e3e3bf62a4149bb287127370c0022c0357",
                                     "1eb314e85571931efd4d930c6b7b2b4166637b28c08bd517eb71466c0ac2289a"),
}


def _hashes(recipe_path) -> tuple[str, str, str]:
    doc, trees = plans.resolve(drecipes.load(ROOT / recipe_path))
    # scene_info's view names per shot came later (the study's view selections, issue 30): the rest of the
    # text is the text of before; the names agree with the view counts recorded before them
    for info in doc["scene_info"]["camera_sets"].values():
        assert [len(n) for n in info.pop("view_names")] == info["views"]
    text = json.dumps(doc, indent=1) + "\n"
    return (doc["sha256"], hashlib.sha256(text.encode()).hexdigest(),
            hashlib.sha256(json.dumps(trees, sort_keys=True).encode()).hexdigest())


@pytest.mark.parametrize("recipe_path", sorted(EXPECTED))
def test_plan_identical_to_before(recipe_path, monkeypatch):
    # Paths inside the plan are relative to the recipe: the same wherever the checkout is.
    assert _hashes(recipe_path) == EXPECTED[recipe_path]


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


def _is_rigid_before(m, tol=1e-6):
    """orchardgen.camera.is_rigid as it was (np.allclose, np.linalg.det)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        return False
    R = m[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
                and np.allclose(m[3], [0, 0, 0, 1], atol=tol))


def test_camera_helpers_give_what_they_gave():
    """The faster is_rigid and look_at (planning checks every camera) answer as before: poses, near-misses on
    every bound (Gram, det, last row), mirrors, huge and non-finite entries; look_at's cross products bit for bit."""
    from orchardgen import camera

    rng = np.random.default_rng(0)
    for n in range(6000):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m = np.eye(4)
        m[:3, :3] = q * np.sign(np.linalg.det(q))
        m[:3, 3] = rng.normal(size=3) * 10 ** rng.uniform(-3, 8)
        k = n % 8
        if k == 1:  # a perturbation near the bounds
            m[rng.integers(3), rng.integers(3)] += rng.choice([-1, 1]) * 10 ** rng.uniform(-7.5, -4.5)
        elif k == 2:
            m[3, rng.integers(4)] += rng.choice([-1, 1]) * 10 ** rng.uniform(-7, -4)
        elif k == 3:
            m[rng.integers(4), rng.integers(4)] = rng.choice([np.inf, -np.inf, np.nan])
        elif k == 4:
            m[:3, 0] *= -1  # a mirror
        elif k == 5:
            m[:3, :3] *= 1 + rng.choice([-1, 1]) * 10 ** rng.uniform(-7.5, -5)
        elif k == 6:
            m[:3, :3] *= 10 ** rng.uniform(-300, 300)
        with np.errstate(all="ignore"):  # the huge ones overflow in R.T @ R
            for tol in (1e-6, 1e-5):
                assert camera.is_rigid(m, tol) == _is_rigid_before(m, tol), (m.tolist(), tol)
    assert not camera.is_rigid(np.eye(3)) and camera.is_rigid(np.eye(4).tolist())
    for _ in range(2000):
        p, t = rng.normal(size=3) * 10 ** rng.uniform(-3, 3), rng.normal(size=3)
        z = t - p
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        want = np.eye(4)
        want[:3, 0], want[:3, 1], want[:3, 2], want[:3, 3] = x, np.cross(z, x), z, p
        assert np.array_equal(camera.look_at(p, t), want)
