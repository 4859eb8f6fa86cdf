"""The shard columns, defined once: :data:`COLUMNS`, one :class:`Column` per Parquet column, in file order.

Everything that knows a column reads it from here: the shard writer (Arrow schema, per-column
compression, :func:`encode` of a frame on disk), the reader (:func:`decode` of a row into a
:class:`Frame`), ``dataset validate`` (:func:`problems`), the training and refinement loaders
(:func:`columns_for`, a projection named by decoded outputs) and the test that checks README.md's
column table against this one.

Adding a column is one :class:`Column` entry (its ``since`` = the new :data:`SCHEMA_VERSION`), the
worker writing the value into the frame's metadata, and the bump of :data:`SCHEMA_VERSION`. Shards of an
older schema lack the newer columns: the reader leaves them out of the frame (or fills the column's
``default``), and the validator only asks for the columns the shard's own schema has.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from orchardgen import camera, frames, ids
from orchardgen.vocab import LABELS, PIXEL_MAPS

#: ``orchardgen.shard/<SCHEMA_VERSION>``; /2 added ``camera_params``, /3 the pruning ground truth (``part_ids``,
#: ``cylinder_ids``, ``radius``, ``parts``), /4 the RGB and label codecs (``rgb_qoi``, ``rgb_zstd``, ``labels_zstd``).
SCHEMA_VERSION = 4
_NO_DEFAULT = object()


class Frame(dict):
    """A decoded frame: a dict of the public names (``f["rgb"]``, ``f["depth"]``, ``f["meta"]``, ...; see
    :func:`decoded_names`), also readable as attributes (``f.depth``). Only the decoded columns are there."""

    __slots__ = ()

    def __getattr__(self, name: str):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None


class FrameFiles:
    """A rendered frame on disk (:mod:`orchardgen.frames`) as the encoders see it: its id, the split it
    goes to, its metadata (without timings, with the split) and its files."""

    def __init__(self, directory, frame_id: str, split: str, rgb_codec: str = "png"):
        if rgb_codec not in frames.RGB_CODECS:
            raise ValueError(f"rgb_codec must be one of {', '.join(frames.RGB_CODECS)}, got {rgb_codec!r}")
        self.frame_id, self.split, self.rgb_codec = frame_id, split, rgb_codec
        self.paths = frames.paths(directory, frame_id)
        meta = json.loads(self.paths["meta"].read_text())
        self.meta = {k: v for k, v in meta.items() if k not in ("timings", "parts")}
        self.parts = meta.get("parts")  # its own column
        self.meta["split"] = split

    def read_bytes(self, kind: str) -> bytes:
        return self.paths[kind].read_bytes()

    def depth(self) -> np.ndarray:
        return frames.read_depth_exr(self.paths["depth"])

    def image(self, kind: str) -> np.ndarray:
        """The decoded RGB (``rgb``) or label (``labels``) image of the frame's PNG file."""
        return frames.decode_png(self.read_bytes(kind), rgb=kind == "rgb")


@dataclass(frozen=True)
class Column:
    """One shard column.

    ``encode(files)`` → the cell from a :class:`FrameFiles`; ``decode(cell, row)`` → a dict of the decoded
    value(s) under public names (``outputs``); ``validate(cell, row)`` → a list of problems; ``needs``: other
    columns ``decode``/``validate`` read from the row; ``binary``: read as zero-copy Arrow buffers."""

    name: str
    type: pa.DataType
    encode: Callable[[FrameFiles], Any]
    doc: str
    decode: Callable[[Any, dict], dict] | None = None  # None: the cell as it is, under the column's name
    validate: Callable[[Any, dict], list[str]] | None = None
    outputs: tuple[str, ...] = ()  # decoded names; () = (name,)
    needs: tuple[str, ...] = ()
    compression: str = "ZSTD"
    binary: bool = False
    since: int = 1  # the shard schema version that added the column
    default: Any = field(default=_NO_DEFAULT, compare=False)  # decoded value when a shard lacks the column
    variant_of: str | None = None  # another encoding of that column's value: a row fills one of them

    @property
    def decoded(self) -> tuple[str, ...]:
        return self.outputs or (self.name,)

    def decode_cell(self, cell, row: dict) -> dict:
        return {self.name: cell} if self.decode is None else self.decode(cell, row)


# ------------------------------------------------------------------------------------------- encoders

def _flat(m) -> list[float]:
    return [float(x) for x in np.asarray(m, dtype=np.float64).ravel()]


def meta_value(key: str, convert: Callable = lambda v: v, default=_NO_DEFAULT):
    """Encoder of a value the worker writes into the frame's metadata (``default`` where it is absent)."""
    if default is _NO_DEFAULT:
        return lambda src: convert(src.meta[key])
    return lambda src: convert(src.meta.get(key, default))


def _codec_cell(kind: str, codec: str):
    """Encoder of the RGB or label image in the encoding ``codec`` names; None in shards of another codec
    (``png`` keeps the PNG files' bytes; ``qoi`` and ``zstd`` shards store labels as zstd)."""
    def enc(src):
        want = src.rgb_codec if kind == "rgb" else ("png" if src.rgb_codec == "png" else "zstd")
        if want != codec:
            return None
        if codec == "png":
            return src.read_bytes(kind)
        img = src.image(kind)
        return frames.encode_qoi(img) if codec == "qoi" else frames.encode_zstd(img)
    return enc


def _matrix_cell(key: str, optional: bool = False):
    def enc(src):
        v = src.meta[key]
        return None if optional and v is None else _flat(v)
    return enc


# ------------------------------------------------------------------------------------------- decoders

def _png(out: str, rgb: bool):
    def dec(cell, row):
        return {} if cell is None else {out: frames.decode_png(cell, rgb=rgb)}
    return dec


_ZSTD = None


def _unzstd(cell, shape: tuple[int, ...]) -> np.ndarray:
    """:func:`orchardgen.frames.decode_zstd` (the same checks and errors) decompressed straight into the
    writable array: no intermediate bytes object and no copy (4x faster for 1080p labels)."""
    global _ZSTD
    import zstandard

    want = int(np.prod(shape))
    if frames.zstd_content_size(cell) != want:
        raise ValueError(f"not a zstd frame of {want} bytes")
    if _ZSTD is None:
        _ZSTD = zstandard.ZstdDecompressor()
    out = np.empty(shape, dtype=np.uint8)
    try:
        with _ZSTD.stream_reader(cell) as r:
            n = r.readinto(memoryview(out).cast("B"))
            if n != want or r.read(1):
                raise ValueError(f"zstd frame does not hold exactly {want} bytes")
    except zstandard.ZstdError as exc:
        raise ValueError(f"zstd frame does not decompress: {exc}") from None
    return out


def _zstd_image(out: str, channels: int):
    def dec(cell, row):
        if cell is None:
            return {}
        shape = (int(row["height"]), int(row["width"])) + ((channels,) if channels > 1 else ())
        return {out: _unzstd(cell, shape)}
    return dec


def _qoi(cell, row):
    return {} if cell is None else {"rgb": frames.decode_qoi(cell)}


def binary_cells(array: pa.Array) -> list:
    """The cells of a binary Arrow array as zero-copy :class:`pyarrow.Buffer` slices of its data buffer (None
    for a null). Indexing the array instead (``array[i].as_buffer()``) copies each value into its scalar
    first: 0.6 ms for a 1080p depth map."""
    if not (pa.types.is_binary(array.type) or pa.types.is_large_binary(array.type)):
        return [None if v is None else pa.py_buffer(v) for v in array.to_pylist()]
    n = len(array)
    if n == 0:
        return []
    _, offsets, data = array.buffers()
    off = np.frombuffer(offsets, dtype=np.int64 if pa.types.is_large_binary(array.type) else np.int32)
    off = off[array.offset:array.offset + n + 1].tolist()
    valid = [True] * n if array.null_count == 0 else array.is_valid().to_pylist()
    if data is None:  # every cell empty or null
        data = pa.py_buffer(b"")
    return [data.slice(off[i], off[i + 1] - off[i]) if valid[i] else None for i in range(n)]


def _depth(cell, row):
    """The depth map as a read-only view of the cell's buffer (no copy: the Arrow buffer of the row group;
    copy it to write into it)."""
    if cell is None:
        return {}
    return {"depth": np.frombuffer(cell, dtype="<f4").reshape(int(row["height"]), int(row["width"]))}


def _matrix(shape):
    def dec(cell, row, _shape=shape):
        return None if cell is None else np.asarray(cell, dtype=np.float64).reshape(_shape)
    return dec


def _named(name: str, fn):
    return lambda cell, row: {name: fn(cell, row)}


def _json(out: str):
    return lambda cell, row: {} if cell is None else {out: json.loads(cell)}


# ------------------------------------------------------------------------------------------ validators

KNOWN_LABELS = np.array(sorted(LABELS.values()), dtype=np.uint8)
#: Largest image side and pixel count a shard row may claim (checked before anything of that size is decoded).
MAX_SIDE = 16384
MAX_PIXELS = 1 << 28
_SIZED = ("width", "height")


def _check_id(kind: str):
    """An id that becomes a file name (:mod:`orchardgen.ids`)."""
    def check(cell, row) -> list[str]:
        why = ids.problem(kind, cell)
        return [] if why is None else [f"{_ID_COLUMNS[kind]}: {why}"]
    return check


def _check_int(key: str, lo: int | None = None, hi: int | None = None):
    def check(cell, row) -> list[str]:
        if isinstance(cell, bool) or not isinstance(cell, int) or (lo is not None and cell < lo) \
                or (hi is not None and cell > hi):
            rng = "" if lo is None else f" in {lo}..{hi}" if hi is not None else f" >= {lo}"
            return [f"{key} must be an integer{rng}, got {cell!r}"]
        return []
    return check


def _check_size(key: str):
    side = _check_int(key, 1, MAX_SIDE)

    def check(cell, row) -> list[str]:
        out = side(cell, row)
        if not out and key == "height" and not _check_int("width", 1, MAX_SIDE)(row.get("width"), row) \
                and cell * row["width"] > MAX_PIXELS:
            out = [f"width x height {row['width']}x{cell} is more than {MAX_PIXELS} pixels"]
        return out
    return check


def _check_view(cell, row) -> list[str]:
    if not (isinstance(cell, str) and ids.valid("camera_set", cell)):
        return [f"view must be letters, digits, '_' or '-' (c, l, r or an index), got {cell!r}"[:200]]
    return []


def _check_depth(cell, row) -> list[str]:
    h, w = row["height"], row["width"]
    if cell is None:
        return ["depth missing"]
    if len(cell) % 4:
        return [f"depth has {len(cell)} bytes, not a whole number of float32 values"]
    depth = np.frombuffer(cell, dtype="<f4")
    if depth.size != h * w:
        return [f"depth has {depth.size} values, expected {h}x{w}"]
    if not np.all(np.isfinite(depth)):
        return ["depth has non-finite values"]
    if depth.min() < 0:
        return [f"depth has negative values (min {depth.min():g})"]
    return []


_PNG = b"\x89PNG\r\n\x1a\n"


def _png_header(cell) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) of a PNG's IHDR chunk, or None when it is not a PNG."""
    head = bytes(memoryview(cell)[:29]) if cell is not None else b""
    if len(head) < 29 or head[:8] != _PNG or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big"), head[24], head[25]


def _check_png(rgb: bool):
    what = "RGB" if rgb else "label"

    def check(cell, row) -> list[str]:
        h, w = row["height"], row["width"]
        if cell is None:
            others = VARIANTS["rgb_png" if rgb else "labels_png"]
            return [] if any(row.get(o) is not None for o in others) else [f"{what} image missing"]
        head = _png_header(cell)
        if head is None:
            return ["image does not decode: not a PNG image"]
        # Checked before decoding: the size the PNG claims (nothing larger is allocated), its bit depth and
        # colour type (8-bit RGB; 8-bit grey labels, so that ids are not 16-bit values).
        if head[:2] != (w, h):
            return [f"{what} image size {head[1]}x{head[0]} does not match {h}x{w}"]
        if head[2] != 8 or head[3] != (2 if rgb else 0):
            kind = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}.get(head[3], f"type {head[3]}")
            return [f"{what} image must be an 8-bit {'RGB' if rgb else 'single-channel'} PNG, got {head[2]}-bit {kind}"]
        try:
            img = frames.decode_png(cell, rgb=rgb)
        except ValueError as exc:
            return [f"image does not decode: {exc}"]
        return _check_image(img, row, rgb)
    return check


def _check_image(img, row, rgb: bool) -> list[str]:
    """A decoded RGB or label image against the row's size (labels: known class ids)."""
    what = "RGB" if rgb else "label"
    want = (row["height"], row["width"]) + ((3,) if rgb else ())
    if img.shape != want or img.dtype != np.uint8:
        return [f"{what} image shape {img.shape} does not match {want}"]
    if not rgb:
        bad = np.setdiff1d(np.unique(img), KNOWN_LABELS)
        if bad.size:
            return [f"unknown label ids {bad.tolist()}"]
    return []


def _check_zstd_image(name: str, rgb: bool):
    """A zstd image cell: the size its frame header claims (checked before decompressing) is the row's H·W(·3),
    it decompresses to exactly that, and label ids are known ones."""
    def check(cell, row) -> list[str]:
        if cell is None:
            return []
        shape = (row["height"], row["width"]) + ((3,) if rgb else ())
        n = frames.zstd_content_size(cell)
        if n is None:
            return [f"{name}: not a zstd frame with its content size"]
        if n != int(np.prod(shape)):
            return [f"{name}: zstd frame of {n} bytes, expected {'x'.join(map(str, shape))}"]
        try:
            img = frames.decode_zstd(cell, shape)
        except ValueError as exc:
            return [f"{name}: {exc}"]
        return [f"{name}: {p}" for p in _check_image(img, row, rgb)]
    return check


def _check_qoi(cell, row) -> list[str]:
    """A QOI RGB cell: header size and channels checked before decoding, then the decode."""
    if cell is None:
        return []
    head = frames.qoi_header(cell)
    if head is None:
        return ["rgb_qoi: not a QOI image"]
    if head[:2] != (row["width"], row["height"]) or head[2] != 3:
        return [f"rgb_qoi: QOI image {head[1]}x{head[0]} with {head[2]} channels,"
                f" expected {row['height']}x{row['width']} RGB"]
    try:
        img = frames.decode_qoi(cell)
    except ValueError as exc:
        return [f"rgb_qoi: {exc}"]
    return [f"rgb_qoi: {p}" for p in _check_image(img, row, True)]


def _check_K(cell, row) -> list[str]:
    h, w = row["height"], row["width"]
    K = np.asarray(cell, dtype=np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)):
        return ["K is not 9 finite numbers"]
    K = K.reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[0, 1] == 0 and K[1, 0] == 0
            and -w <= K[0, 2] <= 2 * w and -h <= K[1, 2] <= 2 * h):
        return [f"K is not a sane pinhole matrix: {K.round(3).tolist()}"]
    return []


def _check_pose(key: str, optional: bool = False):
    def check(cell, row) -> list[str]:
        if cell is None:
            return [] if optional and not row.get("box_present") else [f"{key} missing"]
        if len(cell) != 16 or not camera.is_rigid(np.asarray(cell).reshape(4, 4), tol=1e-5):
            return [f"{key} is not a rigid 4x4 transform"]
        return []
    return check


def _check_choice(key: str, ok: Callable[[str], bool], what: str):
    return lambda cell, row: [] if cell is not None and ok(cell) else [f"{key} must be {what}, got {cell!r}"]


def _check_lens(cell, row) -> list[str]:
    try:
        camera.lens_from(row.get("camera_model", "pinhole"), json.loads(cell))
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as exc:
        return [f"camera_params: {(str(exc).splitlines() or [type(exc).__name__])[0]}"]
    return []


#: Columns the frame's metadata repeats: they must agree.
_META_KEYS = ("frame_id", "tree_id", "split", "material", "camera_set", "shot", "view", "group_id", "width", "height",
              "seed")


def _check_meta(cell, row) -> list[str]:
    try:
        meta = json.loads(cell)
    except (TypeError, ValueError, RecursionError):
        return ["meta_json is not JSON text"]
    if not isinstance(meta, dict):
        return [f"meta_json must be a JSON object, got {type(meta).__name__}"]
    for k in _META_KEYS:
        if k in meta and k in row and meta[k] != row[k]:
            return [f"meta_json: {k} {meta[k]!r} differs from the column's {row[k]!r}"[:300]]
    return []


# ------------------------------------------------------------------------------ pruning ground truth

_RAW = {m.name: m.raw for m in PIXEL_MAPS}


def _instances(name: str):
    """Encoder of one per-pixel map of ``<frame_id>.parts.exr`` (read once per frame), None without it."""
    def enc(src):
        if not hasattr(src, "_instances"):
            p = frames.instances_path(src.paths["meta"].parent, src.frame_id)
            src._instances = frames.read_instances_exr(p) if p.is_file() else None
        return None if src._instances is None else src._instances[name].astype(_RAW[name]).tobytes()
    return enc


def _raw_map(name: str):
    def dec(cell, row):
        if cell is None:
            return {}
        a = np.frombuffer(cell, dtype=_RAW[name]).reshape(int(row["height"]), int(row["width"]))
        return {name: a.astype(_RAW[name][1:])}  # one (writable) copy in the native byte order
    return dec


def _check_raw_map(name: str):
    def check(cell, row) -> list[str]:
        if cell is None:
            return []
        h, w = row["height"], row["width"]
        a = np.frombuffer(cell, dtype=_RAW[name])
        if a.size != h * w:
            return [f"{name} has {a.size} values, expected {h}x{w}"]
        if not np.all(np.isfinite(a)) or a.min() < 0:
            return [f"{name} has negative or non-finite values"]
        if name == "part_ids" and row.get("parts") is not None:
            n = len(json.loads(row["parts"]))
            if a.max() > n:
                return [f"part_ids has id {int(a.max())}, the parts table has {n} parts"]
        return []
    return check


def _check_parts(cell, row) -> list[str]:
    if cell is None:
        return []
    try:
        parts = json.loads(cell)
    except ValueError:
        return ["parts is not JSON"]
    if not isinstance(parts, list) or any(not isinstance(p, dict) or p.get("id") != i + 1 for i, p in enumerate(parts)):
        return ["parts must be a list of records with ids 1, 2, ..."]
    return []


# ------------------------------------------------------------------------------------------- the table

_S, _I32, _I64, _B, _BIN, _LIST = pa.string(), pa.int32(), pa.int64(), pa.bool_(), pa.binary(), pa.list_(pa.float64())

COLUMNS: tuple[Column, ...] = (
    Column("frame_id", _S, lambda src: src.frame_id, "unique, filename-safe (tree.material.set.shot.view)",
           validate=_check_id("frame")),
    Column("tree_id", _S, meta_value("tree_id"), "the tree", validate=_check_id("tree")),
    Column("split", _S, lambda src: src.split, "the split the tree is in", validate=_check_id("split")),
    Column("material", _S, meta_value("material"), "the bark material", validate=_check_id("material")),
    Column("camera_set", _S, meta_value("camera_set"), "the camera set", validate=_check_id("camera_set")),
    Column("shot", _I32, meta_value("shot", int), "index of the camera pose within its camera set",
           validate=_check_int("shot", 0)),
    Column("view", _S, meta_value("view", str), "c, l, r, or the view's index within a multi-view group",
           validate=_check_view),
    Column("group_id", _S, meta_value("group_id"), "shared by the frames of one stereo / multi-view group",
           validate=_check_id("group")),
    Column("width", _I32, meta_value("width", int), "image width in pixels", validate=_check_size("width")),
    Column("height", _I32, meta_value("height", int), "image height in pixels", validate=_check_size("height")),
    Column("rgb_png", _BIN, _codec_cell("rgb", "png"), "8-bit sRGB PNG (null in qoi and zstd shards)",
           decode=_png("rgb", True),
           validate=_check_png(True), outputs=("rgb",), needs=("width", "height"), compression="NONE", binary=True),
    Column("depth", _BIN, lambda src: src.depth().astype("<f4").tobytes(),
           "raw little-endian float32, H·W values, row-major (zstd column): planar metres (pinhole) or range"
           " (fisheye), 0 = no surface", decode=_depth, validate=_check_depth, needs=("width", "height"),
           binary=True),
    Column("labels_png", _BIN, _codec_cell("labels", "png"),
           "single-channel 8-bit PNG of class ids (null in qoi and zstd shards)",
           decode=_png("labels", False), validate=_check_png(False), outputs=("labels",), needs=("width", "height"),
           compression="NONE", binary=True),
    Column("K", _LIST, _matrix_cell("K"), "9 values, row-major, OpenCV pixel-centre convention",
           decode=_named("K", _matrix((3, 3))), validate=_check_K, needs=("width", "height")),
    Column("cam2world", _LIST, _matrix_cell("cam2world"), "16 values, row-major; OpenCV camera frame",
           decode=_named("cam2world", _matrix((4, 4))), validate=_check_pose("cam2world")),
    Column("tree_to_world", _LIST, _matrix_cell("tree_to_world"), "16 values, row-major",
           decode=_named("tree_to_world", _matrix((4, 4))), validate=_check_pose("tree_to_world")),
    Column("box_present", _B, meta_value("box_present", bool), "whether the box anchor is in the scene",
           validate=lambda cell, row: [] if isinstance(cell, bool) else [f"box_present must be true or false, got {cell!r}"]),
    Column("box_to_world", _LIST, _matrix_cell("box_to_world", optional=True), "16 values or null",
           decode=_named("box_to_world", _matrix((4, 4))), validate=_check_pose("box_to_world", optional=True),
           needs=("box_present",)),
    Column("seed", _I64, meta_value("seed", int), "the task's seed", validate=_check_int("seed")),
    Column("camera_model", _S, meta_value("camera_model", default="pinhole"), "pinhole or fisheye_*",
           validate=_check_choice("camera_model", lambda m: m == "pinhole" or m.startswith("fisheye_"),
                                  "pinhole or fisheye_*"), default="pinhole"),
    Column("depth_kind", _S, meta_value("depth_kind", default="planar"), "planar (pinhole) or range (fisheye)",
           validate=_check_choice("depth_kind", lambda k: k in ("planar", "range"), "planar or range"),
           default="planar"),
    Column("camera_params", _S,
           lambda src: json.dumps(src.meta.get("camera_params"), sort_keys=True),
           "JSON of the lens (pinhole: lens, sensor, shift; fisheye: FisheyeLens fields)",
           decode=_json("camera_params"), validate=_check_lens, needs=("camera_model",), since=2),
    Column("meta_json", _S, lambda src: json.dumps(src.meta, sort_keys=True),
           "the frame's full metadata (lens, lighting, render settings, versions; no timings)",
           decode=_json("meta"), validate=_check_meta, outputs=("meta",)),
    *(Column(m.name, _BIN, _instances(m.name), m.doc, decode=_raw_map(m.name), validate=_check_raw_map(m.name),
             needs=("width", "height"), binary=True, since=m.since) for m in PIXEL_MAPS),
    Column("parts", _S, lambda src: None if src.parts is None else json.dumps(src.parts),
           "JSON list of the frame's part records: id, part, kind, parent, cut_point_world, cut_point_px,"
           " cut_point_depth, base_diameter, length, pixels, cut_visible", decode=_json("parts"),
           validate=_check_parts, since=3),
    Column("rgb_qoi", _BIN, _codec_cell("rgb", "qoi"), "QOI 8-bit sRGB, 3 channels (qoi shards; else null)",
           decode=_qoi, validate=_check_qoi, outputs=("rgb",), needs=("width", "height"), compression="NONE",
           binary=True, since=4, variant_of="rgb_png"),
    Column("rgb_zstd", _BIN, _codec_cell("rgb", "zstd"),
           "one zstd frame of the raw 8-bit sRGB bytes, H·W·3, row-major (zstd shards; else null)",
           decode=_zstd_image("rgb", 3), validate=_check_zstd_image("rgb_zstd", True), outputs=("rgb",),
           needs=("width", "height"), compression="NONE", binary=True, since=4, variant_of="rgb_png"),
    Column("labels_zstd", _BIN, _codec_cell("labels", "zstd"),
           "one zstd frame of the raw uint8 class ids, H·W, row-major (qoi and zstd shards; else null)",
           decode=_zstd_image("labels", 1), validate=_check_zstd_image("labels_zstd", False), outputs=("labels",),
           needs=("width", "height"), compression="NONE", binary=True, since=4, variant_of="labels_png"),
)

BY_NAME: dict[str, Column] = {c.name: c for c in COLUMNS}
_BY_OUTPUT: dict[str, Column] = {o: c for c in COLUMNS if c.variant_of is None for o in c.decoded}
#: Column → the other encodings of its value (``rgb_png`` → ``rgb_qoi``, ``rgb_zstd``); every column has an entry.
VARIANTS: dict[str, tuple[str, ...]] = {c.name: tuple(v.name for v in COLUMNS if v.variant_of == c.name)
                                        for c in COLUMNS}
NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
BINARY: frozenset[str] = frozenset(c.name for c in COLUMNS if c.binary)
_DEFAULTS = tuple(c for c in COLUMNS if c.default is not _NO_DEFAULT)


def arrow_schema(version: int = SCHEMA_VERSION) -> pa.Schema:
    """The Arrow schema of a shard of ``version`` (the columns it has, in file order)."""
    return pa.schema([(c.name, c.type) for c in COLUMNS if c.since <= version])


def compression() -> dict[str, str]:
    """Parquet compression per column (nested columns by their leaf name, as pyarrow wants them)."""
    out = {}
    for c in COLUMNS:
        out[f"{c.name}.list.element" if pa.types.is_list(c.type) else c.name] = c.compression
    return out


def type_name(t: pa.DataType) -> str:
    """The type as README.md writes it (``string``, ``int32``, ``list<float64>``, ...)."""
    if pa.types.is_list(t):
        return f"list<{type_name(t.value_type)}>"
    return {"double": "float64", "float": "float32"}.get(str(t), str(t))


def decoded_names() -> tuple[str, ...]:
    """Every public name a decoded frame can hold, in column order."""
    return tuple(_BY_OUTPUT)


def columns_for(names: Iterable[str]) -> list[str]:
    """The shard columns to read for the given column or decoded names (``rgb`` → ``rgb_png``, ``labels`` →
    ``labels_png``, ``meta`` → ``meta_json``), with the columns their decoders need, in file order."""
    want = set()
    for n in names:
        c = BY_NAME.get(n) or _BY_OUTPUT.get(n)
        if c is None:
            raise ValueError(f"unknown shard column or decoded name {n!r} (known: {', '.join(decoded_names())})")
        want.add(c.name)
        want.update(c.needs)
    return [c.name for c in COLUMNS if c.name in want]


def in_shard(names: Iterable[str], have: Iterable[str]) -> list[str]:
    """The columns of ``names`` (stored names, as :func:`columns_for` gives them) that a shard with the columns
    ``have`` holds, with the other encodings of each it holds (a request for ``rgb_png`` also reads ``rgb_zstd``),
    in file order."""
    have = set(have)
    want = set()
    for n in names:
        want.update(x for x in (n, *VARIANTS.get(n, ())) if x in have)
    return [c for c in NAMES if c in want] + [n for n in names if n in have and n not in BY_NAME]


def encode(files: FrameFiles) -> dict:
    """One shard row (column → cell) from a frame on disk."""
    return {c.name: c.encode(files) for c in COLUMNS}


def decode(row: dict) -> Frame:
    """A shard row (Python values; binary cells as bytes or buffers) → a :class:`Frame` of decoded values.
    Columns the table does not know pass through as they are; columns the row lacks are left out, or take
    the column's default."""
    out = Frame()
    for name, cell in row.items():
        c = BY_NAME.get(name)
        if c is None:
            out[name] = cell
        else:
            out.update(c.decode_cell(cell, row))
    for c in _DEFAULTS:
        out.setdefault(c.name, c.default)
    return out


#: The id columns (column → id kind of :mod:`orchardgen.ids`); checked on every row the reader reads.
ID_COLUMNS = {"frame_id": "frame", "tree_id": "tree", "split": "split", "material": "material",
              "camera_set": "camera_set", "group_id": "group"}
_ID_COLUMNS = {kind: col for col, kind in ID_COLUMNS.items()}


def id_problems(row: dict) -> list[str]:
    """What is wrong with the ids of one shard row (the id columns it has)."""
    return [f"{name}: {why}" for name, kind in ID_COLUMNS.items() if name in row
            for why in [ids.problem(kind, row[name])] if why is not None]


def problems(row: dict) -> list[str]:
    """What is wrong with one raw shard row, by the validators of the columns it has. Columns whose cells
    are sized by ``width`` and ``height`` are checked only when those are sane (nothing of a claimed size is
    decoded before); a validator that fails on a malformed cell reports it as a problem of that column."""
    out = []
    sized_ok = True
    for c in COLUMNS:
        if c.validate is None or c.name not in row:
            continue
        if set(c.needs) & set(_SIZED) and not sized_ok:
            continue
        try:
            found = c.validate(row[c.name], row)
        except Exception as exc:  # a cell of the wrong type or shape: a problem of the data, not a crash
            found = [f"{c.name}: cannot be checked ({type(exc).__name__}: {(str(exc).splitlines() or [''])[0]})"]
        out += found
        if c.name in _SIZED and found:
            sized_ok = False
    return out
