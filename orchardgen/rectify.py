"""Pinhole views of fisheye frames (``orchardgen dataset rectify``).

The output camera has the fisheye's pose and a centred pinhole K with the chosen horizontal field of
view. Every output pixel's ray is projected into the fisheye image (:func:`rectify_view`):

* RGB is sampled bilinearly;
* labels, and the pruning ground truth (:data:`orchardgen.vocab.PIXEL_MAPS`), by nearest neighbour (one
  shared pick of the source pixel, so that a pixel's part, cylinder, radius and class come from the same
  fisheye pixel and a part's kind is still its pixel's class; a radius is never interpolated across parts);
* the range depth bilinearly where the four neighbours are one surface (same label, same part where the frame
  has part ids, all hit) and by nearest neighbour elsewhere; range becomes planar z by the output ray's cosine.

Pixels whose ray lies outside the fisheye's field of view see nothing (depth, labels and ids 0).

The **parts table** (:func:`rectify_parts`) keeps every part's id, name, kind, parent, ``cut_point_world``,
``base_diameter`` and ``length`` (properties of the tree, not of the view) and recomputes, through the new K and
the same pose, what depends on the view (:func:`orchardgen.trees.parts.parts_table`, the rule the renderer's
frames use): ``cut_point_px`` (its projection; null behind the camera), ``cut_point_depth`` (planar z),
``pixels`` (counted in the rectified ``part_ids``) and ``cut_visible`` (inside the new frame, its nearest pixel
shows the part or its parent, and the rectified depth there agrees with the cut point's depth).

What a rectified frame holds, column by column of :data:`orchardgen.dataset.columns.COLUMNS`:

* carried as they are (in the frame JSON): ``tree_id``, ``split``, ``material``, ``camera_set``, ``shot``,
  ``view``, ``group_id``, ``cam2world`` (the same pose), ``tree_to_world``, ``box_present``, ``box_to_world``,
  ``seed`` and the rest of the metadata (lighting, render settings, recipe, versions);
* recomputed: ``frame_id`` (``<fisheye frame id>.rect``; the JSON's ``frame_id`` is the new one, the source's is
  in ``rectified_from``), ``width``, ``height``, ``K``, ``camera_model`` (pinhole), ``depth_kind`` (planar),
  ``camera_params`` (the pinhole K and size), ``rgb``, ``depth``, ``labels``, ``part_ids``, ``cylinder_ids``,
  ``radius``, ``parts``; the fisheye's lens (``camera_params``, and ``opencv_fisheye_fit_worst_px`` where there
  is one) moves into ``rectified_from`` with the field of view used;
* omitted on purpose: ``rgb_qoi``, ``rgb_zstd``, ``labels_zstd`` (other encodings of ``rgb`` and ``labels``:
  the per-frame layout writes PNG files, and a shard made from them picks its own codec) and the frame's
  ``timings`` (render timings of the fisheye frame, not of this view; shards leave them out as well).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from orchardgen import fisheye
from orchardgen.errors import InputError
from orchardgen.vocab import PIXEL_MAP_NAMES

#: Output sizes accepted (checked before anything of that size is allocated: a view takes ~100 bytes a pixel).
MIN_SIDE, MAX_SIDE = 8, 16384
MAX_PIXELS = 1 << 25
#: Metadata keys that describe the fisheye lens (beside ``camera_params``): moved into ``rectified_from``.
_LENS_KEYS = ("opencv_fisheye_fit_worst_px",)


def check_size(width: int, height: int, where: str = "--width/--height") -> None:
    """Refuse an output size outside MIN_SIDE..MAX_SIDE per side or over MAX_PIXELS pixels."""
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or not MIN_SIDE <= v <= MAX_SIDE:
            raise InputError(f"{where}: {name} must be an integer in {MIN_SIDE}..{MAX_SIDE}, got {v!r}")
    if width * height > MAX_PIXELS:
        raise InputError(f"{where}: {width}x{height} is more than {MAX_PIXELS} pixels")


def pinhole_K(width: int, height: int, hfov_deg: float) -> np.ndarray:
    if not 1.0 <= hfov_deg < 179.0:
        raise InputError(f"--fov-deg: must be in [1, 179), got {hfov_deg}")
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def rectify_view(lens: fisheye.FisheyeLens, rgb, range_depth, labels, K: np.ndarray, width: int, height: int,
                 instances: dict | None = None) -> dict:
    """The pinhole view with intrinsics K of a fisheye frame: ``rgb``, planar ``depth``, ``labels`` and, with
    ``instances`` (the frame's per-pixel maps, :data:`orchardgen.vocab.PIXEL_MAPS`), those maps (same dtypes)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    norm = np.linalg.norm(rays, axis=-1)
    px, inside = fisheye.project(lens, rays.reshape(-1, 3))
    mx = px[:, 0].reshape(height, width)
    my = px[:, 1].reshape(height, width)
    inside = inside.reshape(height, width)
    H, W = labels.shape
    # Nearest neighbour: one pick of the source pixel for every map that must not be interpolated.
    ni, nj = np.floor(my + 0.5).astype(np.int64), np.floor(mx + 0.5).astype(np.int64)
    hit = inside & (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
    ni, nj = np.clip(ni, 0, H - 1), np.clip(nj, 0, W - 1)

    def nearest(a):
        return np.where(hit, a[ni, nj], 0).astype(a.dtype)

    out_rgb = cv2.remap(rgb, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    d = range_depth.astype(np.float32)
    lin = cv2.remap(d, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # One surface under the bilinear footprint: the labels (and parts) of the 4 neighbours agree and all were hit.
    x0, y0 = np.floor(mx).astype(np.int64), np.floor(my).astype(np.int64)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    xs, ys = np.clip(x0, 0, W - 2), np.clip(y0, 0, H - 2)

    def same4(a):
        a00 = a[ys, xs]
        return (a00 == a[ys, xs + 1]) & (a00 == a[ys + 1, xs]) & (a00 == a[ys + 1, xs + 1])

    d4 = np.minimum.reduce([d[ys, xs], d[ys, xs + 1], d[ys + 1, xs], d[ys + 1, xs + 1]])
    smooth = ok & same4(labels) & (d4 > 0)
    if instances is not None:
        smooth &= same4(instances["part_ids"])
    rng = np.where(smooth, lin, nearest(d))
    out = {"rgb": out_rgb,
           "depth": np.where(inside & (rng > 0), rng / norm, 0.0).astype(np.float32),
           "labels": nearest(labels).astype(np.uint8)}
    if instances is not None:
        for k in PIXEL_MAP_NAMES:
            out[k] = nearest(np.asarray(instances[k]))
    return out


def rectify(lens: fisheye.FisheyeLens, rgb, range_depth, labels, K: np.ndarray, width: int, height: int):
    """(rgb, planar depth, labels) of the pinhole view with intrinsics K (:func:`rectify_view`)."""
    v = rectify_view(lens, rgb, range_depth, labels, K, width, height)
    return v["rgb"], v["depth"], v["labels"]


def rectify_parts(parts: list[dict], part_ids: np.ndarray, depth: np.ndarray, K: np.ndarray,
                  cam2world: np.ndarray) -> list[dict]:
    """The parts table of a rectified view (see the module docstring) from the fisheye frame's table."""
    from orchardgen.trees import parts as pruning

    n = len(parts)
    cut = np.array([p["cut_point_world"] if p.get("cut_point_world") is not None else [np.nan] * 3
                    for p in parts], dtype=np.float64).reshape(n, 3)
    table = pruning.Parts(
        names=[p["part"] for p in parts], kinds=[p["kind"] for p in parts],
        parent=np.array([-1 if p.get("parent") is None else int(p["parent"]) - 1 for p in parts], dtype=np.int64),
        root=np.zeros(n, dtype=np.int64), of_row=np.zeros(0, dtype=np.int64), cut=cut,
        base_radius=np.array([p["base_diameter"] / 2.0 for p in parts], dtype=np.float64),
        length=np.array([p["length"] for p in parts], dtype=np.float64))
    new = pruning.parts_table(table, part_ids, depth, np.asarray(K, np.float64), np.asarray(cam2world, np.float64),
                              np.eye(4))
    # Fields of the tree stay exactly as the fisheye frame stored them (and any field this module does not know).
    view_fields = ("cut_point_px", "cut_point_depth", "pixels", "cut_visible")
    return [{**old, **{k: rec[k] for k in view_fields}} for old, rec in zip(parts, new)]


def _check_parts(parts, frame_id: str) -> None:
    if not isinstance(parts, list) or any(not isinstance(p, dict) or p.get("id") != i + 1 for i, p in enumerate(parts)):
        raise InputError(f"frame {frame_id}: parts: must be a list of records with ids 1, 2, ...")
    for p in parts:
        for key in ("part", "kind", "base_diameter", "length"):
            if key not in p:
                raise InputError(f"frame {frame_id}: parts[{p['id'] - 1}]: {key} missing")


def rectify_dataset(data_dir, out_dir, hfov_deg: float = 90.0, width: int | None = None, height: int | None = None,
                    split: str | None = None) -> int:
    """Write pinhole views of every fisheye frame in the per-frame layout (with its pruning ground truth where
    it has one: ``<id>.parts.exr`` and the JSON's ``parts``); returns the frame count."""
    from orchardgen import camera, dataset, frames

    ds = dataset.open(data_dir)
    n = 0
    for f in ds.frames(split=split):
        if not str(f.get("camera_model", "pinhole")).startswith("fisheye"):
            continue
        p = dict(f["camera_params"])
        lens = camera.lens_from(f["camera_model"], p)
        W, H = width or lens.width, height or lens.height
        check_size(W, H, "--width/--height" if width and height else f"frame {f['frame_id']}: the fisheye's size")
        K = pinhole_K(W, H, hfov_deg)
        has_gt = all(f.get(k) is not None for k in PIXEL_MAP_NAMES)
        instances = {k: f[k] for k in PIXEL_MAP_NAMES} if has_gt else None
        view = rectify_view(lens, f["rgb"], f["depth"], f["labels"], K, W, H, instances)
        new_id = f["frame_id"] + ".rect"
        meta = dict(f["meta"])
        source = {"frame_id": f["frame_id"], "camera_model": lens.model, "camera_params": p, "hfov_deg": hfov_deg}
        source.update({k: meta.pop(k) for k in _LENS_KEYS if k in meta})
        meta.update({"frame_id": new_id, "K": K.tolist(), "camera_model": "pinhole", "depth_kind": "planar",
                     "width": W, "height": H, "rectified_from": source,
                     "camera_params": {"K": K.tolist(), "width": W, "height": H}})
        meta.pop("parts", None)
        if f.get("parts") is not None:
            _check_parts(f["parts"], f["frame_id"])
            pid = view["part_ids"] if has_gt else np.zeros((H, W), np.int32)
            meta["parts"] = rectify_parts(f["parts"], pid, view["depth"], K, f["cam2world"])
        frames.write(out_dir, new_id, view["rgb"], view["depth"], view["labels"], meta,
                     {k: view[k] for k in PIXEL_MAP_NAMES} if has_gt else None)
        n += 1
    if n == 0:
        raise InputError(f"{data_dir}: no fisheye frames to rectify")
    return n
