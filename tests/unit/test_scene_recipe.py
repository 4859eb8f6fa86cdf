"""Scene recipes, camera sets and intrinsics, without Blender."""

from dataclasses import replace

import numpy as np
import pytest

from orchardgen import camera
from orchardgen.errors import InputError
from orchardgen.scene import recipe as recipes
from orchardgen.scene.shots import expand
from tests.helpers import ROOT

SCENES = ROOT / "blender_scenes"


def _no_offsets(cs):
    return replace(cs, shots=tuple(replace(s, offset_max=0.0) for s in cs.shots))


def test_k_formula_matches_design_example():
    lens = camera.Lens(28.0, 36.0, 24.0, "AUTO", 1920, 1080)
    K = camera.intrinsics(lens)
    assert K[0, 0] == pytest.approx(1493.333333, abs=1e-5) and K[1, 1] == K[0, 0]
    assert (K[0, 2], K[1, 2]) == (959.5, 539.5)
    portrait = camera.intrinsics(camera.Lens(28.0, 36.0, 24.0, "AUTO", 1080, 1920))
    assert portrait[1, 1] == pytest.approx(28 / 36 * 1920)  # AUTO fits the larger side
    shifted = camera.intrinsics(camera.Lens(28.0, 36.0, 24.0, "AUTO", 1920, 1080, shift_x=0.1, shift_y=-0.05))
    assert shifted[0, 2] == pytest.approx(959.5 - 192.0) and shifted[1, 2] == pytest.approx(539.5 - 96.0)
    vertical = camera.intrinsics(camera.Lens(28.0, 36.0, 24.0, "VERTICAL", 1920, 1080))
    assert vertical[0, 0] == pytest.approx(28 / 24 * 1080)


def test_project_backproject_round_trip():
    c2w = camera.look_at([1.0, -2.0, 1.5], [0.0, 0.0, 1.0])
    assert camera.is_rigid(c2w)
    K = camera.intrinsics(camera.Lens(28.0, 36.0, 24.0, "AUTO", 64, 48))
    depth = np.full((48, 64), 2.0, np.float32)
    pts = camera.backproject(K, c2w, depth)
    uv = camera.project(K, c2w, pts)
    v, u = np.nonzero(depth > 0)
    assert np.allclose(uv, np.stack([u, v], 1), atol=1e-9)
    assert np.allclose(camera.world_to_camera(c2w, pts)[:, 2], 2.0)


def test_shipped_recipes_load():
    d = recipes.load(SCENES / "default.toml")
    assert set(d.camera_sets) >= {"front", "stereo", "box"}
    assert d.camera_sets["box"].box and not d.camera_sets["front"].box
    p = recipes.load(SCENES / "paper.toml")
    assert p.render.resolution == (1920, 1080) and p.intrinsics.lens_mm == 28.0
    views = expand(p.camera_sets["arc"], seed=0)
    assert len(views) == 60
    heights = sorted({round(v.cam2world[2, 3], 3) for v in expand(_no_offsets(p.camera_sets["arc"]), 0)})
    assert heights[0] == 0.85 and heights[-1] == 3.732 and len(heights) == 6  # the seed's linspace(0.85, 3.7323…, 6)
    stereo = expand(p.camera_sets["arc_stereo"], seed=0)
    assert len(stereo) == 120 and {v.view for v in stereo} == {"l", "r"}
    assert all(v.box for v in expand(p.camera_sets["box"], 0))


def test_arc_spans_plus_minus_half_angle_around_trunk_base():
    p = recipes.load(SCENES / "paper.toml")
    views = expand(_no_offsets(p.camera_sets["arc"]), 0)[:10]
    pos = np.array([v.cam2world[:3, 3] for v in views])
    angles = np.degrees(np.arctan2(pos[:, 0], -pos[:, 1]))
    assert np.allclose(angles, np.linspace(-50, 50, 10))
    assert np.allclose(np.hypot(pos[:, 0], pos[:, 1]), 2.5)
    for v in views:  # level view at the trunk axis
        fwd = v.cam2world[:3, 2]
        assert abs(fwd[2]) < 1e-12
        assert np.allclose(np.cross(fwd, -v.cam2world[:3, 3] * [1, 1, 0]), 0, atol=1e-9)
    assert [v.shot for v in views] == list(range(10))


def test_offsets_are_seeded_and_stereo_geometry():
    p = recipes.load(SCENES / "paper.toml")
    a = expand(p.camera_sets["arc_stereo"], seed=1)
    b = expand(p.camera_sets["arc_stereo"], seed=1)
    c = expand(p.camera_sets["arc_stereo"], seed=2)
    assert all(np.array_equal(x.cam2world, y.cam2world) for x, y in zip(a, b))
    assert not np.allclose(a[0].cam2world, c[0].cam2world)
    offsets = [np.linalg.norm(x.cam2world[:3, 3] - y.cam2world[:3, 3]) for x, y in zip(a[::2], c[::2])]
    assert max(offsets) <= 0.7 + 1e-9 and min(offsets) > 0
    left, right = a[0], a[1]
    assert (left.view, right.view) == ("l", "r") and left.shot == right.shot and left.group == right.group
    assert np.allclose(left.cam2world[:3, :3], right.cam2world[:3, :3])
    baseline = right.cam2world[:3, 3] - left.cam2world[:3, 3]
    assert np.linalg.norm(baseline) == pytest.approx(0.24)
    assert np.allclose(baseline / 0.24, left.cam2world[:3, 0])  # along camera-right


def test_multiview_groups():
    p = recipes.load(SCENES / "paper.toml")
    views = expand(p.camera_sets["multiview"], 0)
    assert len(views) == 6 * 5 * 3 * 2
    by_group = {}
    for v in views:
        by_group.setdefault(v.group, []).append(v)
    assert len(by_group) == 30
    g = by_group[0]
    assert [v.view for v in g] == ["0", "1", "2", "3", "4", "5"] and len({v.shot for v in g}) == 3
    assert len({v.frame_id("t.m") for v in views}) == len(views)


def _write(tmp_path, text):
    p = tmp_path / "r.toml"
    p.write_text('schema = "orchardgen.scene/1"\n' + text)
    return p


MINIMAL = '[camera_sets.a]\n[[camera_sets.a.shots]]\ntype = "levels"\nheights = [1.0]\n'


@pytest.mark.parametrize("text,fragment", [
    ("[render]\nsamples = 0\n" + MINIMAL, "render.samples: must be an integer >= 1, got 0"),
    ("[render]\nsampels = 4\n" + MINIMAL, "render.sampels: unknown key"),
    ("[render]\nresolution = [640]\n" + MINIMAL, "render.resolution: must be [width, height]"),
    ("[render]\ndenoise = \"optix\"\n" + MINIMAL, "render.denoise: must be one of none, oidn"),
    ("[tree]\nmaterial = \"oak\"\n" + MINIMAL, "tree.material: must be one of bark_brown"),
    ("[lighting]\npreset = \"noon\"\n" + MINIMAL, "lighting.preset: must be one of overcast, sun, low_light"),
    ("[box]\nsize = [0.07, 0.07]\n" + MINIMAL, "box.size: must have 3 values, got 2"),
    ("[intrinsics]\nlens_mm = \"28\"\n" + MINIMAL, "intrinsics.lens_mm: must be a number, got '28'"),
    ("[neighbours]\ntrees = [\"missing.json\"]\n" + MINIMAL, "neighbours.trees[0]: no such tree file"),
    ("", "camera_sets: the recipe defines no camera set"),
    ('[camera_sets.a]\n[[camera_sets.a.shots]]\ntype = "spiral"\n', "camera_sets.a.shots[0].type: must be one of"),
    ('[camera_sets.a]\n[[camera_sets.a.shots]]\ntype = "arc"\nheights = [1.0]\n',
     "camera_sets.a.shots[0].poses: missing"),
    ('[camera_sets.a]\n[[camera_sets.a.shots]]\ntype = "arc"\nheights = [1.0]\nposes = 3\ndistance = -1\n',
     "camera_sets.a.shots[0].distance: must be > 0.05"),
    ("[render\n", "not valid TOML"),
])
def test_bad_recipe_values(tmp_path, text, fragment):
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as exc:
        recipes.load(path)
    assert str(exc.value).startswith(f"{path}: ") and fragment in str(exc.value), str(exc.value)


def test_wrong_schema(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text('schema = "nope"\n' + MINIMAL)
    with pytest.raises(InputError, match="schema: expected 'orchardgen.scene/1'"):
        recipes.load(p)


def test_tree_anchor_centre_puts_the_middle_of_the_row_extent_at_the_position():
    from orchardgen.scene.job import tree_to_world
    from orchardgen.trees import model

    ufo = model.load(ROOT / "trees" / "ufo_s7_000.json")
    rec = recipes.load(SCENES / "demo.toml")
    assert rec.tree.anchor == "centre"
    m = tree_to_world(rec, ufo)
    pts = np.concatenate([ufo.start, ufo.end]) @ m[:3, :3].T + m[:3, 3]
    assert abs((pts[:, 0].min() + pts[:, 0].max()) / 2) < 0.05
    base = tree_to_world(recipes.load(SCENES / "default.toml"), ufo)
    assert np.allclose(base[:3, 3], 0)  # trunk_base: the trunk base stays at the origin
