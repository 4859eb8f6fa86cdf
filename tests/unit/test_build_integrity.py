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
