"""`orchardgen scene render` as a user runs it: determinism, seeds, box sets, stereo, previews, bad input."""

import json

import numpy as np
import pytest

from orchardgen import frames
from tests.helpers import DATA, TINY, run_process

RECIPE = DATA / "small_scene.toml"


def _render(out, *extra):
    res = run_process("scene", "render", "--recipe", RECIPE, "--tree", TINY, "--out", out, *extra)
    assert res.returncode == 0, res.stderr
    return {fid: frames.read(out, fid) for fid in frames.list_ids(out)}


@pytest.fixture(scope="session")
def renders(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    return {
        "a": _render(base / "a", "--preview"),
        "b": _render(base / "b"),
        "seed7": _render(base / "seed7", "--seed", "7", "--camera-set", "front"),
        "dir_a": base / "a",
    }


pytestmark = pytest.mark.blender


def test_frame_files_and_metadata(renders):
    fa = renders["a"]
    ids = sorted(fa)
    assert ids == sorted([
        "tiny_s0_000.bark_brown.front.0000.c", "tiny_s0_000.bark_brown.front.0001.c",
        "tiny_s0_000.bark_brown.box_stereo.0000.l", "tiny_s0_000.bark_brown.box_stereo.0000.r"])
    d = renders["dir_a"]
    for fid in ids:
        for suffix in (".rgb.png", ".depth.exr", ".labels.png", ".json", ".preview.png"):
            assert (d / f"{fid}{suffix}").is_file()
        m = fa[fid]["meta"]
        for key in ("frame_id", "camera_set", "shot", "view", "K", "cam2world", "tree_to_world", "group_id",
                    "box_present", "box_to_world", "seed", "width", "height", "versions", "conventions"):
            assert key in m, key
        assert fa[fid]["rgb"].shape == (120, 160, 3) and fa[fid]["labels"].dtype == np.uint8
        assert m["versions"]["bpy"].startswith(("5.0", "4.2"))
    assert not list(d.glob(".*"))  # no temp files or job files left behind


def test_same_seed_is_bit_identical(renders):
    for fid, f in renders["a"].items():
        g = renders["b"][fid]
        assert np.array_equal(f["rgb"], g["rgb"]), fid
        assert np.array_equal(f["depth"], g["depth"]) and np.array_equal(f["labels"], g["labels"])
        assert f["meta"]["cam2world"] == g["meta"]["cam2world"]


def test_different_seed_changes_offsets(renders):
    for fid, f in renders["seed7"].items():
        g = renders["a"][fid]
        assert not np.allclose(f["cam2world"][:3, 3], g["cam2world"][:3, 3])
        assert not np.array_equal(f["depth"], g["depth"])


def test_box_only_in_box_sets(renders):
    for fid, f in renders["a"].items():
        box_pixels = f["labels"] == 4
        if f["meta"]["camera_set"] == "box_stereo":
            assert f["meta"]["box_present"] and box_pixels.sum() > 100
            # The face looks at the camera 0.30 m away: planar depth of its pixels is exactly 0.30 m.
            assert np.median(f["depth"][box_pixels]) == pytest.approx(0.30, abs=1e-5)
            assert f["meta"]["box_size"] == [0.07, 0.07, 0.15]
            assert np.asarray(f["meta"]["box_to_world"]).shape == (4, 4)
            # Offset down and left in the frame.
            v, u = np.nonzero(box_pixels)
            assert u.mean() < 80 and v.mean() > 60
        else:
            assert not f["meta"]["box_present"] and f["meta"]["box_to_world"] is None
            assert not box_pixels.any()


def test_stereo_pair(renders):
    l = renders["a"]["tiny_s0_000.bark_brown.box_stereo.0000.l"]
    r = renders["a"]["tiny_s0_000.bark_brown.box_stereo.0000.r"]
    assert l["meta"]["group_id"] == r["meta"]["group_id"]
    base = r["cam2world"][:3, 3] - l["cam2world"][:3, 3]
    assert np.linalg.norm(base) == pytest.approx(0.24, abs=1e-6)
    assert np.dot(base, l["cam2world"][:3, 0]) == pytest.approx(0.24, abs=1e-6)


def test_gt_only_depth_and_labels_match_full_render(tmp_path, renders):
    out = tmp_path / "gt"
    res = run_process("scene", "render", "--recipe", RECIPE, "--tree", TINY, "--out", out, "--gt-only",
                      "--camera-set", "front")
    assert res.returncode == 0, res.stderr
    for fid in frames.list_ids(out):
        g = frames.read(out, fid)
        f = renders["a"][fid]
        assert g["meta"]["render"]["samples"] == 1 and g["meta"]["render"]["gt_only"]
        assert np.array_equal(g["labels"], f["labels"])
        assert np.abs(g["depth"] - f["depth"]).max() <= 1e-6


@pytest.mark.parametrize("args,fragment", [
    (["--camera-set", "nope"], "--camera-set: "),
    (["--resolution", "640by360"], "--resolution: must be WIDTHxHEIGHT"),
    (["--material", "oak"], "--material: must be one of"),
    (["--texture-dir", "/nonexistent/textures"], "--texture-dir: /nonexistent/textures: no such directory"),
])
def test_bad_render_options(tmp_path, args, fragment):
    out = tmp_path / "out"
    res = run_process("scene", "render", "--recipe", RECIPE, "--tree", TINY, "--out", out, *args)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and fragment in res.stderr and "Traceback" not in res.stderr
    assert not out.exists()


def test_bad_recipe_and_tree(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(RECIPE.read_text().replace("samples = 4", "samples = -4"))
    out = tmp_path / "out"
    res = run_process("scene", "render", "--recipe", bad, "--tree", TINY, "--out", out)
    assert res.returncode == 2 and f"{bad}: render.samples: must be an integer >= 1, got -4" in res.stderr
    res = run_process("scene", "render", "--recipe", RECIPE, "--tree", tmp_path / "missing.json", "--out", out)
    assert res.returncode == 2 and "missing.json: no such file" in res.stderr
    assert not out.exists()


def test_texture_dir_needs_colour_and_normal(tmp_path):
    tex = tmp_path / "tex"
    tex.mkdir()
    (tex / "bark_color.png").write_bytes(b"")
    res = run_process("scene", "render", "--recipe", RECIPE, "--tree", TINY, "--out", tmp_path / "o", "--texture-dir", tex)
    assert res.returncode == 2 and "no normal-map image" in res.stderr


def test_user_textures_render(tmp_path):
    import cv2

    tex = tmp_path / "mybark"
    tex.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tex / "bark_diffuse.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    normal = np.zeros((64, 64, 3), np.uint8)
    normal[:] = (255, 128, 128)  # BGR of (128, 128, 255): a flat normal map
    cv2.imwrite(str(tex / "bark_normal.png"), normal)
    out = tmp_path / "o"
    res = run_process("scene", "render", "--recipe", RECIPE, "--tree", TINY, "--out", out, "--texture-dir", tex,
                      "--camera-set", "front", "--samples", "1")
    assert res.returncode == 0, res.stderr
    ids = frames.list_ids(out)
    assert ids and all(".mybark." in i for i in ids)
    assert json.loads((out / f"{ids[0]}.json").read_text())["material"] == "mybark"


def test_neighbours_and_trellis_are_labelled_apart_from_the_tree(renders):
    seen = set()
    for f in renders["a"].values():
        seen |= set(np.unique(f["labels"]).tolist())
    assert {1, 2, 3, 5, 6, 7} <= seen  # tree kinds, ground, posts/wires, the neighbouring tree
