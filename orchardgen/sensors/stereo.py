"""Passive stereo: OpenCV's semi-global matcher on a rendered stereo rig, disparity → planar depth.

**Rigs.** A dataset's stereo rigs are the frames of one group: views ``l`` and ``r`` (a ``c`` centre view
beside them is not part of the pair), or the pairs ``2k``/``2k+1`` of a multi-view group
(:func:`pairs_of_group`). The depth is measured in the **left** camera, as stereo cameras report it.

**Geometry from the frames.** :func:`rig_geometry` reads the baseline and focal length from the two frames'
own K and ``cam2world`` (OpenCV camera axes): the rig must be rectified as rendered — the same K, the same
orientation, the right camera displaced along the left camera's +x only — and then a surface at planar depth
z appears at u_l − u_r = d = f_x·b / z. A rig that is not (toe-in, other K, a fisheye lens) is refused with the
reason, never matched as if it were.

**Matching** (:func:`measure`): grey images (OpenCV's RGB→grey), Gaussian image noise of ``image_noise_dn``
added from the frame's seeded generator and rounded back to 8 bits, then ``cv2.StereoSGBM`` with
minDisparity = ⌊f_x·b / ``max_depth_m``⌋ and numDisparities the smallest multiple of 16 that reaches
f_x·b / ``min_depth_m`` (at most ``max_disparities``; :func:`disparity_range`), the preset's block size,
P1 = p1·block², P2 = p2·block², uniqueness and (with ``lr_check``) disp12MaxDiff. Then a texture test (as
the cameras' own): a hole where the block's mean |horizontal gradient| is below ``texture_threshold``
(plain sky, where the matcher only propagates its neighbours' disparities), and OpenCV's speckle filter
(``cv2.filterSpeckles``: connected regions within ``speckle_range`` px smaller than ``speckle_window``
pixels become holes), run after the texture test so that thin structures against a plain background form
the small isolated regions they are on a real camera. minDisparity also keeps the matcher off d ≈ 0, where
rendered pairs match their own sampling noise (Cycles draws the same pattern in both views). OpenCV returns 1/16-px fixed point; a pixel is a hole (NaN) where the matcher
found nothing, where d ≤ 0, and where z = f_x·b/d is outside [min_depth_m, max_depth_m]. The leftmost
minDisparity + numDisparities columns can have no match in the right image and are holes, as on real cameras.

**Resolution.** A frame narrower than the sensor's ``smallest_mode`` is matched on its pair resampled up to
that width (bilinear, the frame's field of view and aspect kept, so the focal length in matching pixels grows
by the same factor) and the depth resampled back (each frame pixel takes the measurement at its centre): a
camera is never simulated at a resolution it does not have (at 320 px the zed2i's disparity search would leave
two thirds of the frame unmatchable). A rig with a focal length longer than ``native_focal_px`` is matched on
its pair resampled down to it. ``matched_at`` records the size used.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from orchardgen import ids
from orchardgen.sensors.presets import StereoSensor

#: Largest rotation (rad) between the two cameras of a rig, and largest off-axis displacement as a share of
#: the baseline, for the rig to count as rectified.
ROTATION_TOL = 1e-5
OFFAXIS_TOL = 1e-4
_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
          "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}


def pairs_of_group(views: list[str]) -> list[tuple[int, int]]:
    """(left index, right index) of the stereo pairs among one group's view names."""
    pos = {v: i for i, v in enumerate(views)}
    out = []
    if "l" in pos and "r" in pos:
        out.append((pos["l"], pos["r"]))
    for v, i in pos.items():
        n = ids.natural(v)
        if n is not None and n % 2 == 0 and str(n + 1) in pos:
            out.append((i, pos[str(int(v) + 1)]))
    return sorted(out)


def rig_geometry(K_l, c2w_l, K_r, c2w_r) -> tuple[float, float, str | None]:
    """(f_x in px, baseline in m, problem) of a rig; ``problem`` is None for a rectified rig, else why not."""
    K_l, K_r = np.asarray(K_l, np.float64), np.asarray(K_r, np.float64)
    c2w_l, c2w_r = np.asarray(c2w_l, np.float64), np.asarray(c2w_r, np.float64)
    fx = float(K_l[0, 0])
    if not np.allclose(K_l, K_r, rtol=1e-9, atol=1e-9):
        return fx, 0.0, "the two views have different K"
    if abs(K_l[0, 1]) > 1e-9 or not fx > 0:
        return fx, 0.0, "K is not an axis-aligned pinhole matrix"
    R = c2w_l[:3, :3].T @ c2w_r[:3, :3]
    # sin of the rotation angle from R's skew part (robust to the float32 poses' tiny non-orthonormality)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    angle = math.asin(min(1.0, float(np.linalg.norm(w)))) if np.trace(R) > 1 else math.pi
    off = c2w_l[:3, :3].T @ (c2w_r[:3, 3] - c2w_l[:3, 3])  # the right camera in the left camera's axes
    b = float(off[0])
    if angle > ROTATION_TOL:
        return fx, b, f"the views are rotated {math.degrees(angle):.3g}° to each other (not a rectified rig)"
    if not b > 0:
        return fx, b, f"the right view is not to the right of the left one (x offset {b:.4g} m)"
    if np.hypot(off[1], off[2]) > OFFAXIS_TOL * b:
        return fx, b, f"the right view is displaced off the left camera's x axis by {off[1]:.3g}, {off[2]:.3g} m"
    return fx, b, None


def disparity_range(fx: float, baseline: float, sensor: StereoSensor) -> tuple[int, int]:
    """SGBM's (minDisparity, numDisparities) for this rig: from the disparity of ``max_depth_m`` (rounded
    down) over the smallest multiple of 16 that reaches the disparity of ``min_depth_m``, at most
    ``max_disparities``."""
    lo = max(0, int(math.floor(fx * baseline / sensor.max_depth_m)))
    cap = 16 * math.ceil(sensor.max_disparities / 16)
    want = 16 * math.ceil((fx * baseline / sensor.min_depth_m - lo) / 16)
    return lo, int(max(16, min(cap, want)))


def _matcher(sensor: StereoSensor, lo: int, n: int):
    bs = sensor.block_size
    return cv2.StereoSGBM_create(  # the speckle filter runs after the texture test (disparity)
        minDisparity=lo, numDisparities=n, blockSize=bs, P1=int(round(sensor.p1 * bs * bs)),
        P2=int(round(sensor.p2 * bs * bs)), disp12MaxDiff=sensor.lr_max_diff_px if sensor.lr_check else -1,
        preFilterCap=sensor.pre_filter_cap, uniquenessRatio=sensor.uniqueness_ratio,
        speckleWindowSize=0, speckleRange=0, mode=_MODES[sensor.mode])


def texture(grey_img: np.ndarray, block_size: int) -> np.ndarray:
    """Mean |horizontal gradient| (8-bit steps per px, central differences) over each pixel's block."""
    g = grey_img.astype(np.float32)
    gx = np.zeros_like(g)
    gx[:, 1:-1] = np.abs(g[:, 2:] - g[:, :-2]) / 2
    return cv2.blur(gx, (block_size, block_size), borderType=cv2.BORDER_REPLICATE)


def grey(rgb: np.ndarray, noise_dn: float, rng: np.random.Generator | None) -> np.ndarray:
    """The 8-bit grey image the matcher sees: OpenCV RGB→grey, plus seeded Gaussian noise, rounded."""
    g = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    if noise_dn > 0 and rng is not None:
        g = np.clip(np.rint(g + rng.normal(0.0, noise_dn, g.shape)), 0, 255).astype(np.uint8)
    return g


def disparity(left_grey: np.ndarray, right_grey: np.ndarray, sensor: StereoSensor, lo: int, n: int) -> np.ndarray:
    """SGBM disparity of the left image in px (float32), NaN where there is none."""
    raw = _matcher(sensor, lo, n).compute(left_grey, right_grey)
    bad = 16 * (lo - 1)  # OpenCV's "no match"
    raw[(raw < 16 * lo) | (texture(left_grey, sensor.block_size) < sensor.texture_threshold)] = bad
    if sensor.speckle_window > 0:  # as OpenCV would, but after the texture test: thin isolated blobs go
        cv2.filterSpeckles(raw, bad, sensor.speckle_window, 16 * sensor.speckle_range)
    if sensor.edge_erosion_px > 0:
        raw[_near_edges(raw, lo, sensor.edge_jump_px, sensor.edge_erosion_px)] = bad
    d = raw.astype(np.float32) / 16.0
    d[(raw < 16 * lo) | (raw <= 0)] = np.nan
    return d


def _near_edges(raw: np.ndarray, lo: int, jump_px: float, k: int) -> np.ndarray:
    """Valid pixels within ``k`` px (a square) of a hole or of a disparity step > ``jump_px`` between 4-neighbours."""
    valid = (raw >= 16 * lo) & (raw > 0)
    d = raw.astype(np.float32) / 16.0
    seed = ~valid
    for a, b in ((np.s_[:, 1:], np.s_[:, :-1]), (np.s_[1:, :], np.s_[:-1, :])):
        step = valid[a] & valid[b] & (np.abs(d[a] - d[b]) > jump_px)
        seed[a] |= step
        seed[b] |= step
    near = cv2.dilate(seed.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
    return near & valid


def measure(left_rgb: np.ndarray, right_rgb: np.ndarray, K_l, c2w_l, K_r, c2w_r, sensor: StereoSensor,
            rng: np.random.Generator | None) -> tuple[np.ndarray, dict]:
    """Planar depth (m, float32, NaN = no measurement) of the left view of a rig, and what was used
    (``focal_px``, ``baseline_m``, ``num_disparities``, ``nearest_depth_m``, ``valid_fraction``).
    A rig that is not rectified raises ``ValueError`` with the reason."""
    fx, b, problem = rig_geometry(K_l, c2w_l, K_r, c2w_r)
    if problem:
        raise ValueError(problem)
    if left_rgb.shape != right_rgb.shape:
        raise ValueError(f"the views differ in size ({left_rgb.shape[:2]} and {right_rgb.shape[:2]})")
    H, W = left_rgb.shape[:2]
    f_match, size = fx, (W, H)
    mode_w = sensor.smallest_mode[0]
    if mode_w > 0 and W < mode_w:  # never matched below the camera's smallest mode: up to its width, FOV kept
        size = (mode_w, max(1, round(H * mode_w / W)))
        f_match = fx * mode_w / W
        left_rgb = cv2.resize(left_rgb, size, interpolation=cv2.INTER_LINEAR)
        right_rgb = cv2.resize(right_rgb, size, interpolation=cv2.INTER_LINEAR)
    elif sensor.native_focal_px > 0 and fx > sensor.native_focal_px * (1 + 1e-9):
        s = sensor.native_focal_px / fx
        size = (max(1, round(W * s)), max(1, round(H * s)))
        f_match = fx * size[0] / W
        left_rgb = cv2.resize(left_rgb, size, interpolation=cv2.INTER_AREA)
        right_rgb = cv2.resize(right_rgb, size, interpolation=cv2.INTER_AREA)
    lo, n = disparity_range(f_match, b, sensor)
    gl = grey(left_rgb, sensor.image_noise_dn, rng)
    gr = grey(right_rgb, sensor.image_noise_dn, rng)
    d = disparity(gl, gr, sensor, lo, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (f_match * b) / d
    z[~((z >= sensor.min_depth_m) & (z <= sensor.max_depth_m))] = np.nan
    if size != (W, H):  # back to the frame's pixels: each takes the measurement of the sensor pixel it lies in
        z = cv2.resize(z, (W, H), interpolation=cv2.INTER_NEAREST_EXACT)
    z = z.astype(np.float32)
    info = {"focal_px": fx, "baseline_m": b, "matched_at": [int(size[0]), int(size[1])], "matched_focal_px": f_match,
            "min_disparity": lo, "num_disparities": n, "nearest_depth_m": f_match * b / (lo + n),
            "valid_fraction": float(np.isfinite(z).mean())}
    return z, info
