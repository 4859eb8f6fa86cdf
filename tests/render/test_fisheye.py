"""Fisheye cameras: Cycles' projection reproduced exactly, range depth, OpenCV conversion."""

import json
import math

import cv2
import numpy as np
import pytest

from orchardgen import fisheye, frames
from orchardgen.trees import model
from tests.helpers import DATA, TINY
from tests.helpers.render import render_jobs

RECIPE = DATA / "fisheye_scene.toml"


def _lens(f):
    m = dict(f["meta"]["camera_params"])
    m["k"] = tuple(m["k"])
    return fisheye.FisheyeLens(**m)


@pytest.fixture(scope="session")
def sphere_frames(tmp_path_factory):
    """Each fisheye camera inside a 3 m sphere centred on it."""
    out = tmp_path_factory.mktemp("fisheye_sphere")
    res = {}
    for name in ("equidistant", "equisolid", "polynomial"):
        def edit(job):
            c = np.asarray(job["frames"][0]["cam2world"])[:3, 3].tolist()
            job["objects"] = [{"name": "dome", "class_id": 5, "sphere": {"center": c, "radius": 3.0, "rings": 384,
                                                                          "segments": 768}, "material": "grey"}]
            return job
        d = render_jobs(out / name, RECIPE, sets=[name], edit=edit)
        res[name] = frames.read(d, frames.list_ids(d)[0])
    return res


@pytest.mark.blender
@pytest.mark.parametrize("name", ["equidistant", "equisolid", "polynomial"])
def test_sphere_around_the_camera_reads_its_radius(sphere_frames, name):
    f = sphere_frames[name]
    lens = _lens(f)
    _, ok = fisheye.pixel_rays(lens)
    d = f["depth"]
    assert f["meta"]["depth_kind"] == "range" and f["meta"]["camera_model"] == lens.model
    assert np.all(d[ok] > 0)
    # Flat mesh facets sit inside the true sphere by at most R(1 − cos(π/768)) ≈ 0.03 mm.
    assert np.abs(d[ok].astype(np.float64) - 3.0).max() < 2e-4
    edge = ~ok
    if edge.any():
        assert (d[edge] == 0).mean() > 0.99  # outside the field of view nothing is seen


@pytest.mark.blender
def test_ball_projects_to_its_label_centroid(tmp_path):
    for name in ("equidistant", "equisolid", "polynomial"):
        from orchardgen.scene import recipe as recipes
        from orchardgen.scene.shots import expand

        cs = recipes.load(RECIPE).camera_sets[name]
        v = expand(cs, 0)[0]
        # A ball 35° off axis, 1.2 m away.
        t, p = math.radians(35), math.radians(40)
        ray = np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])
        centre = v.cam2world[:3, :3] @ (1.2 * ray) + v.cam2world[:3, 3]

        def edit(job, centre=centre):
            job["objects"] = [{"name": "ball", "class_id": 4, "sphere": {"center": centre.tolist(), "radius": 0.08},
                               "material": "grey"}]
            return job
        d = render_jobs(tmp_path / name, RECIPE, sets=[name], edit=edit)
        f = frames.read(d, frames.list_ids(d)[0])
        lens = _lens(f)
        yy, xx = np.nonzero(f["labels"] == 4)
        assert len(xx) > 20
        uv, _ = fisheye.project(lens, ((centre - f["cam2world"][:3, 3]) @ f["cam2world"][:3, :3])[None])
        err = math.hypot(xx.mean() - uv[0, 0], yy.mean() - uv[0, 1])
        assert err <= 0.5, (name, err)


@pytest.mark.blender
def test_tree_pixels_lie_on_their_cylinders(tmp_path):
    from tests.helpers.render import surface_error

    d = render_jobs(tmp_path / "tree", RECIPE)
    tree = model.load(TINY)
    errs = []
    for fid in frames.list_ids(d):
        f = frames.read(d, fid)
        lens = _lens(f)
        t2w = np.asarray(f["meta"]["tree_to_world"])
        for code in (1, 2, 3):
            pts = fisheye.backproject(lens, f["cam2world"], f["depth"], f["labels"] == code)
            if len(pts):
                errs.append(surface_error(pts, tree, np.flatnonzero(tree.kind == code), t2w))
    e = np.concatenate(errs)
    assert len(e) > 500
    assert np.median(e) <= 0.5e-3 and np.percentile(e, 99) <= 3e-3, (np.median(e), np.percentile(e, 99))


@pytest.mark.blender
def test_fisheye_frames_in_a_dataset(tmp_path):
    """Fisheye camera sets go through the dataset pipeline: shards carry the lens and range depth."""
    from tests.helpers import run_process

    recipe = tmp_path / "fish_dataset.toml"
    recipe.write_text(f'''schema = "orchardgen.dataset/1"
scene = "{RECIPE}"
camera_sets = ["equisolid"]
[trees]
generate = [{{arch = "tiny", count = 2, seed = 1}}]
[split]
fractions = {{train = 0.5, val = 0.5}}
''')
    out = tmp_path / "data"
    res = run_process("dataset", "build", recipe, "--out", out)
    assert res.returncode == 0, res.stderr
    assert run_process("dataset", "validate", out).returncode == 0
    from orchardgen import dataset

    f = next(dataset.open(out).frames())
    assert f["camera_model"] == "fisheye_equisolid" and f["depth_kind"] == "range"
    assert f["camera_params"]["lens_mm"] == pytest.approx(9.0)
    lens = fisheye.FisheyeLens(**{**f["camera_params"], "k": tuple(f["camera_params"]["k"])})
    pts = fisheye.backproject(lens, f["cam2world"], f["depth"], f["labels"] > 0)
    assert len(pts) and np.all(np.isfinite(pts))
    # The reader gives planar z on request: the camera-frame z of the back-projected points.
    g = next(dataset.open(out).frames(depth_kind="planar"))
    m = (f["labels"] > 0) & (f["depth"] > 0)
    z = ((pts - f["cam2world"][:3, 3]) @ f["cam2world"][:3, :3])[:, 2]
    assert g["depth_kind"] == "planar" and np.allclose(g["depth"][m], z, atol=1e-5)
    h = next(dataset.open(out).frames(depth_kind="range"))
    assert np.array_equal(h["depth"], f["depth"])
    res = run_process("dataset", "export", out, "--out", tmp_path / "exp")
    assert res.returncode == 0
    index = json.loads((tmp_path / "exp" / "index.json").read_text())
    assert {f["depth_kind"] for f in index["frames"]} == {"range"}
    res = run_process("dataset", "preview", out, "--out", tmp_path / "pv")
    assert res.returncode == 0 and (tmp_path / "pv" / "index.html").is_file()
    res = run_process("dataset", "rectify", out, "--out", tmp_path / "rect", "--fov-deg", "100")
    assert res.returncode == 0, res.stderr
    ids = frames.list_ids(tmp_path / "rect")
    r = frames.read(tmp_path / "rect", ids[0])
    assert len(ids) == 2 and r["meta"]["depth_kind"] == "planar" and r["meta"]["camera_model"] == "pinhole"
    assert r["K"][0, 0] == pytest.approx((r["depth"].shape[1] / 2) / math.tan(math.radians(50)))


@pytest.mark.blender
def test_rectified_views_back_project_like_pinhole_frames(tmp_path):
    from orchardgen import camera
    from orchardgen.rectify import pinhole_K, rectify
    from tests.helpers.render import surface_error

    d = render_jobs(tmp_path / "tree", RECIPE, sets=["equisolid_hd"])
    tree = model.load(TINY)
    errs = []
    for fid in frames.list_ids(d):
        f = frames.read(d, fid)
        lens = _lens(f)
        K = pinhole_K(320, 240, 100.0)
        rgb, depth, labels = rectify(lens, f["rgb"], f["depth"], f["labels"], K, 320, 240)
        assert rgb.shape == (240, 320, 3) and set(np.unique(labels)) <= set(np.unique(f["labels"]))
        t2w = np.asarray(f["meta"]["tree_to_world"])
        for code in (1, 2, 3):
            # Away from silhouettes (1 px in), where one surface lies under each resampled pixel.
            inner = cv2.erode((labels == code).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            pts = camera.backproject(K, f["cam2world"], depth, inner)
            if len(pts):
                errs.append(surface_error(pts, tree, np.flatnonzero(tree.kind == code), t2w))
    e = np.concatenate(errs)
    assert len(e) > 300
    assert np.median(e) <= 0.5e-3 and np.percentile(e, 90) <= 3e-3, (np.median(e), np.percentile(e, 90))
