"""Sensor depth (orchardgen.sensors): presets, passive stereo (SGBM) and time of flight.

* Stereo on textured walls: the pairs are **synthesised exactly** (a multi-octave noise texture on a slanted
  plane, each view's pixels integrated over 3×3 samples through its own camera) rather than rendered, because
  Cycles renders of full-frame textured walls take ≈10 s a frame on the shared 2-core machine; the baseline
  and focal length come from the K and poses given with the views.
* The tiny tree is a real Cycles render of a 0.12 m stereo rig 2.5 m in front of it, with a textured backdrop
  1.5 m behind the tree composited into both views at its exact disparity (an orchard's next row; against the
  plain rendered sky SGBM keeps the spurs, see the README), packed into a dataset and run through the CLI.
"""


import cv2
import numpy as np
import pytest

from orchardgen.errors import InputError
from orchardgen.sensors import presets, stereo, tof
from tests.helpers.stereo import H, K, W, noise_texture, plane_view, rgb, rig


# ------------------------------------------------------------------------------------------ synthetic views

@pytest.fixture(scope="module")
def tex():
    """Multi-octave noise on a 4 mm grid over 4 m (tests/helpers/stereo.py)."""
    return noise_texture()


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


