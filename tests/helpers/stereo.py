"""Synthetic stereo views for the sensor tests: a textured plane seen by a rectified rig, as grey and RGB images."""

import cv2
import numpy as np

W, H = 640, 360
K = np.array([[620.0, 0.0, 330.5], [0.0, 620.0, 175.25], [0.0, 0.0, 1.0]])


def noise_texture():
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


def noisy_metric_set(ref, name: str) -> str:
    """Write a noisy, biased metric prediction set ``name`` for every frame of the dataset ``ref`` (1.3 × depth,
    5 m where there is none, N(0, 0.05) noise, seed 0): the refiners' test input."""
    import numpy as np

    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer

    ds = dataset.open(ref)
    rng = np.random.default_rng(0)
    with Writer(ref, name, "metric", {"test": True}) as w:
        for e in ds.shards:
            w.write_task(e["task_id"], ((f["frame_id"], np.where(f["depth"] > 0, f["depth"] * 1.3, 5.0)
                                         + rng.normal(0, 0.05, f["depth"].shape)) for f in ds.rows(e)))
        w.finish([], [])
    return name
