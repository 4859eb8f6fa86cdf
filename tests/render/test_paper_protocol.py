"""The paper's scene and protocol (issue 16): the lean, offsets, box, camera-set families, trunk-only renders,
camera-set selectors with position ranges, seeded tree splits, one view per rig, the paper's recipes.

Here: the tests of it that render with Blender (themselves or through a rendering fixture); the rest is in tests/unit/test_paper_protocol.py.
"""

import math

import numpy as np
import pytest

from orchardgen import camera, frames
from orchardgen.trees import model
from tests.helpers import TINY
from tests.helpers.render import render_jobs
from tests.helpers.scenes import _scene

TILT = 17.143


# ---------------------------------------------------------------------- the scene, without Blender


# ---------------------------------------------------------------------- selectors and seeded splits


# ---------------------------------------------------------------------- the paper's recipes


# ---------------------------------------------------------------------- real renders (Blender)


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    """The tiny tree, leaning, rendered whole and trunk-only (one Blender process each)."""
    tmp = tmp_path_factory.mktemp("paper")
    out = {}
    for name, kinds, sets in (("full", ["trunk", "branch", "spur"], None), ("trunk", ["trunk"], ["front", "oblique"])):
        d = render_jobs(tmp / name, _scene(tmp, name, kinds), sets=sets)
        out[name] = {fid.split(".", 2)[2]: frames.read(d, fid) for fid in frames.list_ids(d)}
    return out


@pytest.mark.blender
def test_lean_trunk_depth_falls_with_height(renders):
    f = renders["full"]["front.0000.c"]
    K, c2w, depth, labels = f["K"], f["cam2world"], f["depth"], f["labels"]
    assert np.allclose(c2w[:3, 2], [0, 1, 0], atol=1e-6)  # level, facing +y
    t2w = np.asarray(f["meta"]["tree_to_world"])
    tree = model.load(TINY)
    trunk = tree.kind == model.KINDS["trunk"]
    ends = np.concatenate([tree.start[trunk], tree.end[trunk][-1:]])
    axis = ends @ t2w[:3, :3].T + t2w[:3, 3]  # the trunk axis in the world, bottom to top
    # Per image row, the nearest trunk pixel and its height; planar depth = y - y_camera for this camera.
    rows, zs, ds = [], [], []
    for v in np.unique(np.nonzero(labels == 1)[0]):
        cols = np.nonzero(labels[v] == 1)[0]
        u = cols[np.argmin(depth[v, cols])]
        m = np.zeros_like(labels, bool)
        m[v, u] = True
        p = camera.backproject(K, c2w, depth, m)[0]
        rows.append(v), zs.append(p[2]), ds.append(depth[v, u])
    zs, ds = np.array(zs), np.array(ds)
    sel = (zs > 0.1) & (zs < 1.1)
    assert sel.sum() > 60
    slope = np.polyfit(zs[sel], ds[sel], 1)[0]
    # Expected: the axis's run towards the camera per metre of height (the lean, plus the tree's own bend),
    # less the taper of the radius seen along the lean.
    axis_slope = np.polyfit(axis[:, 2], axis[:, 1], 1)[0]
    taper = np.polyfit(ends[:-1, 2], tree.radius_start[trunk], 1)[0] / math.cos(math.radians(TILT))
    assert axis_slope == pytest.approx(-math.tan(math.radians(TILT)), abs=0.06)
    assert slope == pytest.approx(axis_slope - taper, abs=0.015), (slope, axis_slope, taper)
    # and the depth itself: the nearest surface at each height is the axis's depth less the radius
    y_axis = np.interp(zs[sel], axis[:, 2], axis[:, 1])
    r = np.interp(zs[sel], axis[:, 2], np.append(tree.radius_start[trunk], tree.radius_end[trunk][-1]))
    expect = y_axis - c2w[1, 3] - r / math.cos(math.radians(TILT))
    assert np.median(np.abs(ds[sel] - expect)) < 0.004


@pytest.mark.blender
def test_rendered_box_centre_and_offsets(renders):
    f = renders["full"]["boxed.0000.c"]
    H, W = f["labels"].shape
    box = np.asarray(f["meta"]["box_to_world"])
    face = box @ [0.0, 0.0, -0.075, 1.0]
    uv = camera.project(f["K"], f["cam2world"], face[None, :3])[0]
    assert np.hypot(uv[0] - 0.444 * (W - 1), uv[1] - 0.650 * (H - 1)) < 1.0
    u, v = int(round(uv[0])), int(round(uv[1]))
    assert f["labels"][v, u] == 4 and f["depth"][v, u] == pytest.approx(0.30, abs=1e-4)
    assert f["cam2world"][2, 2] == pytest.approx(-math.sin(math.radians(1.8)), abs=1e-6)
    # Offsets away from the tree, shared by the heights of a position (poses read back from Blender).
    ob = {k: f for k, f in renders["full"].items() if k.startswith("oblique") and k.endswith(".c")}
    assert len(ob) == 6
    for shot in range(3):
        low, high = ob[f"oblique.{shot:04d}.c"]["cam2world"], ob[f"oblique.{shot + 3:04d}.c"]["cam2world"]
        assert np.allclose(low[:2, 3], high[:2, 3], atol=1e-5) and np.hypot(*low[:2, 3]) >= 1.6 - 1e-5
        assert ob[f"oblique.{shot:04d}.c"]["meta"]["position"] == shot


@pytest.mark.blender
def test_rendered_row_normal_offsets_are_not_re_aimed(renders):
    # The seed's offsets: along -y here (its world +y), the camera keeping the nominal pose's rotation.
    for shot, angle in ((0, -40.0), (1, 40.0)):
        f = renders["full"][f"normal.{shot:04d}.c"]
        a = math.radians(angle)
        nominal = np.array([1.6 * math.sin(a), -1.6 * math.cos(a), 0.6])
        c2w = f["cam2world"]
        d = c2w[:3, 3] - nominal
        assert abs(d[0]) < 1e-5 and abs(d[2]) < 1e-5 and -0.3 - 1e-5 <= d[1] < -1e-3
        aim = camera.look_at(nominal, np.array([0.0, 0.0, 0.6]))[:3, :3]
        assert np.allclose(c2w[:3, :3], aim, atol=1e-5)  # still facing the trunk axis from the nominal place
        # so the trunk axis is off the image centre's column: the offset moved the camera sideways too
        uv = camera.project(f["K"], c2w, np.array([[0.0, 0.0, 0.6]]))[0]
        assert abs(uv[0] - (f["K"][0, 2])) > 1.0


@pytest.mark.blender
def test_trunk_only_frames(renders):
    full, trunk = renders["full"], renders["trunk"]
    assert set(trunk) == {k for k in full if not k.startswith(("boxed", "normal"))}
    occluded = 0
    for key, t in trunk.items():
        f = full[key]
        assert t["meta"]["tree_kinds"] == ["trunk"] and f["meta"]["tree_kinds"] == ["trunk", "branch", "spur"]
        assert not np.isin(t["labels"], [2, 3]).any()  # no branch or spur labels
        seen = f["labels"] == 1
        assert seen.sum() > 100
        assert np.all(t["labels"][seen] == 1) and np.array_equal(t["depth"][seen], f["depth"][seen])
        hidden = (t["labels"] == 1) & np.isin(f["labels"], [2, 3])  # trunk behind a branch in the full render
        assert np.all(t["depth"][hidden] >= f["depth"][hidden])
        occluded += int(hidden.sum())
        assert np.array_equal(t["labels"] == 1, seen | hidden)
    assert occluded > 0


