"""Passive stereo (SGBM, ``zed2i`` preset) on a **rendered** textured wall (issue 19's first test; tests/render/test_sensors.py
does the same on synthesised pairs).

The scene (tests/data/sensor_wall_scene.toml) is a 0.12 m stereo rig (320×240, 35 mm lens: f ≈ 311 px) in front of a
wall at three distances, rendered once per session in one Blender process. No recipe field makes a textured wall, so
the test puts one in through the render job: the box anchor (posed per frame by its matrix, so its object
coordinates — which the image-texture bark material projects — are its own), a thin slab scaled ×10 to a
4 m × 3 m wall, textured with a high-contrast multi-octave noise image written here (mapped at ``texture_scale`` 8
repeats per object-metre, not the 0.35 of the seed's bark: ×10 makes the repeat 1.25 m, wider than any disparity
searched), with a flat normal map. The wall is turned 12° about the vertical from fronto-parallel, so that each view spans a few pixels of
disparity (SGBM's sub-pixel estimate is biased towards whole pixels; one exact disparity per view would measure
that bias, not the spread). The baseline and focal length come from the frames' own K and poses.
"""

import cv2
import numpy as np
import pytest

from orchardgen import frames, vocab
from orchardgen.sensors import presets, stereo
from tests.helpers import DATA
from tests.helpers.render import render_jobs

pytestmark = pytest.mark.blender

SCALE = 10.0  # box anchor → wall
YAW_DEG = 12.0


def _noise_texture(path, n=1024, seed=0):
    """Grey multi-octave noise (cubic-upsampled Gaussian grids of 4..256 cells), mean 128, σ 60, as an RGB PNG."""
    rng = np.random.default_rng(seed)
    img, w, c = np.zeros((n, n), np.float32), 1.0, 4
    while c <= 256:
        img += w * cv2.resize(rng.standard_normal((c, c)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
        c, w = c * 2, w * 0.8
    img = (img - img.mean()) / img.std()
    grey = np.clip(128 + 60 * img, 0, 255).astype(np.uint8)
    cv2.imwrite(str(path), np.repeat(grey[..., None], 3, axis=2))


@pytest.fixture(scope="session")
def wall_pairs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sensor_wall")
    tex = root / "texture"
    tex.mkdir()
    _noise_texture(tex / "wall_color.png")
    flat = np.zeros((4, 4, 3), np.uint8)
    flat[...] = (255, 128, 128)  # BGR of the flat normal (0.5, 0.5, 1)
    cv2.imwrite(str(tex / "wall_normal.png"), flat)
    a = np.radians(YAW_DEG)
    wall = np.eye(4)
    wall[:3, :3] = SCALE * np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    wall[:3, 3] = [0.0, 0.02, 1.0]  # the slab is 4 cm thick: its front face through (0, 0, 1)

    def edit(job):
        job["objects"] = []  # no tree
        job["bark"] = {"name": "wall_noise", "textures": {"color": str(tex / "wall_color.png"),
                                                           "normal": str(tex / "wall_normal.png")},
                       "texture_scale": 8.0}
        job["box"] = {"size": [0.4, 0.004, 0.3], "class_id": vocab.LABELS["ground"], "material": "bark"}
        for fr in job["frames"]:
            fr["box_to_world"] = wall.tolist()
        return job

    out = render_jobs(root / "frames", DATA / "sensor_wall_scene.toml", gt_only=False, edit=edit)
    ids = frames.list_ids(out)
    assert len(ids) == 6 and [i.rsplit(".", 1)[1] for i in ids] == ["l", "r"] * 3
    return [(frames.read(out, ids[i]), frames.read(out, ids[i + 1])) for i in range(0, 6, 2)]


def _robust_std(x):
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def test_rendered_wall_depth_error_and_spread_grow_as_z_squared(wall_pairs):
    """Median error ≤ 1 % at each distance; σ_z ≈ z²·σ_d/(f·b) with one fitted σ_d, f and b from the frames."""
    s = presets.PRESETS["zed2i"]
    zs, sig, fbs, rigs = [], [], [], set()
    for left, right in wall_pairs:
        fx, b, problem = stereo.rig_geometry(left["K"], left["cam2world"], right["K"], right["cam2world"])
        assert problem is None and fx == left["K"][0, 0]
        assert b == pytest.approx(np.linalg.norm(right["cam2world"][:3, 3] - left["cam2world"][:3, 3]), abs=1e-6)
        fid = left["meta"]["frame_id"]
        z, info = stereo.measure(left["rgb"], right["rgb"], left["K"], left["cam2world"], right["K"],
                                 right["cam2world"], s, presets.frame_rng(0, fid, s.name))
        assert info["focal_px"] == fx and info["baseline_m"] == b
        gt = left["depth"].astype(np.float64)
        ok = np.isfinite(z) & (gt > 0)
        assert ok.mean() > 0.45, (fid, ok.mean())  # the leftmost min + num disparities columns cannot match
        rel = (z[ok] - gt[ok]) / gt[ok]
        assert abs(np.median(rel)) <= 0.01, (fid, np.median(rel))
        zm = float(np.median(gt[ok]))
        # The wall's depth varies across the view (its yaw): errors scaled to the view's median depth by (zm/z)².
        sig.append(_robust_std((z[ok] - gt[ok]) * (zm / gt[ok]) ** 2))
        zs.append(zm)
        fbs.append(fx * b)
        rigs.add((round(fx, 2), round(b, 4)))
    zs, sig, fbs = np.array(zs), np.array(sig), np.array(fbs)
    k = zs ** 2 / fbs
    sigma_d = float(k @ sig / (k @ k))  # least squares through the origin
    ratio = sig / (k * sigma_d)
    slope = np.polyfit(np.log(zs), np.log(sig), 1)[0]
    print(f"\nSGBM (zed2i preset) on a rendered wall at {np.round(zs, 3).tolist()} m, rig (f px, b m) {sorted(rigs)}:"
          f" sigma_z {np.round(1000 * sig, 2).tolist()} mm; fitted"
          f" sigma_d = {sigma_d:.3f} px; sigma_z / model {np.round(ratio, 2).tolist()}; log-log slope {slope:.2f}")
    assert 0.03 < sigma_d < 0.5
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio
    assert 1.6 < slope < 2.4, slope


def test_dataset_sensors_writes_previews_of_the_rendered_rig(wall_pairs, tmp_path, cli):
    """``predictions sensor`` previews its first measured frames inside the set (RGB | perfect | sensor | error, holes
    in the hole colour); ``dataset preview`` writes what it wrote before."""
    from orchardgen import preview
    from orchardgen.depth.predictions import PredictionSet
    from tests.helpers.render import pack_frames

    src = tmp_path / "files"
    for pair in wall_pairs:
        for f in pair:
            frames.write(src, f["meta"]["frame_id"], f["rgb"], f["depth"], f["labels"], f["meta"])
    data = pack_frames(src, tmp_path / "data", "wall")
    res = cli("predictions", "sensor", data, "--sensor", "zed2i")
    assert res.exit_code == 0, res.output
    ps = PredictionSet(data, "zed2i")
    lefts = [p[0]["meta"]["frame_id"] for p in wall_pairs]
    assert ps.manifest["sensor"]["previews"] == lefts[:2]  # two per shard, as dataset preview
    pv = data / "predictions" / "zed2i" / "preview"
    assert sorted(p.name for p in pv.iterdir()) == sorted(["index.html"] + [f"{i}.png" for i in lefts[:2]])
    assert (pv / "index.html").read_text().count("<figure>") == 2
    left = wall_pairs[0][0]
    z = dict(ps.iter_task(ps.manifest["files"][0]["task_id"]))[lefts[0]]
    img = frames.decode_png((pv / f"{lefts[0]}.png").read_bytes(), rgb=True)
    assert np.array_equal(img, preview.sensor_sheet(left["rgb"], left["depth"], z)[0])
    H, W = left["depth"].shape
    sensor_panel = img[:, 2 * (W + 4):3 * (W + 4) - 4]
    hole = ~np.isfinite(z) & (left["depth"] > 0)
    assert 0.2 < hole.mean() < 0.6  # the unmatched left band, at least
    assert np.array_equal(np.all(sensor_panel == preview.HOLE_COLOUR, axis=2), hole)

    res = cli("dataset", "preview", data, "--out", tmp_path / "pv")
    assert res.exit_code == 0, res.output
    first_rows = [f["meta"]["frame_id"] for f in wall_pairs[0]]  # its two sheets per shard: the shard's first rows
    names = {p.name for p in (tmp_path / "pv").iterdir()}  # the gallery: index.html and each shown frame's panels
    assert "index.html" in names and all(any(n.startswith(f"{i}.") for n in names) for i in first_rows), names
