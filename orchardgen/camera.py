"""Pinhole cameras: intrinsics from Blender's lens model, OpenCV poses, projection (numpy only), and
:func:`lens_from`, the one builder of a frame's lens object (pinhole or fisheye) from its stored parameters.

Conventions (DESIGN §3):

* K uses OpenCV's pixel-centre convention: pixel (0, 0) is centred at (0, 0), so an unshifted camera
  has ``cx = (W - 1) / 2``.
* ``f_px = lens / sensor * view`` where ``view`` is W or H by the sensor fit (AUTO: the larger side;
  the sensor size is ``sensor_width`` for AUTO and HORIZONTAL, ``sensor_height`` for VERTICAL).
  ``cx = (W - 1)/2 - shift_x * view``, ``cy = (H - 1)/2 + shift_y * view / pixel_aspect``.
* Poses are camera-to-world 4×4 in the OpenCV camera frame (x right, y down, z forward);
  Blender's camera frame is (x right, y up, z backward): ``cam2world_cv = matrix_world @ FLIP``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from orchardgen.errors import InputError

#: diag(1, -1, -1, 1): Blender camera frame ↔ OpenCV camera frame (its own inverse).
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])
SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


@dataclass(frozen=True)
class Lens:
    """A Blender perspective camera's intrinsic settings plus the image size."""

    lens_mm: float
    sensor_width_mm: float
    sensor_height_mm: float
    sensor_fit: str
    width: int
    height: int
    shift_x: float = 0.0
    shift_y: float = 0.0
    pixel_aspect: float = 1.0

    def to_dict(self) -> dict:
        return {
            "lens_mm": self.lens_mm, "sensor_width_mm": self.sensor_width_mm,
            "sensor_height_mm": self.sensor_height_mm, "sensor_fit": self.sensor_fit,
            "width": self.width, "height": self.height, "shift_x": self.shift_x, "shift_y": self.shift_y,
            "pixel_aspect": self.pixel_aspect,
        }


@dataclass(frozen=True)
class PinholeK:
    """A pinhole camera given by its K alone (a rectified view, an imported calibration) and the image size."""

    K: tuple  # 9 values, row-major, OpenCV pixel centres
    width: int
    height: int

    def to_dict(self) -> dict:
        return {"K": np.asarray(self.K, dtype=np.float64).reshape(3, 3).tolist(), "width": self.width,
                "height": self.height}


def intrinsics(lens: Lens | PinholeK) -> np.ndarray:
    """3×3 K (float64) for a Blender camera (or a :class:`PinholeK`), OpenCV pixel-centre convention."""
    if isinstance(lens, PinholeK):
        return np.asarray(lens.K, dtype=np.float64).reshape(3, 3).copy()
    W, H = lens.width, lens.height
    fit = lens.sensor_fit
    if fit == "AUTO":
        horizontal = W * lens.pixel_aspect >= H
        sensor = lens.sensor_width_mm
    elif fit == "HORIZONTAL":
        horizontal, sensor = True, lens.sensor_width_mm
    elif fit == "VERTICAL":
        horizontal, sensor = False, lens.sensor_height_mm
    else:
        raise ValueError(f"sensor_fit must be one of {SENSOR_FITS}, got {fit!r}")
    view = W if horizontal else H * lens.pixel_aspect
    fx = lens.lens_mm / sensor * view
    fy = fx / lens.pixel_aspect
    cx = (W - 1) / 2.0 - lens.shift_x * view
    cy = (H - 1) / 2.0 + lens.shift_y * view / lens.pixel_aspect
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def lens_from(camera_model: str, camera_params):
    """The lens object of a frame from its ``camera_model`` and ``camera_params`` (a dict or its JSON, as in
    the frame metadata and the shard columns): :class:`Lens` (pinhole, Blender settings), :class:`PinholeK`
    (pinhole given by ``K``) or :class:`orchardgen.fisheye.FisheyeLens`. Bad parameters: one-line
    :class:`InputError` naming the field."""
    from orchardgen import fisheye

    p = json.loads(camera_params) if isinstance(camera_params, (str, bytes)) else camera_params
    if not isinstance(p, Mapping):
        raise InputError(f"camera_params: must be an object of lens fields, got {type(p).__name__}")
    try:
        if camera_model == "pinhole":
            if "K" in p:
                K = np.asarray(p["K"], dtype=np.float64).ravel()
                if K.size != 9:
                    raise InputError(f"camera_params: K must hold 9 values, got {K.size}")
                return PinholeK(tuple(float(v) for v in K), int(p["width"]), int(p["height"]))
            return Lens(**p)
        if camera_model in fisheye.MODELS:
            if p.get("model", camera_model) != camera_model:
                raise InputError(f"camera_params: model {p['model']!r} differs from camera_model {camera_model!r}")
            return fisheye.FisheyeLens(**{**p, "model": camera_model, "k": tuple(p.get("k", (0.0,) * 5))})
    except (TypeError, KeyError) as exc:
        raise InputError(f"camera_params: not the fields of a {camera_model} lens ({exc})") from None
    raise InputError(f"camera_model: must be pinhole or one of {', '.join(fisheye.MODELS)}, got {camera_model!r}")


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world 4×4 for a camera at ``position`` looking at ``target`` (image up ≈ ``up``)."""
    p = np.asarray(position, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - p
    z /= norm3(z)
    up = np.asarray(up, dtype=np.float64)
    x = cross3(z, up)
    if norm3(x) < 1e-9:  # looking straight up or down: pick any right vector
        x = cross3(z, [0.0, 1.0, 0.0])
    x /= norm3(x)
    y = cross3(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, p
    return m


def norm3(v) -> float:
    """The length of a 3-vector, the same on every machine: the squares summed in order in plain floats.
    (np.linalg.norm goes through the BLAS dot product, whose kernel depends on the CPU: some fuse the
    multiply-adds, some do not, and the last bit differs; the procedural trees, rounded to 0.1 µm and cut
    into steps, then differ too.)"""
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v
    return math.sqrt(x * x + y * y + z * z)


def cross3(a, b) -> np.ndarray:
    """np.cross of two 3-vectors (the same products and differences, so the same bits), 10x faster."""
    (a0, a1, a2) = a.tolist() if isinstance(a, np.ndarray) else a
    (b0, b1, b2) = b.tolist() if isinstance(b, np.ndarray) else b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dtype=np.float64)


def world_to_camera(cam2world: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (n, 3) from world into the OpenCV camera frame."""
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    return (np.asarray(points, dtype=np.float64) - t) @ R


def project(K: np.ndarray, cam2world: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points (n, 3) → pixel coordinates (n, 2), OpenCV convention; points must be in front."""
    pc = world_to_camera(cam2world, points)
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:3]


def backproject(K: np.ndarray, cam2world: np.ndarray, depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """World points of the pixels with planar ``depth`` > 0 (and ``mask``), row-major order, (n, 3)."""
    H, W = depth.shape
    valid = depth > 0 if mask is None else (depth > 0) & mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], axis=1)
    return pc @ cam2world[:3, :3].T + cam2world[:3, 3]


def is_rigid(m: np.ndarray, tol: float = 1e-6) -> bool:
    """True for a 4×4 rotation + translation (orthonormal, det +1, last row 0 0 0 1)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        return False
    clear = _rigid_clearly(m.tolist(), tol)
    return _rigid_exact(m, tol) if clear is None else clear


def _rigid_exact(m: np.ndarray, tol: float) -> bool:
    """:func:`is_rigid` as numpy computes it (np.allclose(a, b, atol=tol) written out: |a - b| <= tol + 1e-5·|b|)."""
    if not np.all(np.isfinite(m)):
        return False
    R = m[:3, :3]
    return bool((np.abs(R.T @ R - _EYE3) <= tol + _RTOL_EYE3).all() and abs(np.linalg.det(R) - 1) < tol
                and (np.abs(m[3] - _LAST_ROW) <= tol + _RTOL_LAST_ROW).all())


def _rigid_clearly(v: list, tol: float) -> bool | None:
    """:func:`is_rigid` in plain floats (5x faster) where the answer is clear: every quantity at least tol/2
    inside or outside its bound, with entries of at most 2 (so rounding, ~1e-14, cannot change it); None
    near a bound (the exact check decides)."""
    (a, b, c, _), (d, e, f, _), (g, h, i, _), last = v
    vals = v[0] + v[1] + v[2] + last
    if not all(map(math.isfinite, vals)):
        return False
    if tol < 1e-10 or max(abs(x) for x in (a, b, c, d, e, f, g, h, i, *last)) > 2.0:
        return None
    half = tol / 2
    diag = 1e-5 + tol  # the bound of |G_ii - 1| and of |last[3] - 1|
    slack = [diag - abs(a * a + d * d + g * g - 1), diag - abs(b * b + e * e + h * h - 1),
             diag - abs(c * c + f * f + i * i - 1), tol - abs(a * b + d * e + g * h),
             tol - abs(a * c + d * f + g * i), tol - abs(b * c + e * f + h * i),
             tol - abs(a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) - 1),
             tol - abs(last[0]), tol - abs(last[1]), tol - abs(last[2]), diag - abs(last[3] - 1)]
    if min(slack) > half:
        return True
    if min(slack) < -half:
        return False
    return None


_EYE3, _LAST_ROW = np.eye(3), np.array([0.0, 0.0, 0.0, 1.0])
_RTOL_EYE3, _RTOL_LAST_ROW = 1e-5 * _EYE3, 1e-5 * _LAST_ROW
