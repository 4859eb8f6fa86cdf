"""A dataset build cannot be silently wrong (issue 15, build part; the neighbour rule of issue 14).

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_build_integrity.py.
"""

import json

import numpy as np

from orchardgen import frames
from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from tests.helpers import DATA, TINY
from tests.helpers.recipes import _neighbour_case, _recipes


# --- resumed frames come from the same resolved task ----------------------------------------------------


def test_worker_reuses_only_frames_of_the_same_job(tmp_path):
    """The worker's resume check (no Blender): a frame on disk is reused when its JSON records what the
    job would write for it, and rendered anew when the pose, the config hash or the scene recipe differs."""
    from dataclasses import replace

    from orchardgen.render.worker import reusable
    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as scene_recipes
    from orchardgen.scene.objects import plain
    from orchardgen.trees import model

    rec = scene_recipes.load(DATA / "small_scene.toml")
    job = jobs.build(rec, model.load(TINY), TINY, rec.camera_sets["front"], out_dir=tmp_path, seed=1, samples=1,
                     gt_only=True)
    job = job.updated(frames=[replace(f, meta={**f.meta, "config_hash": "a" * 64}) for f in job.frames])
    fr = job.frames[0]
    p = frames.paths(tmp_path, fr.frame_id)
    for k in ("rgb", "depth", "labels"):
        p[k].write_bytes(b"x")
    meta = {**plain(fr.meta), "cam2world": (np.asarray(fr.cam2world) + 1e-7).tolist(),
            "box_to_world": plain(fr.box_to_world), "recipe": job.recipe, "lighting": plain(job.lighting),
            "render": {**plain(job.settings), "device": "CPU"}}

    def written(m):
        p["meta"].write_text(json.dumps(m))
        return reusable(tmp_path, fr, job)

    assert written(meta)
    far = np.asarray(fr.cam2world).copy()
    far[:3, 3] *= 1.5 / 2.5
    assert not written({**meta, "cam2world": far.tolist()})
    assert not written({**meta, "config_hash": "b" * 64})
    assert not written({k: v for k, v in meta.items() if k != "config_hash"})  # rendered before hashes
    assert not written({**meta, "recipe": {**job.recipe, "sha256": "0" * 64}})
    assert not written({**meta, "render": {**meta["render"], "samples": 7}})
    assert written({**meta, "render": {**meta["render"], "threads": 99, "device": "OPTIX"}})
    p["rgb"].unlink()
    assert not written(meta)


# --- bad cameras are refused before rendering -----------------------------------------------------------


# --- never finalize what validate rejects ---------------------------------------------------------------


# --- a refused build changes nothing; what killed runs leave is cleaned ---------------------------------


# --- failed tasks: exit status, causes, tasks running elsewhere -----------------------------------------


# --- neighbour trees never cross a split (issue 14) -----------------------------------------------------


def test_neighbour_in_the_same_split_or_outside_the_dataset_is_fine(tmp_path):
    same = _neighbour_case(tmp_path / "a", 2, split='[split]\ntrain = ["tiny_s5_000", "tiny_s5_001", "tiny_s5_002"]\n')
    assert plans.make_plan(drecipes.load(same))["totals"]["tasks"] == 6
    outside = _recipes(tmp_path / "b")  # the scene's own neighbour (tiny_s0_000) is no dataset tree
    assert plans.make_plan(drecipes.load(outside))["totals"]["tasks"] == 6


# --- two array tasks finishing together: a write in progress is not a leftover ---------------------------


def test_validate_leaves_out_temp_files_of_writes_in_progress(tmp_path):
    """The last two array tasks of a build finalize at about the same time: one writes dataset.json (its temp
    file beside it, under the dataset lock) while the other validates. A temp file whose writer holds its lock
    (the dataset's, a task's) or that is gone by the time the lock is looked at is not a leftover; the same
    file with no writer is one (a killed run's)."""
    from orchardgen import atomic
    from orchardgen.dataset import build
    from orchardgen.dataset.validate import validate
    from tests.helpers.shards import make_dataset

    data = make_dataset(tmp_path / "d")
    assert validate(data) == []
    for tmp, lock in ((data / ".dataset.json.k3j9.tmp", data / ".locks" / "dataset.lock"),
                      (data / "trees" / ".t0.json.x1.tmp", data / ".locks" / "dataset.lock"),
                      (data / "sidecars" / ".t0.bark.box.json.q7.tmp",
                       data / ".locks" / "t0.bark.box.lock")):
        tmp.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text("{")
        with atomic.dir_lock(lock):  # another open file: a flock held "elsewhere", as by another process
            assert validate(data) == [], tmp
        (problem,) = validate(data)
        assert problem.startswith(f"{tmp.relative_to(data)}: temp file of an interrupted write")
        tmp.unlink()
    # listed, then renamed into place before its lock was looked at: gone, so not a leftover
    assert build.temp_busy(data, data / ".dataset.json.gone.tmp")


def test_a_validator_stamps_a_shard_only_under_its_task_lock(tmp_path):
    """A stamp's temp file is, like every write of a task's files, made under the task's lock: a validator
    that finds the task held by another process writes no stamp (and so leaves no temp file another validator
    could take for a killed writer's); with the lock free it stamps."""
    from orchardgen import atomic
    from orchardgen.dataset import validate as v
    from tests.helpers.shards import make_dataset

    data = make_dataset(tmp_path / "d")
    e = json.loads((data / "dataset.json").read_text())["shards"][0]
    with atomic.dir_lock(data / ".locks" / f"{e['task_id']}.lock"):
        assert v.validate(data) == []
        assert not v.stamp_path(data, e).exists()
    assert v.validate(data) == []
    assert v.stamp_path(data, e).exists()
