"""Expand a camera set's shot generators into camera views (numpy only; no Blender).

World frame: the tree's trunk base at the origin, z up, the row along x; cameras stand on the −y side
(in front of the trellis plane) and look towards +y.

* ``levels``: one pose per height, straight in front of the trunk at ``distance``.
* ``arc``: per height, ``poses`` cameras evenly over ±``half_angle_deg`` around the trunk base's
  vertical axis at ``distance``.
* ``multiview``: per height, ``groups`` group centres over ±``half_angle_deg``; each group holds
  ``pairs`` stereo pairs ``pair_spacing_deg`` apart. Each pair is one shot; the pairs of a group share
  a group id and their views are numbered 0 … 2·pairs−1 (pair k: 2k left, 2k+1 right).
* ``fixed``: explicit positions and targets.
* ``sequence``: per height, one camera stepping ``count`` times by ``step``: along the row (``path = "row"``:
  x = start, start + step, …, at ``distance`` in front of the row's plane y = 0) or on an arc around the
  trunk axis (``path = "arc"``: angles start, start + step, … in degrees, at ``distance`` from the axis);
  ``start`` defaults to a sequence centred on the tree. ``look = "ahead"`` faces +y (perpendicular to the row,
  towards the trellis plane), ``"tree"`` the trunk axis, both at ``target_height`` (default: level). Each
  height is one sequence: its frames share a group id, their shots are consecutive (the frame's index in the
  sequence is its shot minus the sequence's first shot; with one height, the shot itself) and step i is
  position i of the generator (shared by the heights, like an arc's poses). ``jitter`` / ``jitter_deg``
  move each frame's rig by a seeded offset of length U(0, jitter) in a uniform direction and turn it by
  U(0, jitter_deg) about a uniform axis through the camera, drawn per (seed, camera set, shot): the same
  cameras for every tree, the rig's stereo views moving together.

Every pose looks at the trunk axis at ``target_height`` (default: the camera's own height, a level
view); with ``orientation = "reference"`` (the seed's cameras) it has the rotation of the nominal pose
instead: facing the trunk axis horizontally (yaw stepped along the arc), pitched ``pitch_down_deg``
below the horizontal, the same rotation at every height and whatever the offset.

A **position** is a camera place on the ground plan: an arc pose (all its heights), the one place of a
``levels`` generator, a multiview pair's ring angle, a ``fixed`` entry; positions are numbered within the
camera set (generator after generator, from 0). ``View.position`` holds it; ``arc[0:4]`` at read time
(:mod:`orchardgen.dataset.select`) means positions 0-3.

``offset_max`` adds a seeded random offset to the rig position, depending on the seed and the camera set
only (the same seed gives the same cameras for every tree): ``offset_mode = "isotropic"`` (the default)
draws a uniform direction and a length uniform in [0, offset_max] per shot; ``"away"`` draws
a length uniform in [0, offset_max] once per position, shared by its heights, straight away from the tree
(horizontally, from the trunk axis, or a fixed camera's target, through the nominal position: the
camera's backward direction for a level view), so no camera comes closer than the set's distance;
``"row_normal"`` (the seed's code: ``move_camera.py`` adds U(0, 0.35) m to its world +y, "farther from the tree",
its cameras standing on +y; here they stand on −y) draws the same length once per position and adds it along
−y, away from the row's plane, with the camera's rotation left as the nominal pose had it (not re-aimed: a
camera off the arc's centre moves partly sideways, up to 0.35·sin 50° = 0.27 m at ±50°, so the trunk shifts in
its frame).
``stereo_baseline`` splits a pose into views ``l`` and ``r`` at ∓baseline/2 along the camera's right axis
(plus ``c`` at the pose itself with ``stereo_centre``, so mono and stereo frames of a rig share a pose); a
mono pose is view ``c``.

Every pose and lens is checked here, before anything renders: a pose that is not a finite rigid transform
(a ``fixed`` camera standing on its target, a position too large to compute with) or a lens whose K is not a
finite, sane pinhole matrix (or a fisheye polynomial that does not grow from the image centre) is a one-line
:class:`orchardgen.errors.InputError` naming the camera set.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from orchardgen import camera
from orchardgen.camera import Lens, look_at
from orchardgen.errors import InputError
from orchardgen.scene.recipe import CameraSet, ShotGen


@dataclass(frozen=True)
class View:
    camera_set: str
    shot: int
    view: str
    group: int  # index of the stereo/multi-view group within the camera set
    cam2world: np.ndarray  # OpenCV camera-to-world, 4×4
    lens: Lens
    box: bool
    fisheye: object = None  # orchardgen.fisheye.FisheyeLens for fisheye camera sets
    position: int = 0  # the camera position within the camera set (see the module notes)

    def frame_id(self, prefix: str) -> str:
        return f"{prefix}.{self.camera_set}.{self.shot:04d}.{self.view}"

    def group_id(self, prefix: str) -> str:
        return f"{prefix}.{self.camera_set}.g{self.group:04d}"


def name_key(name: str) -> int:
    """A stable 32-bit number for a name, for SeedSequence spawn keys."""
    return zlib.crc32(name.encode("utf-8"))


def _offset(seed: int, camera_set: str, shot: int, offset_max: float) -> np.ndarray:
    if offset_max <= 0:
        return np.zeros(3)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(name_key(camera_set), shot)))
    d = rng.normal(size=3)
    d /= camera.norm3(d)
    return d * rng.uniform(0.0, offset_max)


def away_from_tree(position, target) -> np.ndarray | None:
    """The horizontal unit vector from the target's vertical axis through ``position`` (None on the axis)."""
    d = np.asarray(position, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    d[2] = 0.0
    n = camera.norm3(d)
    return d / n if np.isfinite(n) and n > 1e-9 else None


def _position_offset(seed: int, camera_set: str, position: int, offset_max: float, direction) -> np.ndarray:
    """``offset_mode = "away"`` and ``"row_normal"``: ``direction`` times a length U(0, offset_max) drawn once per
    (seed, camera set, position) (the same length in both modes)."""
    if offset_max <= 0:
        return np.zeros(3)
    rng = np.random.default_rng(np.random.SeedSequence(
        seed, spawn_key=(name_key(camera_set), name_key("away"), position)))
    return np.asarray(direction, dtype=np.float64) * rng.uniform(0.0, offset_max)


def reference_rotation(away: np.ndarray, pitch_down_deg: float) -> np.ndarray:
    """The seed's camera rotation (OpenCV camera-to-world 3×3): facing ``-away`` (horizontal), pitched down."""
    p = np.radians(pitch_down_deg)
    fwd = -np.cos(p) * away + np.array([0.0, 0.0, -np.sin(p)])
    return look_at(np.zeros(3), fwd)[:3, :3]


def _ring(distance: float, angle_deg: float, height: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([distance * np.sin(a), -distance * np.cos(a), height])


def _angles(n: int, half: float) -> np.ndarray:
    return np.zeros(1) if n == 1 else np.linspace(-half, half, n)


def positions_of(g: ShotGen) -> int:
    """How many camera positions a generator has (see the module notes)."""
    return {"fixed": len(g.positions), "levels": 1, "arc": g.poses, "multiview": g.groups * g.pairs,
            "sequence": g.count}[g.type]


def _sequence_rig(g: ShotGen, h: float, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The nominal position and target of step ``i`` of a sequence at height ``h``."""
    th = h if g.target_height is None else g.target_height
    u = g.sequence_start() + i * g.step
    pos = np.array([u, -g.distance, h]) if g.path == "row" else _ring(g.distance, u, h)
    look = g.look or ("ahead" if g.path == "row" else "tree")
    target = np.array([pos[0], 0.0, th]) if look == "ahead" else np.array([0.0, 0.0, th])
    return pos, target


def _jitter(seed: int, camera_set: str, shot: int, jitter: float, jitter_deg: float) -> tuple | None:
    """A sequence frame's seeded jitter: (world offset, 3×3 rotation applied in the camera's frame), or None
    without jitter. All four draws are made whatever the sizes, so changing one size leaves the other's
    draws as they were."""
    if jitter <= 0 and jitter_deg <= 0:
        return None
    rng = np.random.default_rng(np.random.SeedSequence(
        seed, spawn_key=(name_key(camera_set), name_key("jitter"), shot)))
    d = rng.normal(size=3)
    length = rng.uniform(0.0, 1.0)
    axis = rng.normal(size=3)
    angle = rng.uniform(0.0, 1.0)
    return d / np.linalg.norm(d) * length * jitter, rotation(axis, np.radians(angle * jitter_deg))


def rotation(axis, angle: float) -> np.ndarray:
    """The 3×3 rotation by ``angle`` (radians) about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def _rigs(g: ShotGen):
    """(position, target, group index or None, group-local pair index or None, position index within the
    generator) for each pose of a generator, in order."""
    if g.type == "fixed":
        for i, p in enumerate(g.positions):
            yield np.array(p), np.array(g.targets[i if len(g.targets) > 1 else 0]), None, None, i
        return
    if g.type == "sequence":  # one group per height: the sequence
        for hi, h in enumerate(g.heights):
            for i in range(g.count):
                yield *_sequence_rig(g, h, i), hi, None, i
        return
    for h in g.heights:
        th = h if g.target_height is None else g.target_height
        target = np.array([0.0, 0.0, th])
        if g.type == "levels":
            yield _ring(g.distance, 0.0, h), target, None, None, 0
        elif g.type == "arc":
            for j, a in enumerate(_angles(g.poses, g.half_angle_deg)):
                yield _ring(g.distance, a, h), target, None, None, j
        else:  # multiview
            for gi, centre in enumerate(_angles(g.groups, g.half_angle_deg)):
                for k in range(g.pairs):
                    a = centre + (k - (g.pairs - 1) / 2.0) * g.pair_spacing_deg
                    yield _ring(g.distance, a, h), target, gi, k, gi * g.pairs + k


@dataclass(frozen=True)
class CameraLenses:
    """The lenses of a camera set, made once: the pinhole lens settings, the fisheye lens of a fisheye set
    (an OpenCV calibration converted to Cycles' polynomial) and that conversion's worst fit error in pixels."""

    pinhole: Lens
    fisheye: object = None  # orchardgen.fisheye.FisheyeLens
    opencv_fit_px: float | None = None


def camera_lenses(cs: CameraSet) -> CameraLenses:
    """A camera set's lenses (for an OpenCV fisheye calibration this runs the conversion: call it once per
    camera set and hand the result to :func:`expand`)."""
    W, H = cs.resolution
    i = cs.intrinsics
    lens = Lens(lens_mm=i.lens_mm, sensor_width_mm=i.sensor_width_mm, sensor_height_mm=i.sensor_height_mm,
                sensor_fit=i.sensor_fit, width=W, height=H, shift_x=i.shift[0], shift_y=i.shift[1])
    if i.model == "pinhole":
        check_K(camera.intrinsics(lens), W, H, f"camera_sets.{cs.name}.intrinsics")
        return CameraLenses(lens)
    fish, fit_px = fisheye_lens(cs)
    check_fisheye(fish, f"camera_sets.{cs.name}.intrinsics")
    return CameraLenses(lens, fish, fit_px)


def K_problem(K, width: int, height: int) -> str | None:
    """Why a 3×3 K is not a finite, sane pinhole matrix (the rule ``dataset validate`` applies to every
    frame's K), or None."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        return f"K is not 9 finite numbers: {K.tolist()}"
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[0, 1] == 0 and K[1, 0] == 0):
        return f"K is not a pinhole matrix with positive focal lengths: {K.round(3).tolist()}"
    if not (-width <= K[0, 2] <= 2 * width and -height <= K[1, 2] <= 2 * height):
        return (f"K's principal point ({K[0, 2]:.6g}, {K[1, 2]:.6g}) lies far outside the {width}x{height} image"
                " (the principal-point shift is too large)")
    return None


def check_K(K, width: int, height: int, where: str) -> None:
    why = K_problem(K, width, height)
    if why is not None:
        raise InputError(f"{where}: {why}")


def check_fisheye(lens, where: str) -> None:
    """A fisheye lens renders a usable image: its linear K is sane and, for Cycles' polynomial, the angle
    θ(r) = −(k0 + k1·r + … + k4·r⁴) grows strictly (and finitely) from the image centre out to the corners
    or to half the field of view, whichever comes first."""
    from orchardgen import fisheye

    if lens.model == "fisheye_polynomial":
        k = np.asarray(lens.k, dtype=np.float64)
        r_corner = float(np.hypot(lens.width, lens.height)) / 2.0 / lens.px_per_mm
        r = np.linspace(0.0, r_corner, 512)
        with np.errstate(all="ignore"):
            theta = -np.polyval(k[::-1], r)
            slope = -np.polyval((k[1:] * np.arange(1, 5))[::-1], r)
        inside = np.concatenate([[True], theta[:-1] < lens.fov / 2.0])  # up to the first sample past fov/2
        inside = np.logical_and.accumulate(inside)
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(theta[inside])) and np.all(slope[inside] > 0)):
            raise InputError(f"{where}: degenerate fisheye polynomial k = {[float(v) for v in k]}: the ray angle"
                             " θ = −(k0 + k1·r + … + k4·r⁴) must grow with the distance r from the image centre"
                             " (k1 < 0) out to the field of view")
    check_K(fisheye.linear_K(lens), lens.width, lens.height, where)


def check_pose(cam2world, where: str, position, target) -> None:
    """A camera pose must be a finite rigid transform (else Cycles renders garbage and K/pose are NaN)."""
    if not camera.is_rigid(cam2world, tol=1e-6):
        p = [float(v) for v in np.asarray(position, dtype=np.float64)]
        q = [float(v) for v in np.asarray(target, dtype=np.float64)]
        why = ("the position equals the target" if np.allclose(p, q, rtol=0, atol=1e-9)
               else "the position or target is not finite or too large to compute with")
        raise InputError(f"{where}: camera at {p} looking at {q} has no rigid pose ({why})")


def expand(cs: CameraSet, seed: int, lenses: CameraLenses | None = None) -> list[View]:
    """All views of a camera set, in a stable order (shot by shot, views within a shot). ``lenses``: the
    set's :func:`camera_lenses` when the caller already has them."""
    if lenses is None:
        lenses = camera_lenses(cs)
    lens, fish = lenses.pinhole, lenses.fisheye
    views: list[View] = []
    shot = 0
    group = -1
    base = 0  # the first position of the generator
    # Every pose is computed with numpy's floating-point warnings off and then checked (check_pose): a
    # position on the target or a huge coordinate is a one-line error, not a warning.
    with np.errstate(all="ignore"):
        for g in cs.shots:
            last_group_key = None
            for pos, target, gi, k, local in _rigs(g):
                where = f"camera_sets.{cs.name}: shot {shot}"
                away = None
                if g.offset_mode == "away" or g.orientation == "reference":
                    away = away_from_tree(pos, target)
                    if away is None:
                        raise InputError(f"{where}: the camera at {[float(v) for v in pos]} stands on the tree's"
                                         " vertical axis: no direction away from the tree")
                if g.offset_mode == "away":
                    off = _position_offset(seed, cs.name, base + local, g.offset_max, away)
                elif g.offset_mode == "row_normal":
                    off = _position_offset(seed, cs.name, base + local, g.offset_max, (0.0, -1.0, 0.0))
                else:
                    off = _offset(seed, cs.name, shot, g.offset_max)
                if g.orientation == "reference":
                    rig = np.eye(4)
                    rig[:3, :3] = reference_rotation(away, g.pitch_down_deg)
                    rig[:3, 3] = pos + off
                elif g.offset_mode == "row_normal":  # not re-aimed: the nominal pose's rotation, moved
                    rig = look_at(pos, target)
                    rig[:3, 3] = pos + off
                elif g.type == "sequence":
                    rig = look_at(pos, target)
                    jit = _jitter(seed, cs.name, shot, g.jitter, g.jitter_deg)
                    if jit is not None:
                        rig[:3, 3] += jit[0]
                        rig[:3, :3] = rig[:3, :3] @ jit[1]
                else:
                    rig = look_at(pos + off, target)
                check_pose(rig, where, pos + off, target)
                right = rig[:3, 0]
                if gi is None:
                    group += 1
                elif (id(g), pos[2], gi) != last_group_key:
                    group += 1
                    last_group_key = (id(g), pos[2], gi)
                if g.type == "multiview":
                    names = [(str(2 * k), -0.5), (str(2 * k + 1), 0.5)]
                elif g.stereo_baseline > 0:
                    names = ([("c", 0.0)] if g.stereo_centre else []) + [("l", -0.5), ("r", 0.5)]
                else:
                    names = [("c", 0.0)]
                for name, side in names:
                    m = rig.copy()
                    m[:3, 3] += right * side * g.stereo_baseline
                    # The rig is a checked rigid pose and m differs from it in its translation only: m is rigid
                    # exactly when that translation is finite (camera.is_rigid of m, without its cost).
                    if not np.isfinite(m[:3, 3]).all():
                        raise InputError(f"camera_sets.{cs.name}: shot {shot} view {name}: the stereo view's pose"
                                         " is not finite")
                    views.append(View(camera_set=cs.name, shot=shot, view=name, group=group, cam2world=m, lens=lens,
                                      box=cs.box, fisheye=fish, position=base + local))
                shot += 1
            base += positions_of(g)
    return views


def fisheye_lens(cs: CameraSet) -> tuple:
    """The fisheye lens of a camera set (OpenCV calibrations converted to Cycles' polynomial) and the
    conversion's worst fit error in pixels (None without a calibration)."""
    import math

    from orchardgen import fisheye

    i = cs.intrinsics
    W, H = cs.resolution
    if i.opencv_fisheye:
        fx, fy, cx, cy, *k = i.opencv_fisheye
        return fisheye.from_opencv(fx, fy, cx, cy, k, W, H, i.fov_deg, i.sensor_width_mm,
                                   where=f"camera_sets.{cs.name}.intrinsics.opencv_fisheye")
    return fisheye.FisheyeLens(i.model, W, H, math.radians(i.fov_deg), lens_mm=i.fisheye_lens_mm,
                               sensor_width_mm=i.sensor_width_mm, sensor_height_mm=i.sensor_height_mm,
                               sensor_fit=i.sensor_fit, k=tuple(i.polynomial)), None
