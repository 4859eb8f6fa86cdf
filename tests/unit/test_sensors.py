"""Sensor depth (orchardgen.sensors): presets, passive stereo (SGBM) and time of flight.

* Stereo on textured walls: the pairs are **synthesised exactly** (a multi-octave noise texture on a slanted
  plane, each view's pixels integrated over 3×3 samples through its own camera) rather than rendered, because
  Cycles renders of full-frame textured walls take ≈10 s a frame on the shared 2-core machine; the baseline
  and focal length come from the K and poses given with the views.
* The tiny tree is a real Cycles render of a 0.12 m stereo rig 2.5 m in front of it, with a textured backdrop
  1.5 m behind the tree composited into both views at its exact disparity (an orchard's next row; against the
  plain rendered sky SGBM keeps the spurs, see the README), packed into a dataset and run through the CLI.
"""

import json
import shutil

import cv2
import numpy as np
import pytest

from orchardgen import camera, frames
from orchardgen.errors import InputError
from orchardgen.sensors import presets, stereo, tof
from tests.helpers import TINY, run_process
from tests.helpers.render import render_jobs

W, H = 640, 360
K = np.array([[620.0, 0.0, 330.5], [0.0, 620.0, 175.25], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------ synthetic views

@pytest.fixture(scope="module")
def tex():
    """Multi-octave noise (float32, about 128 ± 40) on a 4 mm grid over 4 m, centred on the plane's origin."""
    rng = np.random.default_rng(0)
    size, out, n, w = 1024, np.zeros((1024, 1024), np.float32), 8, 1.0
    while n <= size:
        out += w * cv2.resize(rng.standard_normal((n, n)).astype(np.float32), (size, size),
                              interpolation=cv2.INTER_CUBIC)
        n, w = n * 2, w * 0.75
    out = (out - out.mean()) / out.std()
    return np.clip(128 + 40 * out, 0, 255).astype(np.float32), 0.004


def plane_view(tex, normal, z0, centre, Km=K, size=(W, H), ss=3):
    """(image, planar depth) of the textured plane through (0, 0, z0) with ``normal`` (left-camera axes) seen by a
    camera at ``centre`` (left-camera axes, same orientation, pinhole ``Km`` without skew); each pixel the mean
    of ss×ss samples."""
    img, texel = tex
    Wd, Hd = size
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    e1 = np.cross([0.0, 1.0, 0.0], n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    C = np.asarray(centre, np.float64)
    fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
    num = float((np.array([0.0, 0.0, z0]) - C) @ n)

    def hit(u, v):  # ray (rx, ry, 1) from C to the plane: texture coordinates and planar depth
        rx, ry = (u - cx) / fx, (v - cy) / fy
        t = num / (rx * n[0] + ry * n[1] + n[2])
        px, py, pz = C[0] + t * rx, C[1] + t * ry, C[2] + t - z0
        return ((px * e1[0] + py * e1[1] + pz * e1[2]) / texel, (px * e2[0] + py * e2[1] + pz * e2[2]) / texel,
                C[2] + t)

    sub = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(Wd)[None, :, None] + sub[None, None, :]).reshape(1, -1)
    v = (np.arange(Hd)[:, None, None] + sub[None, None, :]).reshape(-1, 1)
    tx, ty, _ = hit(u, v)  # (Hd·ss, Wd·ss)
    image = cv2.remap(img, (tx + img.shape[1] / 2).astype(np.float32), (ty + img.shape[0] / 2).astype(np.float32),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
    image = image.reshape(Hd, ss, Wd, ss).mean(axis=(1, 3))
    depth = hit(np.arange(Wd, dtype=np.float64)[None, :], np.arange(Hd, dtype=np.float64)[:, None])[2]
    return image, depth


def rgb(grey):
    g = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def rig(baseline, yaw=0.3):
    """Left and right cam2world of a rectified rig (rotated and placed off the origin: the geometry must come
    from the poses)."""
    R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    left = np.eye(4)
    left[:3, :3], left[:3, 3] = R, [1.0, 2.0, 0.5]
    right = left.copy()
    right[:3, 3] += R[:, 0] * baseline
    return left, right


def wall_pair(tex, z0, baseline, slant_deg=25.0, Km=K):
    n = np.array([np.sin(np.radians(slant_deg)), 0.0, -np.cos(np.radians(slant_deg))])
    left, gt = plane_view(tex, n, z0, [0, 0, 0], Km)
    right, _ = plane_view(tex, n, z0, [baseline, 0, 0], Km)
    return rgb(left), rgb(right), gt


def robust_std(x):
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


# ------------------------------------------------------------------------------------------ presets


def test_presets_document_every_number():
    for name, s in presets.PRESETS.items():
        assert s.name == name
        missing = [f for f in presets.params(s) if f != "type" and f not in presets.SOURCES[name]]
        assert missing == [], (name, missing)
    assert presets.PRESETS["zed2i"].baseline_m == 0.12 and presets.PRESETS["d435"].baseline_m == 0.05
    assert presets.PRESETS["d405"].baseline_m == 0.018


def test_custom_values_from_params_and_toml(tmp_path):
    s = presets.resolve("zed2i", ["block_size=7", "mode=hh", "lr_check=false"])
    assert (s.block_size, s.mode, s.lr_check, s.baseline_m) == (7, "hh", False, 0.12)
    p = tmp_path / "cam.toml"
    p.write_text('[sensor]\npreset = "d435"\nname = "my_d435"\nuniqueness_ratio = 5\n')
    s = presets.resolve(str(p))
    assert (s.name, s.uniqueness_ratio, s.baseline_m) == ("my_d435", 5, 0.05)
    p.write_text('[sensor]\ntype = "tof"\nsigma_ref_m = 0.01\n')
    assert isinstance(presets.resolve(str(p)), presets.TofSensor)
    for bad, words in ((["block_size=4"], "block_size: must be odd"), (["blok_size=5"], "blok_size"),
                       (["p2=1"], "p2: must be >"), (["min_depth_m=-1"], "min_depth_m")):
        with pytest.raises(InputError, match=words):
            presets.resolve("zed2i", bad)
    with pytest.raises(InputError, match="--sensor: must be one of zed2i"):
        presets.resolve("kinect")
    p.write_text('[sensor]\npreset = "zed2i"\ntype = "tof"\n')
    with pytest.raises(InputError, match="cam.toml: sensor.type"):
        presets.resolve(str(p))


def test_noise_is_seeded_per_frame():
    a = presets.frame_rng(0, "t.m.s.0000.l", "zed2i").random(4)
    assert np.array_equal(a, presets.frame_rng(0, "t.m.s.0000.l", "zed2i").random(4))
    assert not np.array_equal(a, presets.frame_rng(0, "t.m.s.0001.l", "zed2i").random(4))
    assert not np.array_equal(a, presets.frame_rng(1, "t.m.s.0000.l", "zed2i").random(4))


# ------------------------------------------------------------------------------------------ stereo


def test_stereo_wall_depth_error_and_spread_grow_as_z_squared(tex):
    """Median error ≤ 1 % at every distance; σ_z ≈ z²·σ_d/(f·b) with one fitted σ_d."""
    s = presets.PRESETS["zed2i"]
    b = 0.12
    left_pose, right_pose = rig(b)
    zs, errs = [], []
    for z0 in (0.8, 1.2, 1.6, 2.0, 2.5, 3.0):
        L, R, gt = wall_pair(tex, z0, b)
        z, info = stereo.measure(L, R, K, left_pose, K, right_pose, s, presets.frame_rng(0, f"wall{z0}", s.name))
        assert info["focal_px"] == 620.0 and abs(info["baseline_m"] - b) < 1e-9
        ok = np.isfinite(z)
        # The leftmost min + num disparities columns (≈ 42 % at 672 px: these 640-px frames are matched at the
        # zed2i's smallest mode) cannot match, as on the real camera; most of the rest must.
        assert info["matched_at"] == [672, 378] and ok.mean() > 0.45, (z0, ok.mean())
        rel = np.median((z[ok] - gt[ok]) / gt[ok])
        assert abs(rel) <= 0.01, (z0, rel)
        zs.append(gt[ok])
        errs.append(z[ok] - gt[ok])
    zs, errs = np.concatenate(zs), np.concatenate(errs)
    edges = np.linspace(0.7, 3.6, 9)
    k, sig = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (zs >= lo) & (zs < hi)
        if m.sum() >= 2000:
            k.append(np.median(zs[m]) ** 2 / (K[0, 0] * b))
            sig.append(robust_std(errs[m]))
    k, sig = np.array(k), np.array(sig)
    sigma_d = float(k @ sig / (k @ k))  # least squares through the origin
    ratio = sig / (k * sigma_d)
    slope = np.polyfit(np.log(np.sqrt(k * K[0, 0] * b)), np.log(sig), 1)[0]
    print(f"\nSGBM (zed2i preset) on synthetic walls 0.64-3.9 m, f 620 px, b 0.12 m: fitted sigma_d = {sigma_d:.3f} px;"
          f" sigma_z / model per depth bin {np.round(ratio, 2).tolist()}; log-log slope {slope:.2f}")
    assert 0.03 < sigma_d < 0.4
    assert np.all((ratio > 0.6) & (ratio < 1.45)), ratio
    assert 1.6 < slope < 2.5, slope


def test_stereo_baseline_and_focal_length_come_from_the_frames(tex, caplog):
    """A 7 cm rig at another focal length (not the zed2i's 12 cm): depth still within 1 %."""
    s = presets.PRESETS["zed2i"]
    K2 = K.copy()
    K2[0, 0] = K2[1, 1] = 540.0
    left_pose, right_pose = rig(0.07, yaw=-1.1)
    L, R, gt = wall_pair(tex, 1.5, 0.07, slant_deg=10, Km=K2)
    z, info = stereo.measure(L, R, K2, left_pose, K2, right_pose, s, presets.frame_rng(0, "w", s.name))
    ok = np.isfinite(z)
    assert abs(info["baseline_m"] - 0.07) < 1e-9 and info["focal_px"] == 540.0
    assert abs(np.median((z[ok] - gt[ok]) / gt[ok])) <= 0.01
    # Rigs that are not rectified are refused with the reason.
    tilted = right_pose.copy()
    c, sn = np.cos(0.01), np.sin(0.01)
    tilted[:3, :3] = right_pose[:3, :3] @ np.array([[c, 0, sn], [0, 1, 0], [-sn, 0, c]])
    for r_pose, K_r, why in ((tilted, K2, "rotated"), (left_pose, K2, "not to the right"),
                             (right_pose, K, "different K")):
        with pytest.raises(ValueError, match=why):
            stereo.measure(L, R, K2, left_pose, K_r, r_pose, s, None)
    swapped_l, swapped_r = right_pose, left_pose
    with pytest.raises(ValueError, match="not to the right"):
        stereo.measure(L, R, K2, swapped_l, K2, swapped_r, s, None)


def test_stereo_noise_is_reproducible(tex):
    s = presets.PRESETS["d435"]
    left_pose, right_pose = rig(0.05)
    L, R, _ = wall_pair(tex, 1.0, 0.05)
    a, _ = stereo.measure(L, R, K, left_pose, K, right_pose, s, presets.frame_rng(0, "f1", s.name))
    b, _ = stereo.measure(L, R, K, left_pose, K, right_pose, s, presets.frame_rng(0, "f1", s.name))
    c, _ = stereo.measure(L, R, K, left_pose, K, right_pose, s, presets.frame_rng(0, "f2", s.name))
    assert np.array_equal(a, b, equal_nan=True)
    assert not np.array_equal(a, c, equal_nan=True)


def test_pairs_of_groups():
    assert stereo.pairs_of_group(["c", "l", "r"]) == [(1, 2)]
    assert stereo.pairs_of_group(["l", "r"]) == [(0, 1)]
    assert stereo.pairs_of_group(["0", "1", "2", "3"]) == [(0, 1), (2, 3)]
    assert stereo.pairs_of_group(["c"]) == []


# ------------------------------------------------------------------------------------------ time of flight


def test_tof_noise_on_a_wall_matches_the_preset():
    s = presets.PRESETS["azure_kinect_nfov"]
    lengths, _ = tof.ray_lengths(K, H, W)
    for z0 in (0.8, 1.5, 2.5, 3.2):  # every ray within the 3.86 m range
        depth = np.full((H, W), z0, np.float32)
        z, info = tof.measure(depth, np.full((H, W, 3), 200, np.uint8), K, s, presets.frame_rng(0, f"w{z0}", s.name))
        assert info["valid_fraction"] == 1.0 and info["flying_pixels"] == 0
        err = ((z - depth) * lengths).ravel()
        want = float(np.sqrt(np.mean(s.sigma(depth * lengths) ** 2)))
        assert abs(err.std() / want - 1) < 0.10, (z0, err.std(), want)
        assert abs(err.mean()) < 3 * want / np.sqrt(err.size) + 1e-6


def test_tof_dropout_on_dark_grazing_and_out_of_range_surfaces():
    s = presets.PRESETS["azure_kinect_nfov"]
    depth = np.full((H, W), 2.0, np.float32)
    image = np.full((H, W, 3), 200, np.uint8)
    image[:, :100] = 4  # very dark
    depth[:, 500:] = 6.0  # beyond the range
    depth[:50] = 0.0  # nothing hit
    # dark grey (linear 0.045): kept facing the camera at 2 m, dropped on a plane seen at ≈86° (grazing:
    # depth growing 4.5 cm a row, under the edge threshold, so it is one surface)
    image[50:, 100:500] = 60
    v = np.arange(50, 80, dtype=np.float32)[:, None]
    depth[50:80, 100:500] = 2.0 + 0.045 * (v - 50)
    z, info = tof.measure(depth, image, K, s, presets.frame_rng(0, "d", s.name))
    ok = np.isfinite(z)
    assert not ok[:, :100].any() and not ok[:50].any()
    assert not ok[:, 501:].any()  # (column 500 may fly: its footprint also sees the 2 m surface)
    assert ok[150:, 120:480].mean() > 0.99
    assert ok[52:78, 120:480].mean() < 0.05  # grazing
    assert info["dropped_range"] > 0 and info["dropped_dark_or_grazing"] > 0


def test_tof_flying_pixels_only_next_to_depth_edges():
    s = presets.PRESETS["azure_kinect_nfov"]
    depth = np.full((H, W), 3.0, np.float32)
    depth[100:250, 200:400] = 1.0  # a box in front of the wall
    depth[300:330, 450:600] = 1.8  # a bar
    z, info = tof.measure(depth, np.full((H, W, 3), 200, np.uint8), K, s, presets.frame_rng(0, "e", s.name))
    lengths, _ = tof.ray_lengths(K, H, W)
    err = np.abs(z - depth) * lengths
    flying = np.isfinite(err) & (err > 6 * s.sigma(depth * lengths))
    jump = np.zeros((H, W), bool)
    for a, b in ((np.s_[:, 1:], np.s_[:, :-1]), (np.s_[1:, :], np.s_[:-1, :])):
        step = np.abs(depth[a] - depth[b]) > s.edge_threshold_m
        jump[a] |= step
        jump[b] |= step
    near = cv2.dilate(jump.astype(np.uint8), np.ones((2 * s.footprint_px + 1,) * 2, np.uint8)) > 0
    assert flying.sum() > 200 and info["flying_pixels"] >= flying.sum()
    assert not (flying & ~near).any()  # within footprint_px of an edge, nowhere else
    between = (z[flying] - depth[flying])  # mixtures lie between the two surfaces
    assert np.all(np.abs(between) < 2.0 + 0.1)


# ------------------------------------------------------------------------------------------ the tiny tree

RIG_SCENE = """schema = "orchardgen.scene/1"
name = "sensor_rig"

[render]
resolution = [960, 540]
samples = 8

[ground]
enabled = false

[trellis]
enabled = false

[camera_sets.rig]
[[camera_sets.rig.shots]]
type = "fixed"
positions = [[0.0, -2.5, 0.62]]
targets = [[0.0, 0.0, 0.62]]
stereo_baseline = 0.12
"""
BACKDROP_Z = 4.0  # planar depth of the backdrop (the tree's trunk is at 2.5 m)


@pytest.fixture(scope="module")
def tree_dataset(tmp_path_factory, tex):
    """A rendered 0.12 m stereo pair of the tiny tree at 2.5 m, a textured backdrop composited behind it, as a
    dataset (one shard, split val)."""
    from orchardgen.dataset import manifest, shard

    root = tmp_path_factory.mktemp("sensor_tree")
    (root / "rig.toml").write_text(RIG_SCENE)
    src = render_jobs(root / "frames", root / "rig.toml", gt_only=False)
    ids = frames.list_ids(src)
    assert [i.rsplit(".", 1)[1] for i in ids] == ["l", "r"]
    comp = root / "composited"
    shutil.copytree(src, comp)
    Kf = frames.read(src, ids[0])["K"]
    for fid, x in zip(ids, (0.0, 0.12)):
        f = frames.read(src, fid)
        back, _ = plane_view(tex, [0, 0, -1.0], BACKDROP_Z, [x, 0, 0], Kf, (f["rgb"].shape[1], f["rgb"].shape[0]))
        back = 60 + 0.5 * (back - 128)  # a darker, lower-contrast row behind
        img = f["rgb"].astype(np.float32)
        sky = f["depth"] <= 0
        img[sky] = back[sky][:, None]
        cv2.imwrite(str(comp / f"{fid}.rgb.png"), np.clip(np.rint(img), 0, 255).astype(np.uint8)[:, :, ::-1])
    data = root / "data"
    task = "tiny_s0_000.bark_brown.rig"
    path = data / "shards" / "val" / "tiny_s0_000" / f"{task}.parquet"
    shard.write(path, (shard.frame_row(comp, fid, "val") for fid in ids), len(ids),
                {"schema": shard.SHARD_SCHEMA, "task": {"task_id": task}})
    shard.write_sidecar(data, {"task_id": task, "index": 0, "split": "val", "tree_id": "tiny_s0_000",
                               "config_hash": "0" * 64, "seed": 0}, len(ids), {})
    entry = {"path": str(path.relative_to(data)), "task_id": task, "tree_id": "tiny_s0_000", "split": "val",
             "material": "bark_brown", "camera_set": "rig", "rows": len(ids), "bytes": path.stat().st_size,
             "sha256": shard.sha256_file(path)}
    (data / "dataset.json").write_text(json.dumps({
        "schema": manifest.MANIFEST_SCHEMA, "name": "sensor_tree", "splits": {"val": ["tiny_s0_000"]},
        "shards": [entry], "totals": {"frames": len(ids), "shards": 1, "trees": 1, "bytes": entry["bytes"]}}))
    return data, ids


def _surface_distance(points, tree, to_world):
    a = tree.start @ to_world[:3, :3].T + to_world[:3, 3]
    b = tree.end @ to_world[:3, :3].T + to_world[:3, 3]
    ab = b - a
    out = []
    for chunk in np.array_split(points, max(1, len(points) // 2000)):
        t = np.clip(np.einsum("nmk,mk->nm", chunk[:, None, :] - a[None], ab) / (ab * ab).sum(1), 0, 1)
        d = np.linalg.norm(chunk[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2)
        out.append(np.abs(d - (tree.radius_start + t * (tree.radius_end - tree.radius_start))).min(axis=1))
    return np.concatenate(out)


def test_tree_stereo_through_the_cli(tree_dataset, cli):
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet
    from orchardgen.trees import model

    data, ids = tree_dataset
    res = cli("dataset", "sensors", data, "--sensor", "zed2i")
    assert res.exit_code == 0, res.output
    assert "wrote prediction set zed2i" in res.stdout and "baseline 0.12 m" in res.stdout
    ps = PredictionSet(data, "zed2i")
    rec = ps.manifest["sensor"]
    assert ps.kind == "metric" and rec["type"] == "stereo" and rec["params"]["block_size"] == 5
    assert rec["frames_measured"] == 1 and ps.manifest["missing"] == [ids[1]]
    assert rec["rigs"][0]["baseline_m"] == pytest.approx(0.12, abs=1e-6) and rec["baseline_differs"] is None
    f = dataset.open(data).get(ids[0])
    [(fid, z)] = list(ps.iter_task("tiny_s0_000.bark_brown.rig"))
    assert fid == ids[0] and z.shape == f["depth"].shape

    tree = model.load(TINY)
    lab, ok = f["labels"], np.isfinite(z)
    valid = {c: float(ok[lab == code].mean()) for c, code in (("trunk", 1), ("branch", 2), ("spur", 3))}
    tree_px = ok & (lab >= 1) & (lab <= 3)
    err = _surface_distance(camera.backproject(f["K"], f["cam2world"], np.where(tree_px, z, 0), tree_px), tree,
                            np.asarray(f["meta"]["tree_to_world"]))
    per = {c: 1000 * np.median(err[lab[tree_px] == code]) for c, code in (("trunk", 1), ("branch", 2), ("spur", 3))}
    print(f"\nzed2i on the tiny tree at 2.5 m (960x540, f {f['K'][0, 0]:.0f} px, backdrop at {BACKDROP_Z} m):"
          f" valid trunk {valid['trunk']:.3f} branch {valid['branch']:.3f} spur {valid['spur']:.3f};"
          f" valid tree pixels {tree_px.sum()}, distance to the cylinders median {1000 * np.median(err):.1f} mm"
          f" (trunk {per['trunk']:.1f}, branch {per['branch']:.1f}, spur {per['spur']:.1f} mm)")
    assert valid["spur"] < valid["trunk"]
    assert np.median(err) <= 0.01

    # eval reports coverage and the RMSE over measured pixels beside the all-pixel figures.
    out = data / "eval_zed2i.json"
    res = cli("eval", data, "--pred", "zed2i", "--mask", "tree", "--no-plots", "--out", out)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())["sensor"]
    assert doc["coverage_by_class"]["spur"]["coverage"] == pytest.approx(valid["spur"])
    assert doc["coverage"] == pytest.approx(tree_px.sum() / np.isin(lab, (1, 2, 3)).sum())
    assert doc["measured"]["rmse_pooled"] < json.loads(out.read_text())["pooled"]["rmse"]
    assert "sensor zed2i: coverage" in res.stdout and "spur" in res.stdout

    # The same sensor as a named prediction set (seeded: identical), ToF beside it, compared on shared frames.
    assert cli("predictions", "from-sensor", data, "--sensor", "zed2i", "--name", "zed2i_b").exit_code == 0
    [(_, z2)] = list(PredictionSet(data, "zed2i_b").iter_task("tiny_s0_000.bark_brown.rig"))
    assert np.array_equal(z, z2, equal_nan=True)
    assert cli("predictions", "from-sensor", data, "--sensor", "azure_kinect_nfov", "--name", "tof").exit_code == 0
    tof_set = PredictionSet(data, "tof")
    assert tof_set.manifest["sensor"]["frames_measured"] == 2 and tof_set.manifest["missing"] == []
    out = data / "eval_vs.json"
    res = cli("eval", data, "--pred", "zed2i", "--against", "tof", "--mask", "trunk", "--no-plots", "--out", out)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["shared"]["frames_compared"] == 1 and "sensor" in doc["against"]
    assert res.stdout.count("sensor ") >= 2


def test_sensor_cli_errors(tree_dataset):
    data, _ = tree_dataset
    res = run_process("dataset", "sensors", data, "--sensor", "kinect")
    assert res.returncode == 2 and "--sensor: must be one of zed2i" in res.stderr
    res = run_process("dataset", "sensors", data, "--sensor", "zed2i", "--param", "block_size=4")
    assert res.returncode == 2 and res.stderr.strip().endswith("block_size: must be odd, got 4")
    res = run_process("dataset", "sensors", data, "--sensor", "zed2i", "--split", "train")
    assert res.returncode == 2 and "no shards match" in res.stderr
