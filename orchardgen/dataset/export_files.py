"""``dataset export --format files``: one folder per split of per-frame files that any image library reads, and an
index.

    OUT/index.json                       every frame: ids, its files, K, cam2world, tree_to_world; the conventions
    OUT/<split>/<frame_id>.rgb.png       8-bit sRGB
    OUT/<split>/<frame_id>.depth.tiff    float32 metres, 0 = no surface (``--depth-format tiff``, the default)
                          .depth.png     or uint16 millimetres (``png16``, BOP-style: metres = value × 0.001)
                          .depth.exr     or float32 metres in the EXR channel ``Y`` (``exr``: OpenCV reads it)
    OUT/<split>/<frame_id>.labels.png    uint8 class ids (0 none, 1 trunk, 2 branch, 3 spur, 4 box, ...)
    OUT/<split>/<frame_id>.part_ids.png  uint16 part ids (the ``parts`` records; 0 = none)   } where the frame has
                          .cylinder_ids.png  uint16: 1 + the cylinder's row in the tree file   } its pruning ground
                          .radius.tiff   float32 metres of the cylinder surface seen          } truth
    OUT/<split>/<frame_id>.json          the frame's metadata (K, cam2world, lens, ``parts``, seeds, versions)

Read back: ``cv2.imread(p, cv2.IMREAD_UNCHANGED)``, ``np.array(PIL.Image.open(p))`` or ``imageio.v3.imread(p)``
give the stored dtype and values of every PNG and TIFF (``cv2.imread`` returns BGR for the RGB file). EXR: OpenCV
reads it once ``OPENCV_IO_ENABLE_OPENEXR=1`` is set before ``import cv2``. Part and cylinder ids above 65,535
(never in the bundled trees) go to int32 TIFF (``.part_ids.tiff``) instead; the index names the file either way.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from orchardgen import atomic, vocab
from orchardgen import frames as frames_mod
from orchardgen import ids
from orchardgen.dataset.export import put
from orchardgen.errors import InputError

SCHEMA = "orchardgen.export.files/1"
DEPTH_FORMATS = ("tiff", "png16", "exr")
#: Metres per unit of a ``png16`` depth map (millimetres).
PNG16_SCALE = 0.001


def tiff_bytes(a: np.ndarray) -> bytes:
    """A single-channel TIFF (deflate level 1, no predictor: libtiff, PIL and tifffile all read it)."""
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, np.ascontiguousarray(a), compression="zlib", compressionargs={"level": 1},
                     photometric="minisblack")  # level 1: 3x faster than the default 6
    return buf.getvalue()


def exr_bytes(depth: np.ndarray) -> bytes:
    """Depth as a one-channel float32 EXR, the channel named ``Y`` (luminance): OpenCV reads it as a grey image (it
    reads no channel named ``Z``)."""
    import tempfile

    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with tempfile.NamedTemporaryFile(suffix=".exr") as tmp:
        with OpenEXR.File(header, {"Y": np.ascontiguousarray(depth, dtype=np.float32)}) as f:
            f.write(tmp.name)
        return Path(tmp.name).read_bytes()


def depth_file(depth: np.ndarray, fmt: str, frame_id: str) -> tuple[str, bytes]:
    """(suffix, bytes) of a depth map in ``fmt``."""
    if fmt == "tiff":
        return ".depth.tiff", tiff_bytes(depth.astype(np.float32))
    if fmt == "exr":
        return ".depth.exr", exr_bytes(depth)
    mm = np.rint(depth / PNG16_SCALE)
    if mm.max(initial=0) > 65535:
        raise InputError(f"--depth-format png16: frame {frame_id} has depth {float(depth.max()):.2f} m, beyond"
                         " 65.535 m of 16-bit millimetres (use --depth-format tiff)")
    return ".depth.png", frames_mod.encode_png(mm.astype(np.uint16))


def id_file(a: np.ndarray) -> tuple[str, bytes]:
    """(suffix, bytes) of an id map: uint16 PNG, or int32 TIFF where an id does not fit 16 bits."""
    if int(a.max(initial=0)) <= 65535:
        return ".png", frames_mod.encode_png(a.astype(np.uint16))
    return ".tiff", tiff_bytes(a.astype(np.int32))


def _matrix(m):
    return None if m is None else np.asarray(m, dtype=np.float64).tolist()


def write_files(ds, frames, out: Path, depth_format: str = "tiff") -> dict:
    if depth_format not in DEPTH_FORMATS:
        raise InputError(f"--depth-format: must be one of {', '.join(DEPTH_FORMATS)}, got {depth_format!r}")
    index = []
    for f in frames:
        fid = f["frame_id"]
        folder = ids.join(out, "split", f["split"], where="split")
        base = ids.join(folder, "frame", fid, where="frame_id").name
        files = {}

        def add(kind, suffix, data):
            put(folder / f"{base}{suffix}", data)
            files[kind] = f"{folder.name}/{base}{suffix}"

        add("rgb", ".rgb.png", frames_mod.encode_png(f["rgb"]))
        add("depth", *depth_file(f["depth"], depth_format, fid))
        add("labels", ".labels.png", frames_mod.encode_png(f["labels"].astype(np.uint8)))
        if f.get("part_ids") is not None:
            for kind in ("part_ids", "cylinder_ids"):
                suffix, data = id_file(f[kind])
                add(kind, f".{kind}{suffix}", data)
            add("radius", ".radius.tiff", tiff_bytes(np.asarray(f["radius"], dtype=np.float32)))
        meta = {**f["meta"], "parts": f.get("parts")}
        add("meta", ".json", (atomic.dumps(meta, f"{fid}.json", indent=1) + "\n").encode())
        index.append({
            "frame_id": fid, "split": f["split"], "tree_id": f["tree_id"], "material": f["material"],
            "camera_set": f["camera_set"], "shot": int(f["shot"]), "view": f["view"], "group_id": f["group_id"],
            "width": int(f["width"]), "height": int(f["height"]), "camera_model": f.get("camera_model", "pinhole"),
            "depth_kind": f.get("depth_kind", "planar"), "box_present": bool(f["box_present"]), "files": files,
            "K": _matrix(f["K"]), "cam2world": _matrix(f["cam2world"]), "tree_to_world": _matrix(f["tree_to_world"]),
            "box_to_world": _matrix(f.get("box_to_world")),
        })
    depth = {"tiff": {"dtype": "float32", "unit": "m", "scale": 1.0},
             "png16": {"dtype": "uint16", "unit": "mm", "scale": PNG16_SCALE},
             "exr": {"dtype": "float32", "unit": "m", "scale": 1.0, "channel": "Y"}}[depth_format]
    doc = {"schema": SCHEMA, "dataset": ds.manifest.get("name"), "conventions": frames_mod.CONVENTIONS,
           "label_ids": vocab.LABELS, "depth_format": {"format": depth_format, **depth,
                                                            "no_surface": 0},
           "box_size_m": ds.manifest.get("box_size_m"), "frames": index}
    put(out / "index.json", (atomic.dumps(doc, out / "index.json", indent=1) + "\n").encode())
    return {"frames": len(index)}
