"""The `sequence` shot type (a camera stepping along the row or an arc) and `seed_per_frame` (issue 23).

Here: the tests of it that render with Blender (themselves or through a rendering fixture); the rest is in tests/unit/test_sequence_shots.py.
"""

import json
from dataclasses import replace

import numpy as np

from orchardgen.scene import recipe as recipes
from orchardgen.scene.objects import RenderJob


# ------------------------------------------------------------------------------------------ expansion


# ------------------------------------------------------------------------------------------ seeds


# ------------------------------------------------------------------------------------------ one render

SCENE = """[render]
resolution = [64, 48]
samples = 2
seed = 0
{flag}
[trellis]
wire_count = 3

[camera_sets.walk]
[[camera_sets.walk.shots]]
type = "sequence"
heights = [0.9]
step = 0.125
count = 2
distance = 1.5

[camera_sets.walk_fixed]
[[camera_sets.walk_fixed.shots]]
type = "fixed"
positions = [[-0.0625, -1.5, 0.9], [0.0625, -1.5, 0.9]]
targets = [[-0.0625, 0.0, 0.9], [0.0625, 0.0, 0.9]]
"""


def _static_twin(d: dict) -> dict:
    """The job with a copy of its first frame under another id (view ``z``): a camera that does not move."""
    f0 = d["frames"][0]
    twin = json.loads(json.dumps(f0))
    twin["frame_id"] = f0["frame_id"][:-1] + "z"
    twin["meta"].update(frame_id=twin["frame_id"], view="z")
    return {**d, "frames": [*d["frames"], twin]}


def _walk_job(recipe_path, out) -> RenderJob:
    """The job that rendered set ``walk`` of a recipe into ``out`` (as tests.conftest.render_jobs builds it)."""
    from orchardgen.scene import job as jobs
    from orchardgen.trees import model
    from tests.helpers import TINY

    r = recipes.load(recipe_path)
    j = jobs.build(r, model.load(TINY), TINY, r.camera_sets["walk"], out_dir=out, seed=0, samples=2)
    return RenderJob.from_dict(_static_twin(j.to_dict()))


def test_seed_per_frame_renders_new_noise_per_frame_and_the_same_ground_truth(tmp_path):
    from orchardgen import frames
    from orchardgen.render import worker
    from tests.helpers.render import render_jobs

    (tmp_path / "off").mkdir()
    (tmp_path / "on").mkdir()
    off_path = tmp_path / "off" / "seq.toml"
    on_path = tmp_path / "on" / "seq.toml"
    off_path.write_text('schema = "orchardgen.scene/1"\n' + SCENE.format(flag=""))
    on_path.write_text('schema = "orchardgen.scene/1"\n' + SCENE.format(flag="seed_per_frame = true"))
    off = render_jobs(tmp_path / "r_off", off_path, gt_only=False, samples=2, edit=_static_twin)
    on = render_jobs(tmp_path / "r_on", on_path, gt_only=False, samples=2, sets=["walk"], edit=_static_twin)
    A = {i: frames.read(off, i) for i in frames.list_ids(off)}
    B = {i: frames.read(on, i) for i in frames.list_ids(on)}
    walk = [f"tiny_s0_000.bark_brown.walk.{s:04d}.c" for s in (0, 1)]
    twin = "tiny_s0_000.bark_brown.walk.0000.z"
    assert set(B) == {*walk, twin} and set(A) >= set(B)

    # off (the default): as before. One seed for every frame, recorded as before (no new keys); the sequence
    # frames are byte for byte the `fixed` frames at the same poses; a static camera repeats its noise.
    for s, fid in enumerate(walk):
        fixed = A[fid.replace(".walk.", ".walk_fixed.")]
        assert np.array_equal(A[fid]["cam2world"], fixed["cam2world"])
        for k in ("rgb", "depth", "labels"):
            assert np.array_equal(A[fid][k], fixed[k]), k
        assert "seed_per_frame" not in A[fid]["meta"]["render"] and "frame_seed" not in A[fid]["meta"]["render"]
        assert A[fid]["meta"]["render"]["cycles_seed"] == 0
    assert np.array_equal(A[twin]["rgb"], A[walk[0]]["rgb"])

    # on: each frame its own recorded seed; the static twin's noise differs; ground truth unchanged
    job = _walk_job(on_path, on)
    seeds = {fid: B[fid]["meta"]["render"]["frame_seed"] for fid in B}
    assert len(set(seeds.values())) == 3 and all(B[f]["meta"]["render"]["seed_per_frame"] for f in B)
    assert seeds == {fid: job.settings.frame_seed(fid) for fid in B}
    assert not np.array_equal(B[twin]["rgb"], B[walk[0]]["rgb"])
    assert np.abs(B[twin]["rgb"].astype(int) - B[walk[0]]["rgb"].astype(int)).mean() < 8  # noise, not content
    for fid in B:
        assert not np.array_equal(B[fid]["rgb"], A[fid]["rgb"])
        for k in ("depth", "labels", "part_ids", "cylinder_ids", "radius"):
            assert np.array_equal(B[fid][k], A[fid][k]), (fid, k)
        assert B[fid]["meta"]["parts"] == A[fid]["meta"]["parts"]

    # resume: a frame is reused only by a job with the same seeding
    off_job = _walk_job(off_path, off)
    fr_off = next(f for f in off_job.frames if f.frame_id == walk[1])
    fr_on = next(f for f in job.frames if f.frame_id == walk[1])
    assert worker.reusable(off, fr_off, off_job) and worker.reusable(on, fr_on, job)
    assert not worker.reusable(off, fr_off, off_job.updated(settings=replace(off_job.settings, seed_per_frame=True)))
    assert not worker.reusable(on, fr_on, job.updated(settings=replace(job.settings, seed_per_frame=False)))
