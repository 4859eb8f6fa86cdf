"""Fisheye cameras as Cycles renders them (numpy only): projection, unprojection, and the conversion of
OpenCV fisheye (Kannala–Brandt) calibrations to Cycles' lens polynomial.

Conventions, measured on Cycles renders (tests/render/test_fisheye.py): camera frame as OpenCV (x right, y down,
z forward); θ is the angle from the optical axis, φ = atan2(y, x); the image centre is the principal point
``((W−1)/2, (H−1)/2)`` (pixel centres); the depth of a fisheye frame is the **range** along the ray.

* ``fisheye_equidistant`` (field of view F): the normalised radius θ/(F/2) spans half the image width
  along x and half the height along y (an ellipse on non-square images, as Cycles does);
* ``fisheye_equisolid`` (lens f mm): r = 2f·sin(θ/2) millimetres on the sensor;
* ``fisheye_polynomial`` (k0…k4): θ = −(k0 + k1·r + k2·r² + k3·r³ + k4·r⁴), r in millimetres.

Sensor millimetres become pixels at ``W / sensor_width`` (sensor fit AUTO with W ≥ H, or HORIZONTAL) or
``H / sensor_height`` (VERTICAL, or AUTO with H > W), the same in both axes. Rays beyond F/2 see nothing.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from orchardgen.errors import InputError

MODELS = ("fisheye_equidistant", "fisheye_equisolid", "fisheye_polynomial")
CYCLES_TYPES = {"fisheye_equidistant": "FISHEYE_EQUIDISTANT", "fisheye_equisolid": "FISHEYE_EQUISOLID",
                "fisheye_polynomial": "FISHEYE_LENS_POLYNOMIAL"}


@dataclass(frozen=True)
class FisheyeLens:
    model: str
    width: int
    height: int
    fov: float  # radians, full field of view
    lens_mm: float = 10.0
    sensor_width_mm: float = 36.0
    sensor_height_mm: float = 24.0
    sensor_fit: str = "AUTO"
    k: tuple = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["k"] = list(self.k)
        return d

    @property
    def px_per_mm(self) -> float:
        horizontal = self.sensor_fit == "HORIZONTAL" or (self.sensor_fit == "AUTO" and self.width >= self.height)
        return self.width / self.sensor_width_mm if horizontal else self.height / self.sensor_height_mm

    @property
    def centre(self) -> tuple[float, float]:
        return (self.width - 1) / 2.0, (self.height - 1) / 2.0


def _theta_of_r(lens: FisheyeLens, r_mm: np.ndarray) -> np.ndarray:
    k0, k1, k2, k3, k4 = lens.k
    return -(k0 + r_mm * (k1 + r_mm * (k2 + r_mm * (k3 + r_mm * k4))))


def _r_of_theta(lens: FisheyeLens, theta: np.ndarray) -> np.ndarray:
    """Invert the polynomial by Newton's method from the linear guess."""
    k0, k1, k2, k3, k4 = lens.k
    r = (-theta - k0) / k1 if k1 else np.full_like(theta, 1.0)
    for _ in range(30):
        f = _theta_of_r(lens, r) - theta
        df = -(k1 + r * (2 * k2 + r * (3 * k3 + r * 4 * k4)))
        r = r - f / np.where(np.abs(df) > 1e-12, df, 1e-12)
    return r


def project(lens: FisheyeLens, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame directions (n, 3) → pixels (n, 2) and a mask of those inside the field of view."""
    d = np.asarray(rays, dtype=np.float64)
    n = np.linalg.norm(d, axis=1)
    theta = np.arccos(np.clip(d[:, 2] / n, -1.0, 1.0))
    phi = np.arctan2(d[:, 1], d[:, 0])
    cx, cy = lens.centre
    if lens.model == "fisheye_equidistant":
        rn = theta / (lens.fov / 2.0)
        u = cx + rn * np.cos(phi) * lens.width / 2.0
        v = cy + rn * np.sin(phi) * lens.height / 2.0
    else:
        r_mm = 2.0 * lens.lens_mm * np.sin(theta / 2.0) if lens.model == "fisheye_equisolid" else _r_of_theta(lens, theta)
        s = lens.px_per_mm
        u = cx + r_mm * np.cos(phi) * s
        v = cy + r_mm * np.sin(phi) * s
    return np.stack([u, v], axis=1), theta <= lens.fov / 2.0


def unproject(lens: FisheyeLens, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) → unit rays in the camera frame (n, 3) and a mask of pixels that see the scene."""
    p = np.asarray(pixels, dtype=np.float64)
    cx, cy = lens.centre
    du, dv = p[:, 0] - cx, p[:, 1] - cy
    if lens.model == "fisheye_equidistant":
        a, b = du / (lens.width / 2.0), dv / (lens.height / 2.0)
        rn = np.hypot(a, b)
        theta = rn * lens.fov / 2.0
        phi = np.arctan2(b, a)
        ok = rn <= 1.0
    else:
        s = lens.px_per_mm
        r_mm = np.hypot(du, dv) / s
        phi = np.arctan2(dv, du)
        if lens.model == "fisheye_equisolid":
            x = r_mm / (2.0 * lens.lens_mm)
            ok = (x <= 1.0) & (r_mm <= 2.0 * lens.lens_mm * math.sin(lens.fov / 4.0))
            theta = 2.0 * np.arcsin(np.clip(x, 0.0, 1.0))
        else:
            theta = _theta_of_r(lens, r_mm)
            ok = np.abs(theta) <= lens.fov / 2.0
    st = np.sin(theta)
    rays = np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=1)
    return rays, ok


def pixel_rays(lens: FisheyeLens) -> tuple[np.ndarray, np.ndarray]:
    """Rays (H, W, 3) through every pixel centre and the valid mask (H, W)."""
    v, u = np.mgrid[0:lens.height, 0:lens.width]
    rays, ok = unproject(lens, np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64))
    return rays.reshape(lens.height, lens.width, 3), ok.reshape(lens.height, lens.width)


def backproject(lens: FisheyeLens, cam2world: np.ndarray, range_depth: np.ndarray, mask=None) -> np.ndarray:
    """World points of pixels with range depth > 0 (and ``mask``), row-major order."""
    rays, ok = pixel_rays(lens)
    valid = (range_depth > 0) & ok if mask is None else (range_depth > 0) & ok & mask
    pc = rays[valid] * range_depth[valid][:, None].astype(np.float64)
    return pc @ np.asarray(cam2world)[:3, :3].T + np.asarray(cam2world)[:3, 3]


def from_opencv(fx: float, fy: float, cx: float, cy: float, k, width: int, height: int, fov_deg: float,
                sensor_width_mm: float = 36.0, where: str = "opencv_fisheye") -> tuple[FisheyeLens, float]:
    """Cycles' lens polynomial for an OpenCV fisheye calibration (θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸),
    r_px = f·θd). Returns the lens and the worst pixel error of the fit over the field of view."""
    if abs(fx - fy) > 1e-6 * max(fx, fy):
        raise InputError(f"{where}: fx = {fx} and fy = {fy} differ; Cycles' fisheye lenses need fx = fy")
    ccx, ccy = (width - 1) / 2.0, (height - 1) / 2.0
    if abs(cx - ccx) > 0.5 or abs(cy - ccy) > 0.5:
        raise InputError(f"{where}: principal point ({cx}, {cy}) is not the image centre ({ccx}, {ccy});"
                         " Cycles' fisheye lenses are centred")
    if len(k) != 4:
        raise InputError(f"{where}: k must hold the 4 OpenCV fisheye coefficients k1..k4, got {len(k)}")
    fov = math.radians(fov_deg)
    lens0 = FisheyeLens("fisheye_polynomial", width, height, fov, sensor_width_mm=sensor_width_mm,
                        sensor_height_mm=sensor_width_mm * height / width, sensor_fit="HORIZONTAL")
    s = lens0.px_per_mm
    theta = np.linspace(0.0, fov / 2.0, 400)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    r_mm = fx * theta_d / s
    A = np.stack([np.ones_like(r_mm), r_mm, r_mm ** 2, r_mm ** 3, r_mm ** 4], axis=1)
    coef = np.linalg.lstsq(A, -theta, rcond=None)[0]
    lens = FisheyeLens("fisheye_polynomial", width, height, fov, sensor_width_mm=sensor_width_mm,
                       sensor_height_mm=sensor_width_mm * height / width, sensor_fit="HORIZONTAL",
                       k=tuple(float(c) for c in coef))
    r_fit = _r_of_theta(lens, theta)
    worst = float(np.max(np.abs(r_fit - r_mm)) * s)
    return lens, worst


def linear_K(lens: FisheyeLens) -> np.ndarray:
    """The fisheye's pinhole linearisation at the image centre (for reference: project with the lens)."""
    cx, cy = lens.centre
    if lens.model == "fisheye_equidistant":
        fx, fy = lens.width / lens.fov, lens.height / lens.fov
    elif lens.model == "fisheye_equisolid":
        fx = fy = lens.lens_mm * lens.px_per_mm
    else:
        fx = fy = lens.px_per_mm / max(-lens.k[1], 1e-12)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_along(ray: np.ndarray) -> np.ndarray:
    """A rotation (3×3) whose z axis is ``ray`` and whose y axis points as close to image-down as it can."""
    z = np.asarray(ray, float) / np.linalg.norm(ray)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def range_to_planar(lens: FisheyeLens, range_depth: np.ndarray) -> np.ndarray:
    """Planar z of a fisheye range map (0 where nothing was hit or the ray points sideways or back)."""
    rays, ok = pixel_rays(lens)
    z = rays[..., 2]
    return np.where(ok & (range_depth > 0) & (z > 1e-6), range_depth * z, 0.0).astype(np.float32)


def planar_to_range(K: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Range (distance along the ray) of a pinhole planar depth map."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return (depth * np.sqrt(1.0 + x * x + y * y)).astype(np.float32)
