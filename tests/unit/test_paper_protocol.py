"""The paper's scene and protocol (issue 16): the lean, offsets, box, camera-set families, trunk-only renders,
camera-set selectors with position ranges, seeded tree splits, one view per rig, the paper's recipes."""

import math
from dataclasses import replace

import numpy as np
import pytest

from orchardgen import camera
from orchardgen.dataset import select
from orchardgen.errors import InputError
from orchardgen.scene import job as jobs
from orchardgen.scene import recipe as recipes
from orchardgen.scene.shots import expand
from orchardgen.trees import model
from tests.helpers import ROOT, TINY

SCENES = ROOT / "blender_scenes"
PAPER = SCENES / "paper.toml"
HEIGHTS = np.linspace(0.85, 3.73232572555542, 6).tolist()  # the seed's, exactly
TILT = 17.143


def _nominal(v, poses=10, half=50.0, distance=2.5):
    """Where an arc view's rig stands without its offset."""
    a = math.radians(np.linspace(-half, half, poses)[v.position])
    return np.array([distance * math.sin(a), -distance * math.cos(a), HEIGHTS[v.shot // poses]])


# ---------------------------------------------------------------------- the scene, without Blender


def test_paper_scene_values_and_families():
    p = recipes.load(PAPER)
    assert p.tree.tilt_deg == TILT and p.tree.toward_camera and p.trellis.tilt_with_tree
    assert p.box.frame_position == (0.444, 0.650) and p.box.material == "noisy_metal"
    assert p.tree.kinds == ("trunk", "branch", "spur")
    counts = {}
    for name, positions, box in (("cam", 10, False), ("box_cam", 8, True), ("box_ref", 1, False)):
        views = expand(p.camera_sets[name], 0)
        counts[name] = len(views)
        assert sorted({v.position for v in views}) == list(range(positions))
        assert all(v.box == box for v in views)
        assert sorted({v.cam2world[2, 3] for v in views}) == HEIGHTS  # exactly the seed's heights
        by_shot = {}
        for v in views:
            by_shot.setdefault(v.shot, []).append(v)
        for shot in by_shot.values():  # stereo rigs with a shared centre view
            c, left, right = shot
            assert (c.view, left.view, right.view) == ("c", "l", "r")
            assert np.allclose(c.cam2world[:3, :3], left.cam2world[:3, :3])
            assert np.allclose((left.cam2world[:3, 3] + right.cam2world[:3, 3]) / 2, c.cam2world[:3, 3])
            assert np.linalg.norm(right.cam2world[:3, 3] - left.cam2world[:3, 3]) == pytest.approx(0.24)
    assert counts == {"cam": 180, "box_cam": 144, "box_ref": 18}


def test_paper_trunk_is_paper_with_trunk_only():
    full, trunk = recipes.load(PAPER), recipes.load(SCENES / "paper_trunk.toml")
    assert trunk.tree.kinds == ("trunk",)
    assert replace(trunk.tree, kinds=full.tree.kinds) == full.tree
    for key in ("render", "intrinsics", "ground", "trellis", "neighbours", "lighting", "box"):
        assert getattr(trunk, key) == getattr(full, key), key
    assert trunk.camera_sets == {k: full.camera_sets[k] for k in ("cam", "box_cam", "box_ref")}


def test_offsets_along_the_row_normal_once_per_position_not_re_aimed():
    cs = recipes.load(PAPER).camera_sets["cam"]
    away_mode = replace(cs, shots=(replace(cs.shots[0], offset_mode="away"),))
    for seed in (0, 1, 7):
        views = [v for v in expand(cs, seed) if v.view == "c"]
        radial = {v.shot: v for v in expand(away_mode, seed) if v.view == "c"}
        per_position = {}
        for v in views:
            off = v.cam2world[:3, 3] - _nominal(v)
            assert off[0] == 0.0 and off[2] == 0.0  # along world y only: the heights stay
            length = -float(off[1])  # away from the row's plane (-y here; the seed's cameras stand on its +y)
            assert 0.0 <= length <= 0.35
            # not re-aimed: the rotation of the nominal pose (the same as without the offset)
            assert np.array_equal(v.cam2world[:3, :3], radial[v.shot].cam2world[:3, :3])
            # the same length as offset_mode = "away" draws, there along the arc's radius
            r_off = radial[v.shot].cam2world[:3, 3] - _nominal(v)
            assert np.linalg.norm(r_off) == pytest.approx(length, abs=1e-12)
            assert np.allclose(r_off, length * _nominal(v) * [1, 1, 0] / 2.5, atol=1e-12)
            per_position.setdefault(v.position, []).append(length)
        assert len(per_position) == 10
        for lengths in per_position.values():  # shared by the six heights
            assert len(lengths) == 6 and max(lengths) - min(lengths) < 1e-12
        assert len({round(v[0], 9) for v in per_position.values()}) == 10
        # at ±50° a part of the offset is sideways: the camera stands off its arc's radius
        edge = [v for v in views if v.position in (0, 9)]
        side = [abs(np.cross(_nominal(v)[:2] / 2.5, (v.cam2world[:3, 3] - _nominal(v))[:2])) for v in edge]
        assert max(side) <= 0.35 * math.sin(math.radians(50)) + 1e-12 and max(side) > 0.0
    a = [v.cam2world for v in expand(cs, 3)]
    assert all(np.array_equal(x, y) for x, y in zip(a, [v.cam2world for v in expand(cs, 3)]))  # seeded
    # The old mode stays the default: an isotropic offset per shot.
    iso = replace(cs, shots=(replace(cs.shots[0], offset_mode="isotropic", orientation="look_at"),))
    offs = [v.cam2world[:3, 3] - _nominal(v) for v in expand(iso, 0) if v.view == "c"]
    assert any(abs(o[2]) > 1e-3 for o in offs) and not np.allclose(offs[0], offs[10])


def test_row_normal_offset_with_look_at_keeps_the_nominal_aim():
    cs = recipes.load(PAPER).camera_sets["arc"]
    nominal = replace(cs, shots=(replace(cs.shots[0], offset_max=0.0),))
    moved = replace(cs, shots=(replace(cs.shots[0], offset_mode="row_normal"),))
    for a, b in zip(expand(nominal, 0), expand(moved, 0)):
        assert np.array_equal(a.cam2world[:3, :3], b.cam2world[:3, :3])  # not re-aimed at the trunk
        d = b.cam2world[:3, 3] - a.cam2world[:3, 3]
        assert d[0] == 0.0 and d[2] == 0.0 and -0.35 <= d[1] <= 0.0


def test_reference_orientation():
    cs = recipes.load(PAPER).camera_sets["cam"]
    views = [v for v in expand(cs, 0) if v.view == "c"]
    angles = np.linspace(-50, 50, 10)
    for v in views:
        fwd = v.cam2world[:3, 2]
        assert fwd[2] == pytest.approx(-math.sin(math.radians(1.8)), abs=1e-12)  # 1.8° down
        yaw = math.degrees(math.atan2(fwd[0], fwd[1]))
        assert yaw == pytest.approx(-angles[v.position], abs=1e-9)  # facing the trunk axis, stepped
        assert abs(v.cam2world[2, 0]) < 1e-12  # no roll
        assert np.allclose(v.cam2world[:3, :3], views[v.position].cam2world[:3, :3])  # same at every height
    ref = [v for v in expand(recipes.load(PAPER).camera_sets["box_ref"], 0) if v.view == "c"]
    p = math.radians(1.8)
    for v in ref:  # the reference pose: straight in front of the trunk, no offset, 1.8° down
        assert np.allclose(v.cam2world[:2, 3], [0.0, -2.5])
        assert np.allclose(v.cam2world[:3, 2], [0.0, math.cos(p), -math.sin(p)])
    assert sorted(v.cam2world[2, 3] for v in ref) == HEIGHTS


def test_lean_toward_camera_and_posts_parallel():
    p = recipes.load(PAPER)
    tree = model.load(TINY)
    j = jobs.build(p, tree, TINY, p.camera_sets["box_ref"], out_dir="/tmp/unused", seed=0, samples=1, gt_only=True)
    t2w = np.asarray(next(o for o in j.objects if o.name == "tree").to_world)
    up = t2w[:3, 2]
    assert up[1] == pytest.approx(-math.sin(math.radians(TILT)))  # the top leans towards the cameras (-y)
    assert up[2] == pytest.approx(math.cos(math.radians(TILT)))
    posts = next(o for o in j.objects if o.name == "posts")
    for a, b in zip(posts.start, posts.end):
        d = (np.array(b) - np.array(a)) / 5.0
        assert np.allclose(d, up) and a[2] == 0.0
    wires = next(o for o in j.objects if o.name == "wires")
    for a, b in zip(wires.start, wires.end):  # along the row, on the leaning posts' plane
        assert a[1:] == b[1:] and (np.array(a) - [a[0], 0.1, 0]) @ [0, up[2], -up[1]] == pytest.approx(0)
    # Not asked for: today's lean away from the cameras and vertical posts.
    d = recipes.load(SCENES / "default.toml")
    d = replace(d, tree=replace(d.tree, tilt_deg=5.0))
    assert jobs.tree_to_world(d, tree)[1, 2] > 0
    vertical = next(o for o in jobs.build(d, tree, TINY, d.camera_sets["front"], out_dir="/tmp/unused", seed=0,
                                          samples=1).objects if o.name == "posts")
    assert all(a[:2] == b[:2] for a, b in zip(vertical.start, vertical.end))


def test_box_centre_projects_to_the_seed_place():
    p = recipes.load(PAPER)
    for res in ((1920, 1080), (320, 180)):
        cs = replace(p.camera_sets["box_cam"], resolution=res)
        W, H = res
        for v, box in jobs.cameras(p, cs, 0):
            face = box @ [0.0, 0.0, -p.box.size[2] / 2, 1.0]
            uv = camera.project(camera.intrinsics(v.lens), v.cam2world, face[None, :3])[0]
            assert np.hypot(uv[0] - 0.444 * (W - 1), uv[1] - 0.650 * (H - 1)) < 1e-6
            assert camera.world_to_camera(v.cam2world, face[None, :3])[0, 2] == pytest.approx(0.30)
    j = jobs.build(p, model.load(TINY), TINY, p.camera_sets["box_cam"], out_dir="/tmp/unused", seed=0, samples=1)
    assert j.box.material == "noisy_metal"
    assert jobs.build(p, model.load(TINY), TINY, p.camera_sets["box_ref"], out_dir="/tmp/unused", seed=0,
                      samples=1).box is None  # the seed's `box` family: no box object


def test_new_options_keep_old_recipes_digests(tmp_path):
    base = (SCENES / "default.toml").read_text()
    a = tmp_path / "a.toml"
    a.write_text(base.replace("toward_camera = false", "").replace("tilt_with_tree = false", "")
                 .replace('kinds = ["trunk", "branch", "spur"]', "").replace('material = "metal"', ""))
    b = tmp_path / "b.toml"
    b.write_text(base.replace('material = "metal"', 'material = "noisy_metal"'))
    da, db = recipes.load(a).digest(), recipes.load(SCENES / "default.toml").digest()
    assert da == db and recipes.load(b).digest() != db


@pytest.mark.parametrize("text,fragment", [
    ('[tree]\nkinds = ["leaf"]\n', "tree.kinds[0]: must be one of trunk, branch, spur"),
    ('[tree]\nkinds = []\n', "tree.kinds: must have at least 1 value"),
    ('[tree]\nkinds = ["trunk", "trunk"]\n', "tree.kinds: names a kind twice"),
    ('[box]\nmaterial = "gold"\n', "box.material: must be one of metal, noisy_metal"),
    ('offset_mode = "sideways"\n', "offset_mode: must be one of isotropic, away, row_normal"),
    ('orientation = "reference"\ntarget_height = 1.0\n', "target_height: orientation = \"reference\""),
    ('pitch_down_deg = 3.0\n', "pitch_down_deg: only with orientation = \"reference\""),
])
def test_bad_new_recipe_keys(tmp_path, text, fragment):
    shot = '[camera_sets.a]\n[[camera_sets.a.shots]]\ntype = "arc"\nheights = [1.0]\nposes = 3\n'
    body = shot + text if not text.startswith("[") else text + shot
    p = tmp_path / "r.toml"
    p.write_text('schema = "orchardgen.scene/1"\n' + body)
    with pytest.raises(InputError) as exc:
        recipes.load(p)
    assert str(exc.value).startswith(f"{p}: ") and fragment in str(exc.value), str(exc.value)


# ---------------------------------------------------------------------- selectors and seeded splits


def test_camera_set_selectors():
    s = select.parse_camera_set("cam[0:4]")
    assert (s.name, s.start, s.stop, s.ranged, str(s)) == ("cam", 0, 4, True, "cam[0:4]")
    assert list(s.positions(10)) == [0, 1, 2, 3]
    assert list(select.parse_camera_set("box_cam[4:]").positions(8)) == [4, 5, 6, 7]
    assert list(select.parse_camera_set("cam[:2]").positions(10)) == [0, 1]
    assert list(select.parse_camera_set("cam[7]").positions(10)) == [7]
    assert not select.parse_camera_set("box_stereo").ranged
    info = {"positions": [p for _h in range(6) for p in range(10)], "views": [3] * 60}
    shots = select.shots_for("cam", select.parse_camera_sets(["cam[0:4]"]), info)
    assert shots == [h * 10 + p for h in range(6) for p in range(4)]
    both = select.shots_for("cam", select.parse_camera_sets(["cam[0:2]", "cam[8:10]"]), info)
    assert sorted({info["positions"][s] for s in both}) == [0, 1, 8, 9]
    assert select.shots_for("cam", select.parse_camera_sets(["cam", "cam[0:2]"]), info) is None  # whole set
    for bad, fragment in (("cam[4:2]", "selects no position"), ("cam[a:b]", "is not a camera set"),
                          ("cam[]", "empty position"), ("ca m", "is not a camera set")):
        with pytest.raises(InputError, match=fragment.replace("[", r"\[")):
            select.parse_camera_set(bad)
    with pytest.raises(InputError, match="has positions 0-9"):
        select.shots_for("cam", select.parse_camera_sets("cam[8:12]"), info)
    with pytest.raises(InputError, match="records no camera positions"):
        select.shots_for("cam", select.parse_camera_sets("cam[0:4]"), None)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 17, 2**31 - 1])
def test_split_seeds_are_disjoint_and_reproducible(seed):
    trees = [f"envy_{i:03d}" for i in range(100)]
    train, val = select.split_seed(trees, seed, 10, 0.2)
    assert (len(train), len(val)) == (8, 2) and not set(train) & set(val)
    assert set(train) | set(val) <= set(trees) and train == sorted(train)
    assert (train, val) == select.split_seed(list(reversed(trees)), seed, 10, 0.2)  # order of the input
    train_all, val_all = select.split_seed(trees, seed)
    assert len(val_all) == 20 and sorted(train_all + val_all) == trees


def test_split_seeds_differ_and_bad_arguments():
    trees = [f"t{i}" for i in range(10)]
    draws = {tuple(select.split_seed(trees, s, 10, 0.2)[1]) for s in range(5)}
    assert len(draws) >= 4  # five seeds: (almost) five different validation pairs
    assert select.split_seed(trees, 0, 3, 0.01)[1] and select.split_seed(trees, 0, 3, 0.99)[0]
    for args, fragment in (((trees, 0, 11), "--split-trees: 11 trees asked for"), ((trees, 0, 1), "at least 2"),
                           ((trees, -1), "--split-seed"), ((trees, 0, 5, 1.0), "--val-fraction")):
        with pytest.raises(InputError, match=fragment):
            select.split_seed(*args)


def test_train_config_split_keys():
    pytest.importorskip("torch")
    from orchardgen.train import config as tconfig

    cfg = tconfig.load(ROOT / "configs" / "train_default.toml")
    assert (cfg.split_seed, cfg.split_trees, cfg.val_fraction, cfg.views) == (None, None, 0.2, "all")
    c = tconfig.with_split(cfg, 3, 10, 0.2)
    assert (c.split_seed, c.split_trees) == (3, 10)
    from orchardgen.train.data import frame_options

    assert frame_options(c) == {"views": "all", "view_seed": 0, "materials": None, "all_mask": False,
                                "rig_views": None, "split_seed": 3, "split_trees": 10, "val_fraction": 0.2}
    assert frame_options(replace(cfg, target="all", materials=["bark_brown_02"], rig_views=["l", "r"])) == {
        "views": "all", "view_seed": 0, "materials": ["bark_brown_02"], "all_mask": True, "rig_views": ["l", "r"]}
    for args, fragment in (((None, 10, None), "--split-trees: only with --split-seed"),
                           ((1, None, 1.0), "--val-fraction: must be < 1"), ((-1, None, None), "--split-seed")):
        with pytest.raises(InputError, match=fragment):
            tconfig.with_split(cfg, *args)


# ---------------------------------------------------------------------- the paper's recipes


# ---------------------------------------------------------------------- real renders (Blender)


def test_paper_da2_config_is_the_seeds_fp32_range_and_spur_target():
    from orchardgen.train import config as train_config

    t = train_config.load(ROOT / "configs" / "paper" / "train_da2_vitl.toml")
    # fp32 (no autocast) on GT in [0.001, 20] m as the seed trained; SPUR's target is the whole tree
    assert (t.amp, tuple(t.depth_range), t.target) == (False, (0.001, 20.0), "tree")
