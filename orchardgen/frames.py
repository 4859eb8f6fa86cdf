"""One rendered frame on disk, and the conventions every frame carries.

A frame ``<frame_id>`` in a directory is four files, each written atomically, the JSON last (its
presence means the frame is complete):

* ``<frame_id>.rgb.png``    8-bit sRGB RGB
* ``<frame_id>.depth.exr``  single channel ``Z``, float32 metres, 0.0 = no surface: planar z (pinhole) or
  range along the ray (fisheye), as the metadata's ``depth_kind`` says
* ``<frame_id>.labels.png`` single-channel uint8 class ids (:data:`orchardgen.vocab.LABELS`)
* ``<frame_id>.json``       metadata: ids, K, cam2world, tree_to_world, box, camera model and lens
  (``camera_params``), seeds, versions, timings, and ``parts`` (the pruning parts table,
  :mod:`orchardgen.trees.parts`)

and, where the scene has the tree, its pruning ground truth (:func:`instances_path`, written before the JSON):

* ``<frame_id>.parts.exr``  one channel per map of :data:`orchardgen.vocab.PIXEL_MAPS` (``part_id``,
  ``cylinder_id``: uint32, the part id of the ``parts`` table and 1 + the cylinder's row in the tree file, 0
  where no tree part is seen; ``radius``: float32 metres of the cylinder surface the pixel shows, 0 elsewhere)

Shards pack these files into one row per frame: :mod:`orchardgen.dataset.columns`.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from orchardgen import atomic
from orchardgen.errors import InputError
from orchardgen.vocab import LABELS, MASKS, PIXEL_MAPS

CONVENTIONS = {
    "depth": "planar z along the optical axis, float32 metres, 0.0 where no surface was hit",
    "pose": "cam2world 4x4, OpenCV camera frame (x right, y down, z forward)",
    "K": "OpenCV pixel-centre convention: pixel (0,0) is centred at (0,0)",
    "world": "metres, z up; tree-local frame: trunk base at origin, z up, row along x",
    "labels": LABELS,
}


def mask(labels: np.ndarray, name: str) -> np.ndarray:
    """Boolean mask of a named class set (:data:`orchardgen.vocab.MASKS`)."""
    if name not in MASKS:
        raise InputError(f"--mask: must be one of {', '.join(MASKS)}, got {name!r}")
    return np.isin(labels, MASKS[name])


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) RGB or (H, W) uint8 image."""
    arr = img[:, :, ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_png(data: bytes, rgb: bool) -> np.ndarray:
    flag = cv2.IMREAD_COLOR if rgb else cv2.IMREAD_UNCHANGED
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    if img is None:
        raise ValueError("not a PNG image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if rgb else img


#: How a shard stores RGB (and, with it, the labels): ``png`` the files' own PNG bytes (labels PNG too: the layout
#: of ``orchardgen.shard/3`` and before), ``qoi`` QOI RGB, ``zstd`` raw H×W×3 bytes in one zstd frame; with
#: ``qoi`` and ``zstd`` the labels are raw H×W bytes in one zstd frame (:mod:`orchardgen.dataset.columns`).
RGB_CODECS = ("png", "qoi", "zstd")
#: zstd level of the shard's image cells (decoding speed does not depend on it; encoding ≈0.4 s per 1080p frame).
ZSTD_LEVEL = 9
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_QOI_MAGIC = b"qoif"


def encode_zstd(img: np.ndarray, level: int = ZSTD_LEVEL) -> bytes:
    """One zstd frame of an image's raw C-order bytes (uint8), its content size in the frame header."""
    import zstandard

    a = np.ascontiguousarray(img, dtype=np.uint8)
    return zstandard.ZstdCompressor(level=level, write_content_size=True).compress(a.data)


def zstd_content_size(data) -> int | None:
    """The decompressed size a zstd frame's header claims (None: not a zstd frame, or no size written)."""
    import zstandard

    head = bytes(memoryview(data)[:18])
    if head[:4] != _ZSTD_MAGIC:
        return None
    try:
        n = zstandard.frame_content_size(head)
    except zstandard.ZstdError:
        return None
    return None if n < 0 else n


def decode_zstd(data, shape: tuple[int, ...]) -> np.ndarray:
    """A writable uint8 array of ``shape`` from :func:`encode_zstd` bytes; ValueError unless the frame holds
    exactly that many bytes (nothing larger is allocated)."""
    import zstandard

    want = int(np.prod(shape))
    if zstd_content_size(data) != want:
        raise ValueError(f"not a zstd frame of {want} bytes")
    try:
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=want)
    except zstandard.ZstdError as exc:
        raise ValueError(f"zstd frame does not decompress: {exc}") from None
    if len(raw) != want:
        raise ValueError(f"zstd frame holds {len(raw)} bytes, expected {want}")
    out = np.empty(shape, dtype=np.uint8)
    out.reshape(-1)[:] = np.frombuffer(raw, dtype=np.uint8)
    return out


def qoi_header(data) -> tuple[int, int, int] | None:
    """(width, height, channels) of a QOI image's header, or None when it is not one."""
    head = bytes(memoryview(data)[:14])
    if len(head) < 14 or head[:4] != _QOI_MAGIC:
        return None
    return int.from_bytes(head[4:8], "big"), int.from_bytes(head[8:12], "big"), head[12]


def encode_qoi(img: np.ndarray) -> bytes:
    """QOI bytes of an (H, W, 3) uint8 RGB image."""
    import qoi

    return qoi.encode(np.ascontiguousarray(img, dtype=np.uint8))


def decode_qoi(data) -> np.ndarray:
    """(H, W, 3) uint8 RGB from QOI bytes (ValueError unless 3 channels)."""
    import qoi

    head = qoi_header(data)
    if head is None or head[2] != 3:
        raise ValueError("not a 3-channel QOI image")
    img = qoi.decode(bytes(data))
    if img is None or img.shape != (head[1], head[0], 3):
        raise ValueError("QOI image does not decode")
    return img


def write_depth_exr(path, depth: np.ndarray) -> None:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic.atomic_path(path) as tmp:
        with OpenEXR.File(header, {"Z": np.ascontiguousarray(depth, dtype=np.float32)}) as f:
            f.write(str(tmp))


def read_depth_exr(path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        key = "Z" if "Z" in ch else next(iter(ch))
        return np.array(ch[key].pixels, dtype=np.float32)


def instances_path(directory, frame_id: str) -> Path:
    return Path(directory) / f"{frame_id}.parts.exr"


def write_instances_exr(path, instances: dict) -> None:
    """The per-pixel maps of :data:`orchardgen.vocab.PIXEL_MAPS` ((H, W) arrays by name) → one EXR, a channel
    of each map's ``exr_dtype`` (RLE: the maps are piecewise constant)."""
    import OpenEXR

    header = {"compression": OpenEXR.RLE_COMPRESSION, "type": OpenEXR.scanlineimage}
    chans = {m.channel: np.ascontiguousarray(instances[m.name], dtype=m.exr_dtype) for m in PIXEL_MAPS}
    with atomic.atomic_path(path) as tmp:
        with OpenEXR.File(header, chans) as f:
            f.write(str(tmp))


def read_instances_exr(path) -> dict:
    """The per-pixel maps of :data:`orchardgen.vocab.PIXEL_MAPS` (each of its ``dtype``) from a ``.parts.exr``."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        missing = [m.channel for m in PIXEL_MAPS if m.channel not in ch]
        if missing:
            raise InputError(f"{path}: channel {missing[0]!r} missing")
        return {m.name: np.array(ch[m.channel].pixels, dtype=m.dtype) for m in PIXEL_MAPS}


def paths(directory, frame_id: str) -> dict[str, Path]:
    """A frame's files in ``directory``, the id checked on its way into each name (:func:`orchardgen.ids.join`)."""
    from orchardgen import ids

    return {kind: ids.join(directory, "frame", frame_id, suffix, where="frame_id")
            for kind, suffix in (("rgb", ".rgb.png"), ("depth", ".depth.exr"), ("labels", ".labels.png"),
                                 ("meta", ".json"))}


def write(directory, frame_id: str, rgb: np.ndarray, depth: np.ndarray, labels: np.ndarray, meta: dict,
          instances: dict | None = None) -> None:
    """Write a frame's files, the JSON last. ``instances``: the per-pixel pruning ground truth
    (:data:`orchardgen.vocab.PIXEL_MAPS` by name) for ``<frame_id>.parts.exr``; without it an old one is removed."""
    p = paths(directory, frame_id)
    atomic.write_bytes(p["rgb"], encode_png(rgb))
    write_depth_exr(p["depth"], depth)
    atomic.write_bytes(p["labels"], encode_png(labels.astype(np.uint8)))
    if instances is not None:
        write_instances_exr(instances_path(directory, frame_id), instances)
    else:
        instances_path(directory, frame_id).unlink(missing_ok=True)
    atomic.write_json(p["meta"], meta)


def read(directory, frame_id: str) -> dict:
    """A frame as arrays: rgb (H, W, 3) uint8, depth (H, W) float32, labels (H, W) uint8, meta, K, cam2world;
    with its pruning ground truth, also the per-pixel maps (:data:`orchardgen.vocab.PIXEL_MAPS`) and parts."""
    p = paths(directory, frame_id)
    meta = json.loads(p["meta"].read_text())
    extra = {}
    ip = instances_path(directory, frame_id)
    if ip.is_file():
        extra = read_instances_exr(ip)
    if meta.get("parts") is not None:
        extra["parts"] = meta["parts"]
    return {**extra, 
        "rgb": decode_png(p["rgb"].read_bytes(), rgb=True),
        "depth": read_depth_exr(p["depth"]),
        "labels": decode_png(p["labels"].read_bytes(), rgb=False),
        "meta": meta,
        "K": np.array(meta["K"], dtype=np.float64).reshape(3, 3),
        "cam2world": np.array(meta["cam2world"], dtype=np.float64).reshape(4, 4),
    }


def list_ids(directory) -> list[str]:
    """Frame ids of the complete frames in a directory, sorted."""
    return sorted(p.name[:-5] for p in Path(directory).glob("*.json")
                  if not p.name.startswith(".") and paths(directory, p.name[:-5])["depth"].exists())
