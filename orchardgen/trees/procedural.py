"""Seeded procedural trees: Envy (tall spindle on a planar trellis), UFO (horizontal trunk with upright
shoots) and a tiny test tree.

Tree-local frame: trunk base at the origin, z up, the row (trellis plane) along x, y out of the plane.
Every random choice comes from ``numpy.random.SeedSequence(seed, spawn_key=(arch, index))``, so a tree
depends only on (architecture, seed, index) and the same arguments give byte-identical files.

Each axis (trunk, scaffold, shoot, spur) is grown as a polyline of equal steps with a smooth random
bend, then cut into cylinders with a linear taper from base radius to tip radius. A child axis starts
on its parent's axis line and its first cylinder's parent is the parent cylinder it starts on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchardgen.camera import cross3, norm3
from orchardgen.errors import InputError
from orchardgen.trees.model import KINDS, Tree, from_arrays

ARCHES = {"envy": 1, "ufo": 2, "tiny": 3}
#: Bump when the algorithm changes the trees it makes for the same arguments.
GENERATOR_VERSION = 1


def tree_id_for(arch: str, seed: int, index: int) -> str:
    return f"{arch}_s{seed}_{index:03d}"


@dataclass
class _Builder:
    kind: list = field(default_factory=list)
    part: list = field(default_factory=list)
    parent: list = field(default_factory=list)
    start: list = field(default_factory=list)
    end: list = field(default_factory=list)
    r0: list = field(default_factory=list)
    r1: list = field(default_factory=list)
    counters: dict = field(default_factory=dict)

    def axis(self, prefix: str, kind: str, points: np.ndarray, r_base: float, r_tip: float,
             parent_row: int) -> list[int]:
        """Add the cylinders of one polyline (m+1 points → m cylinders); return their rows."""
        self.counters[prefix] = self.counters.get(prefix, 0) + 1
        name = f"{prefix}_{self.counters[prefix]}"
        seg = _row_norms(np.diff(points, axis=0))
        s = np.concatenate([[0.0], np.cumsum(seg)])
        total = s[-1]
        radius = r_base + (r_tip - r_base) * s / total
        m, row = len(points) - 1, len(self.kind)
        self.kind.extend([KINDS[kind]] * m)
        self.part.extend([name] * m)
        self.parent.extend([parent_row, *range(row, row + m - 1)])  # the first on its parent, then a chain
        self.start.extend(points[:-1])
        self.end.extend(points[1:])
        self.r0.extend(radius[:-1])
        self.r1.extend(radius[1:])
        return list(range(row, row + m))

    def tree(self, tree_id: str, arch: str, source: dict) -> Tree:
        architecture = arch if arch in ("envy", "ufo") else "other"
        return from_arrays(tree_id, architecture, kind=self.kind, part=self.part, parent=self.parent,
                           start=np.array(self.start), end=np.array(self.end), radius_start=self.r0,
                           radius_end=self.r1, source=source)


# Lengths come from orchardgen.camera.norm3 (the same on every machine, unlike the BLAS dot product behind
# np.linalg.norm of a vector), cross products from orchardgen.camera.cross3 (np.cross's operations, without its
# overhead: a tree makes some 40,000 calls), and row lengths from the helper below.

def _row_norms(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a, axis=1)`` of float64 rows: the root of the row sums of the squares."""
    return np.sqrt(np.add.reduce(a * a, axis=1))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / norm3(v)


def _polyline(rng, origin, direction, length: float, step: float, bend: float = 0.0,
              pull=None, pull_gain: float = 0.0) -> np.ndarray:
    """Points from ``origin`` along ``direction``: about ``length`` metres in equal ``step``s (the last
    one shortened to hit the length exactly). ``bend`` is the rms turn per metre (radians), smoothed;
    ``pull`` is a direction the axis is steered towards with ``pull_gain`` per metre."""
    m = max(1, int(np.ceil(length / step - 1e-9)))
    steps = np.full(m, step)
    steps[-1] = length - step * (m - 1)
    d = _unit(direction).tolist()
    p = np.asarray(origin, dtype=np.float64).tolist()
    turn = rng.normal(0.0, 1.0, size=(m, 3)).tolist()
    # Smooth the turn sequence so the axis curves rather than zig-zags. (Per component in Python floats: the
    # same operations as on 3-vectors, a tenth of the time.)
    for i in range(1, m):
        turn[i] = [0.7 * a + 0.3 * b for a, b in zip(turn[i - 1], turn[i])]
    toward = None if pull is None else _unit(pull).tolist()
    pts = np.empty((m + 1, 3))
    pts[0] = p
    for i, s in enumerate(steps.tolist()):
        d = [x + t * bend * s for x, t in zip(d, turn[i])]
        if toward is not None:
            g = min(1.0, pull_gain * s)
            d = [x + (w - x) * g for x, w in zip(d, toward)]
        n = norm3(d)
        d = [x / n for x in d]
        p = [a + x * s for a, x in zip(p, d)]
        pts[i + 1] = p
    return pts


def _point_on(points: np.ndarray, t: float) -> tuple[np.ndarray, int, np.ndarray]:
    """Point at arc-length fraction ``t`` of a polyline, the segment index it lies on, and the tangent."""
    seg = _row_norms(np.diff(points, axis=0))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.clip(t, 0.0, 1.0) * s[-1]
    i = int(np.clip(np.searchsorted(s, target, side="right") - 1, 0, len(seg) - 1))
    f = (target - s[i]) / seg[i]
    return points[i] + f * (points[i + 1] - points[i]), i, _unit(points[i + 1] - points[i])


def _perpendicular(rng, tangent: np.ndarray, lift: float, plane_bias: float) -> np.ndarray:
    """A direction roughly perpendicular to ``tangent``, tilted up by ``lift``, kept near the x–z plane
    by ``plane_bias`` (0: any azimuth, 1: in the plane)."""
    a = rng.uniform(0, 2 * np.pi)
    helper = np.array([0.0, 1.0, 0.0]) if abs(tangent[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = _unit(cross3(tangent, helper))
    v = cross3(tangent, u)
    d = np.cos(a) * u + np.sin(a) * v
    d[1] *= 1.0 - plane_bias
    d[2] += lift
    return _unit(d)


def _spur(b: _Builder, rng, parent_pts, parent_rows, t, *, step, length_range, lift, plane_bias,
          y_limit, r_base_range=(0.005, 0.0065), r_tip=0.003):
    p, i, tangent = _point_on(parent_pts, t)
    d = _perpendicular(rng, tangent, lift, plane_bias)
    length = rng.uniform(*length_range)
    pts = _polyline(rng, p, d, length, step, bend=0.6)
    if y_limit is not None:
        pts[:, 1] = np.clip(pts[:, 1], -y_limit, y_limit)
        keep = np.concatenate([[True], _row_norms(np.diff(pts, axis=0)) > 1e-4])
        pts = pts[keep]
        if len(pts) < 2:
            return
    b.axis("spur", "spur", pts, rng.uniform(*r_base_range), r_tip, parent_rows[i])


# --------------------------------------------------------------------------------------------- Envy

def _envy(rng) -> _Builder:
    b = _Builder()
    height = rng.uniform(3.7, 3.95)
    trunk_pts = _polyline(rng, [0, 0, 0], [0, 0, 1], height, 0.05, bend=0.05, pull=[0, 0, 1], pull_gain=0.5)
    r_trunk0 = rng.uniform(0.014, 0.016)
    trunk = b.axis("trunk", "trunk", trunk_pts, r_trunk0, 0.005, -1)
    y_lim = 0.35

    scaffolds = []
    levels = np.arange(0.45, height - 0.55, 0.21) + rng.uniform(-0.04, 0.04)
    side = rng.choice([-1.0, 1.0])
    for z in levels:
        frac = z / height
        p, i, _ = _point_on(trunk_pts, frac)
        reach = (2.2 - 1.5 * frac) * rng.uniform(0.88, 1.0)  # spindle: long low, short high
        elev = np.radians(rng.uniform(6, 18) + 14 * frac)
        horiz = reach / np.cos(elev)
        y_dir = rng.uniform(-0.08, 0.08)
        d = np.array([side * np.cos(elev), y_dir, np.sin(elev)])
        pts = _polyline(rng, p, d, horiz, 0.05, bend=0.12, pull=[side, 0, 0.35], pull_gain=0.15)
        pts[:, 0] = np.clip(pts[:, 0], -1.95, 1.95)
        pts[:, 1] = np.clip(pts[:, 1], -y_lim + 0.05, y_lim - 0.05)
        pts = pts[np.concatenate([[True], _row_norms(np.diff(pts, axis=0)) > 1e-3])]
        r_here = r_trunk0 + (0.005 - r_trunk0) * frac
        rows = b.axis("branch", "branch", pts, min(0.011, 0.75 * r_here + 0.002), 0.0035, trunk[i])
        scaffolds.append((pts, rows))
        side = -side

    shoots = []
    for pts, rows in scaffolds:
        for _ in range(rng.integers(1, 3)):
            p, i, _ = _point_on(pts, rng.uniform(0.3, 0.8))
            d = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.1, 0.1), 1.0])
            spts = _polyline(rng, p, d, rng.uniform(0.3, 0.6), 0.05, bend=0.2)
            spts[:, 1] = np.clip(spts[:, 1], -y_lim, y_lim)
            srows = b.axis("nontrunk", "branch", spts, 0.005, 0.003, rows[i])
            shoots.append((spts, srows))

    spur_kw = dict(step=0.05, length_range=(0.07, 0.22), lift=0.5, plane_bias=0.6, y_limit=y_lim)
    for t in np.arange(0.12, 0.97, 0.035):
        _spur(b, rng, trunk_pts, trunk, t + rng.uniform(-0.01, 0.01), **spur_kw)
    for pts, rows in scaffolds + shoots:
        total = _row_norms(np.diff(pts, axis=0)).sum()
        n = max(1, int(total / 0.1))
        for t in (np.arange(n) + rng.uniform(0.3, 0.7, size=n)) / n:
            _spur(b, rng, pts, rows, t, **spur_kw)
    return b


# --------------------------------------------------------------------------------------------- UFO

def _ufo(rng) -> _Builder:
    b = _Builder()
    z_trunk = rng.uniform(0.32, 0.38)
    run = rng.uniform(2.6, 2.9)
    # The trunk rises from the ground, bends over and runs along +x at z_trunk.
    rise = np.array([[0.0, 0.0, z] for z in np.arange(0.0, z_trunk - 0.1, 0.02)])
    arc_c = np.array([0.1, 0.0, z_trunk - 0.1])
    ang = np.linspace(np.pi, np.pi / 2, 9)[1:]
    arc = np.stack([arc_c[0] + 0.1 * np.cos(ang), np.zeros_like(ang), arc_c[2] + 0.1 * np.sin(ang)], axis=1)
    xs = np.arange(0.12, run, 0.02)
    flat = np.stack([xs, rng.normal(0, 0.002, xs.size).cumsum() * 0.2, np.full(xs.size, z_trunk)], axis=1)
    trunk_pts = np.concatenate([rise, arc, flat])
    trunk = b.axis("trunk", "trunk", trunk_pts, rng.uniform(0.019, 0.021), 0.014, -1)

    n_shoots = int(rng.integers(9, 11))
    xs = np.linspace(0.3, run - 0.1, n_shoots) + rng.uniform(-0.03, 0.03, n_shoots)
    shoots = []
    for x in xs:
        i = int(np.argmin(_row_norms(trunk_pts[:-1] - [x, 0, z_trunk])))
        p = trunk_pts[i]
        d = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.05, 0.05), 1.0])
        pts = _polyline(rng, p, d, rng.uniform(1.8, 2.3), 0.02, bend=0.1, pull=[0, 0, 1], pull_gain=0.3)
        rows = b.axis("branch", "branch", pts, rng.uniform(0.009, 0.011), 0.004, trunk[i])
        shoots.append((pts, rows))

    tertiary = []
    for pts, rows in shoots:
        for _ in range(int(rng.integers(1, 3))):
            p, i, tan = _point_on(pts, rng.uniform(0.2, 0.7))
            d = _perpendicular(rng, tan, 0.8, 0.7)
            tpts = _polyline(rng, p, d, rng.uniform(0.2, 0.4), 0.02, bend=0.3)
            trows = b.axis("tertiarybranch", "branch", tpts, 0.005, 0.003, rows[i])
            tertiary.append((tpts, trows))

    spur_kw = dict(step=0.01, length_range=(0.05, 0.14), lift=0.4, plane_bias=0.5, y_limit=None,
                   r_base_range=(0.0045, 0.0065))
    for pts, rows in shoots + tertiary:
        total = _row_norms(np.diff(pts, axis=0)).sum()
        n = max(1, int(total / 0.135))
        for t in (np.arange(n) + rng.uniform(0.3, 0.7, size=n)) / n:
            _spur(b, rng, pts, rows, t, **spur_kw)
    return b


# --------------------------------------------------------------------------------------------- tiny

def _tiny(rng) -> _Builder:
    """At most 40 cylinders: a 1.2 m trunk, two branches and a few spurs, thick enough to see in 160 px."""
    b = _Builder()
    trunk_pts = _polyline(rng, [0, 0, 0], [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 1.0], 1.2, 0.2,
                          bend=0.05)
    trunk = b.axis("trunk", "trunk", trunk_pts, 0.03, 0.018, -1)
    branches = []
    for t, side in ((0.45, -1.0), (0.72, 1.0)):
        p, i, _ = _point_on(trunk_pts, t + rng.uniform(-0.03, 0.03))
        elev = np.radians(rng.uniform(25, 40))
        d = [side * np.cos(elev), rng.uniform(-0.1, 0.1), np.sin(elev)]
        pts = _polyline(rng, p, d, 0.5, 0.1, bend=0.1)
        branches.append((pts, b.axis("branch", "branch", pts, 0.012, 0.006, trunk[i])))
    kw = dict(step=0.04, length_range=(0.07, 0.08), lift=0.3, plane_bias=0.3, y_limit=None)
    for t in (0.3, 0.9):
        _spur(b, rng, trunk_pts, trunk, t, **kw)
    for pts, rows in branches:
        for t in (0.4, 0.8):
            _spur(b, rng, pts, rows, t, **kw)
    return b


_BUILDERS = {"envy": _envy, "ufo": _ufo, "tiny": _tiny}


def generate(arch: str, seed: int, index: int = 0) -> Tree:
    """The ``index``-th tree of architecture ``arch`` for ``seed``."""
    if arch not in ARCHES:
        raise InputError(f"--arch: must be one of {', '.join(ARCHES)}, got {arch!r}")
    if seed < 0 or index < 0:
        raise InputError(f"--seed: must be a non-negative integer, got {seed if seed < 0 else index}")
    ss = np.random.SeedSequence(seed, spawn_key=(ARCHES[arch], index))
    rng = np.random.default_rng(ss)
    builder = _BUILDERS[arch](rng)
    source = {
        "generator": "orchardgen.trees.procedural",
        "generator_version": GENERATOR_VERSION,
        "arch": arch,
        "seed": seed,
        "index": index,
    }
    return builder.tree(tree_id_for(arch, seed, index), arch, source)
