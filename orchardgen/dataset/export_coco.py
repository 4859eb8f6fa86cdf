"""``dataset export --format coco``: COCO instance segmentation of the tree parts.

``OUT/images/<frame_id>.png`` and ``OUT/annotations.json`` in COCO's instance-segmentation format, as ``pycocotools``,
Detectron2 and YOLO converters read it: categories ``trunk`` (1), ``branch`` (2), ``spur`` (3) (the label ids); one
annotation per part seen in the frame (``pixels`` > 0) with its mask as compressed RLE (``segmentation``), ``area`` =
its pixel count, ``bbox``, ``iscrowd`` 0, and its cut point as the one keypoint ``cut_point``: ``[u, v, 2]`` visible,
``[u, v, 1]`` in the frame but hidden, ``[0, 0, 0]`` none (the trunk) or outside the frame; ``u, v`` in pixel-index
coordinates (pixel centres at integers, as COCO keypoints and OpenCV). Each annotation also carries ``part``,
``part_id``, ``base_diameter``, ``length``, ``cut_point_depth`` and ``cut_point_world``; each image ``frame_id``,
``tree_id``, ``split``, ``camera_set``. Frames without pruning ground truth (shards before ``orchardgen.shard/3``) are
left out and counted.

**Scoring with COCOeval.** A frame of an Envy tree has about 180 parts in view, more than ``COCOeval``'s default
of 100 detections per image (``params.maxDets = [1, 10, 100]``): with the default, even the ground truth scored
against itself stays below AP 1. ``info`` records ``max_annotations_per_image``; set
``E.params.maxDets = [1, 10, info["max_annotations_per_image"]]`` (``info["coco_eval"]`` holds those values).
For the ``keypoints`` task, the one keypoint's OKS sigma is ``info["coco_eval"]["kpt_oks_sigmas"]`` (set
``E.params.kpt_oks_sigmas`` to it; pycocotools' default has 17 sigmas for people).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orchardgen import atomic, ids
from orchardgen import frames as frames_mod
from orchardgen.errors import InputError
from orchardgen.vocab import KIND_LABELS

CATEGORIES = [{"id": i, "name": k} for k, i in KIND_LABELS.items()]
CATEGORY_OF_KIND = {c["name"]: c["id"] for c in CATEGORIES}


def _boxes(part_ids: np.ndarray) -> dict[int, tuple[int, int, int, int]]:
    """id → (y0, y1, x0, x1) bounding slices of each non-zero id."""
    v, u = np.nonzero(part_ids)
    if v.size == 0:
        return {}
    ids = part_ids[v, u]
    order = np.argsort(ids, kind="stable")
    ids, v, u = ids[order], v[order], u[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    y0, y1 = np.minimum.reduceat(v, starts), np.maximum.reduceat(v, starts)
    x0, x1 = np.minimum.reduceat(u, starts), np.maximum.reduceat(u, starts)
    return {int(ids[s]): (int(a), int(b) + 1, int(c), int(d) + 1) for s, a, b, c, d in zip(starts, y0, y1, x0, x1)}


def frame_annotations(part_ids: np.ndarray, parts: list[dict], image_id: int, first_id: int) -> list[dict]:
    """The COCO annotations of one frame (one per part with pixels), ids from ``first_id``."""
    from pycocotools import mask as mask_utils

    H, W = part_ids.shape
    boxes = _boxes(part_ids)
    canvas = np.zeros((H, W), dtype=np.uint8, order="F")
    out = []
    for p in parts:
        box = boxes.get(int(p["id"]))
        if box is None:
            continue
        y0, y1, x0, x1 = box
        canvas[y0:y1, x0:x1] = part_ids[y0:y1, x0:x1] == p["id"]
        rle = mask_utils.encode(canvas)
        canvas[y0:y1, x0:x1] = 0
        area = int(mask_utils.area(rle))
        uv = p.get("cut_point_px")
        inside = uv is not None and -0.5 <= uv[0] < W - 0.5 and -0.5 <= uv[1] < H - 0.5
        kp = [float(uv[0]), float(uv[1]), 2 if p.get("cut_visible") else 1] if inside else [0.0, 0.0, 0]
        out.append({
            "id": first_id + len(out), "image_id": image_id, "category_id": CATEGORY_OF_KIND[p["kind"]],
            "segmentation": {"size": [H, W], "counts": rle["counts"].decode("ascii")},
            "area": area, "bbox": [float(x) for x in mask_utils.toBbox(rle)], "iscrowd": 0,
            "keypoints": kp, "num_keypoints": int(kp[2] > 0),
            "part": p["part"], "part_id": int(p["id"]), "base_diameter": p.get("base_diameter"),
            "length": p.get("length"), "cut_point_depth": p.get("cut_point_depth"),
            "cut_point_world": p.get("cut_point_world"),
        })
    return out


#: OKS sigma of the cut point for COCOeval's keypoints task: a cut point within about one spur diameter scores well.
CUT_POINT_OKS_SIGMA = 0.05


def write_coco(ds, frames, out: Path) -> dict:
    """COCO instance segmentation of ``frames`` into ``out``; returns counts (frames, annotations, skipped)."""
    import importlib.util

    if importlib.util.find_spec("pycocotools") is None:
        raise InputError("--format coco: needs pycocotools (pip install pycocotools)")
    outp = Path(out)
    images, annotations, skipped, most = [], [], 0, 0
    for f in frames:
        if f.get("part_ids") is None or f.get("parts") is None:
            skipped += 1
            continue
        image_id = len(images) + 1
        img = ids.join(outp / "images", "frame", f["frame_id"], ".png", where="frame_id")
        atomic.write_bytes(img, frames_mod.encode_png(f["rgb"]))
        images.append({"id": image_id, "file_name": f"images/{img.name}", "width": int(f["width"]),
                       "height": int(f["height"]), "frame_id": f["frame_id"], "tree_id": f["tree_id"],
                       "split": f["split"], "camera_set": f["camera_set"]})
        anns = frame_annotations(f["part_ids"], f["parts"], image_id, len(annotations) + 1)
        most = max(most, len(anns))
        annotations += anns
    if not images:
        raise InputError(f"{ds.root}: no frames with pruning ground truth to export"
                         f"{f' ({skipped} frames without it)' if skipped else ''}")
    doc = {
        "info": {"description": f"orchardgen dataset {ds.manifest.get('name')}: tree parts",
                 "version": ds.manifest.get("schema"), "keypoints": "cut_point: where the part leaves its parent",
                 "max_annotations_per_image": most,
                 "coco_eval": {"maxDets": [1, 10, max(100, most)], "kpt_oks_sigmas": [CUT_POINT_OKS_SIGMA]}},
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": [{**c, "supercategory": "tree", "keypoints": ["cut_point"], "skeleton": []}
                       for c in CATEGORIES],
    }
    atomic.write_json(outp / "annotations.json", doc, indent=None)
    return {"frames": len(images), "annotations": len(annotations), "skipped": skipped,
            "max_annotations_per_image": most}
