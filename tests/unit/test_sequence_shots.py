"""The `sequence` shot type (a camera stepping along the row or an arc) and `seed_per_frame` (issue 23).

Expansion tests need no Blender; one small render (64×48, 2 samples) checks the per-frame Cycles seeds.
"""

import json
from dataclasses import replace

import numpy as np
import pytest

from orchardgen.camera import look_at
from orchardgen.errors import InputError
from orchardgen.scene import recipe as recipes
from orchardgen.scene.objects import RenderJob, RenderSettings
from orchardgen.scene.shots import expand
from orchardgen.selfsup import data as selfsup_data
from tests.helpers import ROOT

SCENES = ROOT / "blender_scenes"


def _recipe(tmp_path, shot: str, render: str = "", name: str = "r.toml"):
    p = tmp_path / name
    p.write_text('schema = "orchardgen.scene/1"\n' + render
                 + '[camera_sets.seq]\n[[camera_sets.seq.shots]]\ntype = "sequence"\n' + shot)
    return p


def _views(tmp_path, shot, seed=0):
    return expand(recipes.load(_recipe(tmp_path, shot)).camera_sets["seq"], seed)


def _angle(Ra, Rb) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ------------------------------------------------------------------------------------------ expansion


def test_row_sequence_steps_along_the_row_at_one_height(tmp_path):
    vs = _views(tmp_path, "heights = [1.2]\nstep = 0.1\ncount = 5\ndistance = 2.0\n")
    assert len(vs) == 5 and [v.view for v in vs] == ["c"] * 5
    assert [v.shot for v in vs] == [0, 1, 2, 3, 4] and [v.position for v in vs] == [0, 1, 2, 3, 4]
    assert len({v.group_id("t.m") for v in vs}) == 1
    pos = np.array([v.cam2world[:3, 3] for v in vs])
    assert np.allclose(pos[:, 0], [-0.2, -0.1, 0.0, 0.1, 0.2], atol=1e-12)  # centred on the tree
    assert np.allclose(np.diff(pos[:, 0]), 0.1, atol=1e-12)
    assert np.allclose(pos[:, 1], -2.0) and np.allclose(pos[:, 2], 1.2)
    for v in vs:  # look ahead (the default on the row): +y, level
        assert np.allclose(v.cam2world[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)


def test_row_sequence_start_look_at_tree_and_target_height(tmp_path):
    vs = _views(tmp_path, "heights = [1.0]\nstep = -0.05\ncount = 3\nstart = 0.3\nlook = \"tree\"\n"
                          "target_height = 0.5\ndistance = 1.5\n")
    pos = np.array([v.cam2world[:3, 3] for v in vs])
    assert np.allclose(pos[:, 0], [0.3, 0.25, 0.2], atol=1e-12)
    for v, p in zip(vs, pos):
        want = np.array([0.0, 0.0, 0.5]) - p
        assert np.allclose(v.cam2world[:3, 2], want / np.linalg.norm(want), atol=1e-12)


def test_arc_sequence_lies_on_its_circle_and_looks_at_the_axis(tmp_path):
    vs = _views(tmp_path, "path = \"arc\"\nheights = [1.5]\nstep = 10.0\ncount = 4\nstart = -20.0\ndistance = 2.5\n")
    assert len(vs) == 4 and len({v.group for v in vs}) == 1
    pos = np.array([v.cam2world[:3, 3] for v in vs])
    assert np.allclose(np.hypot(pos[:, 0], pos[:, 1]), 2.5, atol=1e-12) and np.allclose(pos[:, 2], 1.5)
    angles = np.degrees(np.arctan2(pos[:, 0], -pos[:, 1]))
    assert np.allclose(angles, [-20.0, -10.0, 0.0, 10.0], atol=1e-9)
    for v, p in zip(vs, pos):  # the default on the arc: at the trunk axis, level
        want = np.array([0.0, 0.0, 1.5]) - p
        assert np.allclose(v.cam2world[:3, 2], want / np.linalg.norm(want), atol=1e-12)
    centred = _views(tmp_path, "path = \"arc\"\nheights = [1.5]\nstep = 15.0\ncount = 3\nlook = \"ahead\"\n")
    pos = np.array([v.cam2world[:3, 3] for v in centred])
    assert np.allclose(np.degrees(np.arctan2(pos[:, 0], -pos[:, 1])), [-15.0, 0.0, 15.0], atol=1e-9)
    assert all(np.allclose(v.cam2world[:3, 2], [0.0, 1.0, 0.0], atol=1e-12) for v in centred)


def test_two_heights_two_sequences_and_stereo_pairs(tmp_path):
    vs = _views(tmp_path, "heights = [0.8, 1.6]\nstep = 0.1\ncount = 3\nstereo_baseline = 0.2\n")
    assert len(vs) == 2 * 3 * 2 and {v.view for v in vs} == {"l", "r"}
    groups = {}
    for v in vs:
        groups.setdefault(v.group, []).append(v)
    assert len(groups) == 2
    for g, members in groups.items():
        assert len({round(v.cam2world[2, 3], 9) for v in members}) == 1  # one height per sequence
        shots = sorted({v.shot for v in members})
        assert shots == list(range(shots[0], shots[0] + 3))  # consecutive: index = shot - first shot
        assert sorted({v.position for v in members}) == [0, 1, 2]  # steps are positions, shared by heights
    by = {(v.shot, v.view): v for v in vs}
    for s in range(6):
        base = by[s, "r"].cam2world[:3, 3] - by[s, "l"].cam2world[:3, 3]
        assert np.allclose(base, 0.2 * by[s, "l"].cam2world[:3, 0], atol=1e-12)
    # selfsup reads the set as one sequence per (group, view), each in step order
    index = [{"frame_id": v.frame_id("t.m"), "view": v.view, "shot": v.shot, "group_id": v.group_id("t.m")}
             for v in vs]
    seqs = selfsup_data.sequences(index)
    assert len(seqs) == 4
    for seq in seqs:
        rows = [index[i] for i in seq]
        assert len({(r["group_id"], r["view"]) for r in rows}) == 1 and len(rows) == 3
        xs = [by[r["shot"], r["view"]].cam2world[0, 3] for r in rows]
        assert np.all(np.diff(xs) > 0)


def test_jitter_is_seeded_reproducible_and_bounded(tmp_path):
    shot = "heights = [1.0]\nstep = 0.1\ncount = 20\nstereo_baseline = 0.1\n"
    plain = _views(tmp_path, shot)
    a = _views(tmp_path, shot + "jitter = 0.03\njitter_deg = 2.0\n", seed=7)
    b = _views(tmp_path, shot + "jitter = 0.03\njitter_deg = 2.0\n", seed=7)
    c = _views(tmp_path, shot + "jitter = 0.03\njitter_deg = 2.0\n", seed=8)
    assert all(np.array_equal(x.cam2world, y.cam2world) for x, y in zip(a, b))
    assert not all(np.allclose(x.cam2world, y.cam2world) for x, y in zip(a, c))
    assert all(np.array_equal(x.cam2world, y.cam2world) for x, y in zip(plain, _views(tmp_path, shot, seed=7)))
    moves, turns = [], []
    for p, j in zip(plain, a):
        R0, Rj = p.cam2world[:3, :3], j.cam2world[:3, :3]
        turns.append(_angle(R0, Rj))
        rig0 = p.cam2world[:3, 3] - R0[:, 0] * (-0.05 if p.view == "l" else 0.05)  # the rig's centre
        rigj = j.cam2world[:3, 3] - Rj[:, 0] * (-0.05 if j.view == "l" else 0.05)
        moves.append(np.linalg.norm(rigj - rig0))
    assert max(moves) <= 0.03 + 1e-12 and max(turns) <= 2.0 + 1e-9
    assert min(moves) < max(moves) and max(moves) > 0.005 and max(turns) > 0.3
    by = {(v.shot, v.view): v for v in a}  # a rig's views move together: the baseline stays rigid
    for s in range(20):
        assert np.allclose(by[s, "r"].cam2world[:3, 3] - by[s, "l"].cam2world[:3, 3],
                           0.1 * by[s, "l"].cam2world[:3, 0], atol=1e-12)
        assert np.allclose(by[s, "r"].cam2world[:3, :3], by[s, "l"].cam2world[:3, :3])
    only_move = _views(tmp_path, shot + "jitter = 0.03\n", seed=7)
    assert all(np.allclose(p.cam2world[:3, :3], j.cam2world[:3, :3], atol=1e-12) for p, j in zip(plain, only_move))
    # the position draws do not depend on the rotation's size
    assert all(np.allclose(x.cam2world[:3, 3] - x.cam2world[:3, 0] * (-0.05 if x.view == "l" else 0.05),
                           y.cam2world[:3, 3] - y.cam2world[:3, 0] * (-0.05 if y.view == "l" else 0.05), atol=1e-12)
               for x, y in zip(a, only_move))


def test_the_sequence_scene_walks_as_its_fixed_shots_did():
    r = recipes.load(SCENES / "sequence.toml")
    assert r.render.seed_per_frame
    for name, h, th in (("walk_low", 0.9, 0.8), ("walk_high", 1.8, 1.6)):
        vs = expand(r.camera_sets[name], r.render.seed)
        assert [v.shot for v in vs] == list(range(8)) and len({v.group for v in vs}) == 1
        for i, v in enumerate(vs):  # the positions and targets of the former `fixed` shots
            x = -0.28 + 0.08 * i
            assert np.allclose(v.cam2world, look_at([x, -2.0, h], [x, 0.0, th]), atol=1e-12)


@pytest.mark.parametrize("shot,field,fragment", [
    ("heights = [1.0]\nstep = 0.1\ncount = 1\n", "count", "must be an integer >= 2, got 1"),
    ("heights = [1.0]\nstep = 0.0\ncount = 3\n", "step", "must not be 0"),
    ("heights = [1.0]\ncount = 3\n", "step", "missing"),
    ("heights = [1.0]\nstep = 0.1\n", "count", "missing"),
    ("step = 0.1\ncount = 3\n", "heights", "missing"),
    ("heights = [1.0]\nstep = 20.0\ncount = 3\n", "step", "within ±10 m"),
    ("path = \"arc\"\nheights = [1.0]\nstep = 60.0\ncount = 7\n", "count", "more than one turn"),
    ("path = \"arc\"\nheights = [1.0]\nstep = 50.0\ncount = 5\nlook = \"ahead\"\n", "look", "within ±90°"),
    ("path = \"spiral\"\nheights = [1.0]\nstep = 0.1\ncount = 3\n", "path", "must be one of row, arc"),
    ("heights = [1.0]\nstep = 0.1\ncount = 3\nlook = \"up\"\n", "look", "must be one of ahead, tree"),
    ("heights = [1.0]\nstep = 0.1\ncount = 3\njitter = -0.1\n", "jitter", "must be"),
    ("heights = [1.0]\nstep = 0.1\ncount = 3\njitter_deg = 45\n", "jitter_deg", "must be"),
    ("heights = [1.0]\nstep = 0.1\ncount = 3\nposes = 3\n", "poses", "unknown key"),
    ("heights = [1.0]\nstep = 0.1\ncount = 3\noffset_max = 0.1\n", "offset_max", "unknown key"),
    ("heights = [1.0]\nstep = 0.1\ncount = \"3\"\n", "count", "must be an integer"),
])
def test_bad_sequence_values_name_file_and_field(tmp_path, shot, field, fragment):
    p = _recipe(tmp_path, shot)
    with pytest.raises(InputError) as exc:
        recipes.load(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: camera_sets.seq.shots[0].{field}: ") and fragment in msg and "\n" not in msg, msg


def test_new_keys_at_their_defaults_keep_recipe_digests(tmp_path):
    text = (SCENES / "default.toml").read_text()
    base = recipes.load(SCENES / "default.toml").digest()
    off = tmp_path / "default.toml"
    off.write_text(text.replace("max_bounces = 4\n", "max_bounces = 4\nseed_per_frame = false\n"))
    on = tmp_path / "on" / "default.toml"
    on.parent.mkdir()
    on.write_text(text.replace("max_bounces = 4\n", "max_bounces = 4\nseed_per_frame = true\n"))
    assert recipes.load(off).digest() == base != recipes.load(on).digest()
    for cs in recipes.load(SCENES / "default.toml").to_dict()["camera_sets"].values():
        for shot in cs["shots"]:
            assert shot["type"] != "sequence" and shot["count"] == 2 and shot["step"] == 0.0


# ------------------------------------------------------------------------------------------ seeds


def _settings(**kw):
    d = dict(samples=2, denoise="none", max_bounces=4, cycles_seed=5, threads=1, segments=8, gt_only=False,
             device="cpu")
    d.update(kw)
    return RenderSettings(**d)


def test_frame_seeds_are_stable_distinct_and_in_range():
    off, on = _settings(), _settings(seed_per_frame=True)
    ids = [f"t.m.seq.{s:04d}.{v}" for s in range(50) for v in ("l", "r")]
    assert {off.frame_seed(i) for i in ids} == {5}
    seeds = [on.frame_seed(i) for i in ids]
    assert len(set(seeds)) == len(ids) and all(0 <= s < 2**31 for s in seeds)
    assert seeds == [_settings(seed_per_frame=True).frame_seed(i) for i in ids]  # stable
    assert seeds != [_settings(seed_per_frame=True, cycles_seed=6).frame_seed(i) for i in ids]
    assert "seed_per_frame" not in off.recorded(ids[0]) and "frame_seed" not in off.recorded(ids[0])
    rec = on.recorded(ids[0])
    assert rec["seed_per_frame"] is True and rec["frame_seed"] == seeds[0] and rec["cycles_seed"] == 5


def test_job_json_round_trip_with_the_flag_and_older_jobs_load(tmp_path):
    from orchardgen.scene import job as jobs
    from orchardgen.trees import model
    from tests.helpers import TINY

    p = _recipe(tmp_path, "heights = [1.0]\nstep = 0.1\ncount = 2\n", render="[render]\nseed_per_frame = true\n")
    r = recipes.load(p)
    j = jobs.build(r, model.load(TINY), TINY, r.camera_sets["seq"], out_dir=tmp_path / "o", seed=3, samples=2)
    assert j.settings.seed_per_frame and RenderJob.from_json(j.to_json()) == j
    d = json.loads(j.to_json())
    del d["settings"]["seed_per_frame"]  # a job written before the option
    old = RenderJob.from_dict(d)
    assert not old.settings.seed_per_frame and old == j.updated(settings=replace(j.settings, seed_per_frame=False))
    assert {f.meta["group_id"] for f in j.frames} == {j.frames[0].meta["group_id"]}
    assert [f.meta["shot"] for f in j.frames] == [0, 1]


# ------------------------------------------------------------------------------------------ one render


