"""``dataset rectify`` carries the pruning ground truth (issue 18) into the pinhole views of fisheye frames.

One Blender process renders the tiny tree from two close fisheye cameras (tests/data/rectify_scene.toml, 200×150,
equisolid 180°), packed here into a dataset (one shard, split val) and rectified through the CLI: the part ids,
cylinder ids and radii follow the labels pixel for pixel, the parts table's cut points are re-projected through the
new K (and re-tested for visibility against the rectified depth), and every other shard column is carried or
recomputed, so a shard made of the rectified frames validates.
"""


import cv2
import numpy as np
import pytest

from orchardgen import camera, frames
from orchardgen.trees import model
from tests.helpers import DATA, TINY
from tests.helpers.render import pack_frames, render_jobs

pytestmark = pytest.mark.blender

KIND_CODE = {"trunk": 1, "branch": 2, "spur": 3}
TREE_FIELDS = ("id", "part", "kind", "parent", "cut_point_world", "base_diameter", "length")


@pytest.fixture(scope="session")
def fish_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("rectify_parts")
    src = render_jobs(root / "frames", DATA / "rectify_scene.toml")
    return pack_frames(src, root / "data", "fish")


@pytest.fixture(scope="session")
def rectified(fish_dataset, tmp_path_factory):
    """The fisheye dataset rectified at 90° (the source's size) and at 50° (320×240: some cut points outside)."""
    from tests.helpers import run_process

    from orchardgen import dataset

    out = {}
    for fov, size in ((90, ()), (50, ("--width", 320, "--height", 240))):
        d = tmp_path_factory.mktemp(f"rect{fov}")
        res = run_process("dataset", "rectify", fish_dataset, "--out", d, "--fov-deg", fov, *size)
        assert res.returncode == 0, res.stderr
        out[fov] = {fid: frames.read(d, fid) for fid in frames.list_ids(d)}
    src = {f["frame_id"]: f for f in dataset.open(fish_dataset).frames()}
    return src, out


def _closed_distance(points, a, b, r0, r1):
    """Distance of points to their own closed frustum (row-wise), and the frustum's radius at their axial position."""
    ab = b - a
    L = np.linalg.norm(ab, axis=1)
    u = ab / L[:, None]
    s = np.einsum("nk,nk->n", points - a, u)
    radial = np.linalg.norm(points - a - s[:, None] * u, axis=1)
    r = r0 + np.clip(s / L, 0, 1) * (r1 - r0)
    side = np.hypot(radial - r, np.maximum(0, np.maximum(-s, s - L)))
    cap = np.where(radial <= r, np.minimum(np.abs(s), np.abs(s - L)), np.inf)
    return np.minimum(side, cap), r


def test_rectified_part_pixels_agree_with_labels(rectified):
    src, out = rectified
    tree = model.load(TINY)
    names = np.array(tree.part)
    errors, radius_err, n_tree = [], [], 0
    for views in out.values():
        assert len(views) == len(src) == 2
        for fid, r in views.items():
            f = src[r["meta"]["rectified_from"]["frame_id"]]
            lab, pid, cid, rad = r["labels"], r["part_ids"], r["cylinder_ids"], r["radius"]
            assert pid.dtype == np.int32 and cid.dtype == np.int32 and rad.dtype == np.float32
            assert pid.shape == lab.shape == r["depth"].shape
            tree_px = np.isin(lab, (1, 2, 3))
            n_tree += int(tree_px.sum())
            assert np.array_equal(pid > 0, tree_px) and np.array_equal(cid > 0, tree_px) and np.array_equal(rad > 0, tree_px)
            table = r["parts"]
            kinds = np.array([0] + [KIND_CODE[p["kind"]] for p in table])
            assert np.array_equal(kinds[pid[tree_px]], lab[tree_px]), fid  # 100 % of the tree pixels
            rows = cid[tree_px] - 1
            part_names = np.array([""] + [p["part"] for p in table])
            assert np.array_equal(names[rows], part_names[pid[tree_px]]) and np.array_equal(tree.kind[rows], lab[tree_px])
            assert set(np.unique(rad)) <= set(np.unique(f["radius"]))  # nearest: never a blend of two radii
            # Away from silhouettes the rectified depth puts each part pixel on its own cylinder.
            inner = cv2.erode(tree_px.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            t2w = np.asarray(r["meta"]["tree_to_world"])
            pts = camera.backproject(r["K"], r["cam2world"], r["depth"], inner)
            local = (pts - t2w[:3, 3]) @ t2w[:3, :3]
            k = cid[inner] - 1
            d, rr = _closed_distance(local, tree.start[k], tree.end[k], tree.radius_start[k], tree.radius_end[k])
            errors.append(d)
            radius_err.append(np.abs(rad[inner] - rr))
    e, re = np.concatenate(errors), np.concatenate(radius_err)
    print(f"\nrectified part pixels: {n_tree} tree pixels; inner pixels to their own cylinder median"
          f" {1000 * np.median(e):.3f} mm, p90 {1000 * np.percentile(e, 90):.3f} mm; radius vs the cylinder's"
          f" at the point: median {1000 * np.median(re):.4f} mm, max {1000 * re.max():.4f} mm")
    assert n_tree > 1000 and len(e) > 300
    assert np.median(e) <= 0.5e-3 and np.percentile(e, 90) <= 3e-3
    # Each pixel keeps its source pixel's radius: off the cylinder's radius at the rectified point by at most the
    # taper over the distance between the two pixels' surface points (a fraction of a millimetre).
    assert np.median(re) <= 5e-5 and re.max() <= 5e-4


def test_rectified_cut_points_reproject_through_the_new_K(rectified):
    src, out = rectified
    visible = outside = hidden = 0
    worst = 0.0
    for views in out.values():
        for fid, r in views.items():
            f = src[r["meta"]["rectified_from"]["frame_id"]]
            H, W = r["depth"].shape
            K, c2w = r["K"], r["cam2world"]
            assert np.allclose(c2w, f["cam2world"])  # the fisheye's pose
            table = r["parts"]
            assert [{k: p[k] for k in TREE_FIELDS} for p in table] == [{k: p[k] for k in TREE_FIELDS} for p in f["parts"]]
            assert [p["pixels"] for p in table] == np.bincount(r["part_ids"].ravel(), minlength=len(table) + 1)[1:].tolist()
            for p in table:
                if p["cut_point_world"] is None:
                    assert p["cut_point_px"] is None and not p["cut_visible"]
                    continue
                pc = (np.asarray(p["cut_point_world"]) - c2w[:3, 3]) @ c2w[:3, :3]
                assert p["cut_point_depth"] == pytest.approx(pc[2], abs=1e-6)
                uv = (K @ pc)[:2] / pc[2]
                inside = pc[2] > 0 and -0.5 <= uv[0] < W - 0.5 and -0.5 <= uv[1] < H - 0.5
                if not inside:
                    outside += 1
                    assert not p["cut_visible"], (fid, p["id"])
                elif not p["cut_visible"]:
                    hidden += 1  # in the frame, but behind another part or on the parent's far side
                if p["cut_visible"]:
                    visible += 1
                    err = float(np.hypot(*(np.asarray(p["cut_point_px"]) - uv)))
                    worst = max(worst, err)
                    assert err <= 0.5, (fid, p["id"], err)
                    # depth-consistent with the rectified depth at its pixel, which shows the part or its parent
                    iu, iv = int(np.floor(uv[0] + 0.5)), int(np.floor(uv[1] + 0.5))
                    assert r["part_ids"][iv, iu] in (p["id"], p["parent"])
                    tol = 2 * p["base_diameter"] + 2 * pc[2] / K[0, 0] + 0.002
                    assert abs(r["depth"][iv, iu] - pc[2]) <= tol
    print(f"\nrectified cut points: {visible} visible (worst {worst:.4f} px off the projection), {hidden} hidden,"
          f" {outside} outside the frame")
    assert visible >= 4 and hidden >= 1 and outside >= 1


def test_rectified_frames_make_a_valid_shard_with_every_column(rectified, tmp_path):
    """Packed into a shard, the rectified frames validate, and every column the fisheye rows filled is filled:
    carried unchanged where it does not depend on the lens."""
    from orchardgen import dataset
    from orchardgen.dataset import columns
    from orchardgen.dataset.validate import validate

    src, out = rectified
    d = tmp_path / "files"
    for fid, r in out[90].items():
        instances = {k: r[k] for k in ("part_ids", "cylinder_ids", "radius")}
        frames.write(d, fid, r["rgb"], r["depth"], r["labels"], r["meta"], instances)
    data = pack_frames(d, tmp_path / "data", "fish")
    assert validate(data) == []
    carried = ("tree_id", "split", "material", "camera_set", "shot", "view", "group_id", "cam2world",
               "tree_to_world", "box_present", "box_to_world", "seed")
    n = 0
    for g in dataset.open(data).frames():
        f = src[g["meta"]["rectified_from"]["frame_id"]]
        assert g["frame_id"] == f["frame_id"] + ".rect" == g["meta"]["frame_id"]
        for c in columns.COLUMNS:
            if c.variant_of is None:
                for name in c.decoded:
                    assert (f.get(name) is None) == (g.get(name) is None), name
        for k in carried:
            assert np.array_equal(np.asarray(f[k], dtype=object), np.asarray(g[k], dtype=object)), k
        assert (g["camera_model"], g["depth_kind"]) == ("pinhole", "planar")
        assert g["camera_params"] == {"K": g["K"].tolist(), "width": 200, "height": 150}
        assert "lens" not in g["meta"] and g["meta"]["rectified_from"]["camera_params"]["model"] == "fisheye_equisolid"
        n += 1
    assert n == 2
