"""Triangle meshes of scene primitives (numpy): plane, box, UV sphere. Tree and post/wire cylinders
come from :mod:`orchardgen.trees.mesh`."""

from __future__ import annotations

import numpy as np


def plane(size: float, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A square of side ``size`` centred on the origin at height ``z``, facing +z."""
    h = size / 2.0
    v = np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


def box(size) -> tuple[np.ndarray, np.ndarray]:
    """A closed box centred on the origin with edge lengths ``size`` = (sx, sy, sz), outward normals."""
    sx, sy, sz = (float(s) / 2.0 for s in size)
    v = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)], dtype=np.float64)
    # vertex index = x_bit + 2*y_bit + 4*z_bit
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    return v, np.array(f, dtype=np.int64)


def sphere(center, radius: float, rings: int = 48, segments: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere; vertices lie on the true sphere."""
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = 2 * np.pi * np.arange(segments) / segments
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    ring = np.stack([st * np.cos(ph), st * np.sin(ph), np.broadcast_to(ct, (rings - 1, segments))], axis=2)
    v = np.concatenate([[[0, 0, 1]], ring.reshape(-1, 3), [[0, 0, -1]]]) * radius + np.asarray(center, float)
    f = []
    n = segments
    for j in range(n):
        f.append((0, 1 + j, 1 + (j + 1) % n))
    for i in range(rings - 2):
        a, b = 1 + i * n, 1 + (i + 1) * n
        for j in range(n):
            k = (j + 1) % n
            f += [(a + j, b + j, b + k), (a + j, b + k, a + k)]
    last = len(v) - 1
    base = 1 + (rings - 2) * n
    for j in range(n):
        f.append((last, base + (j + 1) % n, base + j))
    return v, np.array(f, dtype=np.int64)


def transform(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ np.asarray(m)[:3, :3].T + np.asarray(m)[:3, 3]
