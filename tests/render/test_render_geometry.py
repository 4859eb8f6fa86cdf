"""Proof of geometry: depth, labels, K and pose from real Cycles renders agree with the scene.

Each scene is rendered once per test session (one Blender process per scene)."""

import numpy as np
import pytest

from orchardgen import camera, frames, vocab
from orchardgen.trees import model
from tests.helpers import DATA, TINY
from tests.helpers.render import render_jobs, surface_error

pytestmark = pytest.mark.blender

WALL_DISTANCES = {"landscape": 1.7, "portrait": 2.35, "shifted": 0.9, "portrait_shifted": 3.1}
SPHERE = {"center": [0.22, 0.05, 1.12], "radius": 0.08}


@pytest.fixture(scope="session")
def wall_frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("wall")
    # Walls of different frames would hide each other: each camera set's frame gets its own job, with a
    # thin 40 m box whose front face is d metres in front of the camera, facing it.
    results = {}
    for name, d in WALL_DISTANCES.items():
        def one(job, d=d):
            fr = job["frames"][0]
            to_world = np.asarray(fr["cam2world"]) @ np.array(
                [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, d + 0.005], [0, 0, 0, 1.0]])
            job["objects"] = [{"name": "wall", "class_id": 5, "box": [40.0, 40.0, 0.01],
                               "to_world": to_world.tolist(), "material": "grey"}]
            return job
        render_jobs(out / name, DATA / "targets_scene.toml", sets=[name], edit=one)
        results[name] = frames.read(out / name, frames.list_ids(out / name)[0])
    return results


@pytest.fixture(scope="session")
def sphere_frames(tmp_path_factory):
    def edit(job):
        job["objects"] = [{"name": "sphere", "class_id": 4, "sphere": SPHERE, "material": "grey"}]
        return job

    out = render_jobs(tmp_path_factory.mktemp("sphere"), DATA / "targets_scene.toml", edit=edit)
    return {fid: frames.read(out, fid) for fid in frames.list_ids(out)}


@pytest.fixture(scope="session")
def tree_frames(tmp_path_factory):
    out = render_jobs(tmp_path_factory.mktemp("tree"), DATA / "geometry_scene.toml")
    return {fid: frames.read(out, fid) for fid in frames.list_ids(out)}


@pytest.mark.parametrize("name", list(WALL_DISTANCES))
def test_wall_depth_is_planar_distance(wall_frames, name):
    f = wall_frames[name]
    d = WALL_DISTANCES[name]
    assert f["depth"].dtype == np.float32
    assert np.all(f["depth"] > 0)
    assert np.abs(f["depth"].astype(np.float64) - d).max() <= 1e-5
    assert np.all(f["labels"] == 5)


def test_sphere_centroid_matches_projection(sphere_frames):
    assert len(sphere_frames) == 4
    seen = set()
    for fid, f in sphere_frames.items():
        K, c2w = f["K"], f["cam2world"]
        H, W = f["depth"].shape
        seen.add("portrait" if H > W else "landscape")
        v, u = np.nonzero(f["labels"] == 4)
        assert len(u) > 30, fid
        uv = camera.project(K, c2w, np.array([SPHERE["center"]]))[0]
        assert 10 < uv[0] < W - 10 and 10 < uv[1] < H - 10  # off-centre but inside
        err = np.hypot(u.mean() - uv[0], v.mean() - uv[1])
        assert err <= 0.5, (fid, err, uv, (u.mean(), v.mean()))
        # Depth of the sphere pixels: back-projected points lie on the sphere.
        pts = camera.backproject(K, c2w, f["depth"], f["labels"] == 4)
        r = np.linalg.norm(pts - SPHERE["center"], axis=1)
        assert np.median(np.abs(r - SPHERE["radius"])) < 5e-4
    assert seen == {"portrait", "landscape"}
    shifts = {tuple(f["meta"]["camera_params"][k] for k in ("shift_x", "shift_y")) for f in sphere_frames.values()}
    assert len(shifts) == 3  # none, and two different principal-point shifts


def test_k_is_derived_from_the_camera(sphere_frames):
    for f in sphere_frames.values():
        lens = camera.Lens(**f["meta"]["camera_params"])
        assert np.allclose(f["K"], camera.intrinsics(lens))
        assert camera.is_rigid(f["cam2world"])
        if lens.shift_x == 0 and lens.shift_y == 0:
            W, H = lens.width, lens.height
            assert f["K"][0, 2] == (W - 1) / 2 and f["K"][1, 2] == (H - 1) / 2


def test_tree_pixels_lie_on_their_cylinders(tree_frames):
    tree = model.load(TINY)
    errors = {k: [] for k in ("trunk", "branch", "spur")}
    for fid, f in tree_frames.items():
        t2w = np.asarray(f["meta"]["tree_to_world"])
        for kind, code in (("trunk", 1), ("branch", 2), ("spur", 3)):
            pts = camera.backproject(f["K"], f["cam2world"], f["depth"], f["labels"] == code)
            if len(pts):
                errors[kind].append(surface_error(pts, tree, np.flatnonzero(tree.kind == code), t2w))
    allerr = np.concatenate([np.concatenate(v) for v in errors.values()])
    assert all(len(v) for v in errors.values())  # every kind was seen
    assert len(allerr) > 2000
    assert np.median(allerr) <= 0.5e-3, np.median(allerr)
    assert np.percentile(allerr, 99) <= 3e-3, np.percentile(allerr, 99)


def test_tree_mask_is_exactly_trunk_branch_spur(tree_frames):
    for f in tree_frames.values():
        labels = f["labels"]
        assert set(np.unique(labels)) <= set(vocab.LABELS.values())
        assert np.array_equal(frames.mask(labels, "tree"), (labels == 1) | (labels == 2) | (labels == 3))
        # No depth where nothing was hit, and depth everywhere something was.
        assert np.array_equal(f["depth"] > 0, labels > 0)
