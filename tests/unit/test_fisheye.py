"""Fisheye cameras: Cycles' projection reproduced exactly, range depth, OpenCV conversion.

Here: the tests of it that start no process and render nothing; the rest is in tests/render/test_fisheye.py.
"""

import math

import numpy as np
import pytest

from orchardgen import fisheye


def test_project_unproject_round_trip():
    for m in fisheye.MODELS:
        lens = fisheye.FisheyeLens(m, 240, 180, math.radians(170), lens_mm=9.0, k=(0, -0.05, 0.0002, 0, 0))
        rays, ok = fisheye.pixel_rays(lens)
        px, inside = fisheye.project(lens, rays[ok])
        v, u = np.nonzero(ok)
        assert np.allclose(px, np.stack([u, v], 1), atol=1e-6) and inside.all()


def test_opencv_conversion_reproduces_cv2_fisheye():
    import cv2

    fx = 300.0
    k = [0.08, -0.02, 0.004, -0.0005]
    W, H = 1280, 960
    lens, worst = fisheye.from_opencv(fx, fx, (W - 1) / 2, (H - 1) / 2, k, W, H, fov_deg=180.0)
    assert worst < 0.5
    th = np.linspace(0.01, math.radians(89), 60)
    ph = np.linspace(0, 2 * math.pi, 60)
    T, P = np.meshgrid(th, ph)
    rays = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    ours, _ = fisheye.project(lens, rays)
    Kc = np.array([[fx, 0, (W - 1) / 2], [0, fx, (H - 1) / 2], [0, 0, 1.0]])
    theirs, _ = cv2.fisheye.projectPoints(rays[:, None, :].astype(np.float64), np.zeros(3), np.zeros(3), Kc,
                                          np.array(k, dtype=np.float64))
    assert np.abs(ours - theirs[:, 0]).max() < 0.5
    from orchardgen.errors import InputError

    with pytest.raises(InputError, match="fx = 300.0 and fy = 310.0 differ"):
        fisheye.from_opencv(300.0, 310.0, (W - 1) / 2, (H - 1) / 2, k, W, H, 180.0)


