"""Shards: one Parquet file per task, frames of exactly one tree, one row per frame (schema
``orchardgen.shard/1``), plus a JSON sidecar that lets a rerun prove the shard is complete.

Columns (plain Arrow types, so pyarrow, pandas and Hugging Face ``datasets`` all read them):

=============== ===================== ==========================================================
frame_id        string                unique, letters, digits, ``_ . -``
tree_id, split, material, camera_set  string
shot            int32                 index of the camera pose within its camera set
view            string                ``c``, ``l``, ``r`` or the view's index within its group
group_id        string                shared by the frames of one stereo / multi-view group
width, height   int32
rgb_png         binary                8-bit sRGB PNG
depth           binary                raw little-endian float32 (H·W·4 bytes), zstd-compressed column;
                                      planar metres, 0.0 = no surface
labels_png      binary                single-channel 8-bit PNG of class ids
K               list<float64>         9 values, row-major, OpenCV pixel centres
cam2world       list<float64>         16 values, row-major, OpenCV camera frame
tree_to_world   list<float64>         16 values
box_present     bool
box_to_world    list<float64>         16 values, or null
seed            int64                 the task's seed
camera_model    string                ``pinhole`` or ``fisheye_equidistant|equisolid|polynomial``
depth_kind      string                ``planar`` (pinhole: z along the axis) or ``range`` (fisheye: along the ray)
camera_params   string                JSON of the lens (pinhole: lens, sensor, shift; fisheye: the
                                      :class:`orchardgen.fisheye.FisheyeLens` fields); absent in /1 shards
meta_json       string                the frame's full metadata (lighting, lens, versions; no timings)
=============== ===================== ==========================================================

File metadata key ``orchardgen`` holds JSON: schema, conventions, label ids, box size, task and versions.
Files are written as ``*.tmp``, fsynced and renamed, with page checksums on.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen import atomic, frames

SHARD_SCHEMA = "orchardgen.shard/2"  # /2 added camera_params; /1 shards read the same
SIDECAR_SCHEMA = "orchardgen.sidecar/1"
ROW_GROUP_ROWS = 4

ARROW_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("tree_id", pa.string()), ("split", pa.string()), ("material", pa.string()),
    ("camera_set", pa.string()), ("shot", pa.int32()), ("view", pa.string()), ("group_id", pa.string()),
    ("width", pa.int32()), ("height", pa.int32()),
    ("rgb_png", pa.binary()), ("depth", pa.binary()), ("labels_png", pa.binary()),
    ("K", pa.list_(pa.float64())), ("cam2world", pa.list_(pa.float64())), ("tree_to_world", pa.list_(pa.float64())),
    ("box_present", pa.bool_()), ("box_to_world", pa.list_(pa.float64())), ("seed", pa.int64()),
    ("camera_model", pa.string()), ("depth_kind", pa.string()), ("camera_params", pa.string()),
    ("meta_json", pa.string()),
])
#: Already-compressed PNG bytes are stored as they are; everything else zstd.
COMPRESSION = {name: ("NONE" if name in ("rgb_png", "labels_png") else "ZSTD") for name in ARROW_SCHEMA.names}
for _name in ("K", "cam2world", "tree_to_world", "box_to_world"):
    COMPRESSION[f"{_name}.list.element"] = COMPRESSION.pop(_name)


def _flat(m) -> list[float]:
    return [float(x) for x in np.asarray(m, dtype=np.float64).ravel()]


def frame_row(directory, frame_id: str, split: str) -> dict:
    """One shard row from a frame on disk (files as written by the render worker)."""
    p = frames.paths(directory, frame_id)
    meta = json.loads(p["meta"].read_text())
    depth = frames.read_depth_exr(p["depth"])
    meta = {k: v for k, v in meta.items() if k != "timings"}
    meta["split"] = split
    return {
        "frame_id": frame_id, "tree_id": meta["tree_id"], "split": split, "material": meta["material"],
        "camera_set": meta["camera_set"], "shot": int(meta["shot"]), "view": str(meta["view"]),
        "group_id": meta["group_id"], "width": int(meta["width"]), "height": int(meta["height"]),
        "rgb_png": p["rgb"].read_bytes(), "depth": depth.astype("<f4").tobytes(), "labels_png": p["labels"].read_bytes(),
        "K": _flat(meta["K"]), "cam2world": _flat(meta["cam2world"]), "tree_to_world": _flat(meta["tree_to_world"]),
        "box_present": bool(meta["box_present"]),
        "box_to_world": None if meta["box_to_world"] is None else _flat(meta["box_to_world"]),
        "seed": int(meta["seed"]), "camera_model": meta.get("camera_model", "pinhole"),
        "depth_kind": meta.get("depth_kind", "planar"),
        "camera_params": json.dumps(meta.get("camera_params") or meta.get("lens"), sort_keys=True),
        "meta_json": json.dumps(meta, sort_keys=True),
    }


def file_metadata(task: dict, first_meta: dict) -> dict:
    return {
        "schema": SHARD_SCHEMA,
        "conventions": frames.CONVENTIONS,
        "label_ids": frames.LABELS,
        "box_size_m": first_meta.get("box_size") or None,
        "task": {k: task[k] for k in ("task_id", "tree_id", "split", "material", "camera_set", "seed")},
        "versions": first_meta.get("versions", {}),
    }


def write(path, rows_iter, n_rows: int, metadata: dict) -> None:
    """Write rows (dicts) to a shard atomically, a row group of :data:`ROW_GROUP_ROWS` at a time, so
    memory stays bounded by one row group."""
    schema = ARROW_SCHEMA.with_metadata({"orchardgen": json.dumps(metadata, sort_keys=True)})
    with atomic.atomic_path(path) as tmp:
        with pq.ParquetWriter(str(tmp), schema, compression=COMPRESSION, write_page_checksum=True,
                              use_dictionary=False, write_statistics=False) as w:
            batch = []
            for row in rows_iter:
                batch.append(row)
                if len(batch) == ROW_GROUP_ROWS:
                    w.write_table(pa.Table.from_pylist(batch, schema=schema))
                    batch = []
            if batch:
                w.write_table(pa.Table.from_pylist(batch, schema=schema))


def sha256_file(path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def shard_path(data_dir, task: dict) -> Path:
    return Path(data_dir) / "shards" / task["split"] / task["tree_id"] / f"{task['task_id']}.parquet"


def sidecar_path(data_dir, task: dict) -> Path:
    return Path(data_dir) / "sidecars" / f"{task['task_id']}.json"


def write_sidecar(data_dir, task: dict, rows: int, extra: dict) -> dict:
    sp = shard_path(data_dir, task)
    doc = {
        "schema": SIDECAR_SCHEMA,
        "task_id": task["task_id"],
        "task_index": task["index"],
        "shard": str(sp.relative_to(data_dir)),
        "rows": rows,
        "bytes": sp.stat().st_size,
        "sha256": sha256_file(sp),
        "config_hash": task["config_hash"],
        "seed": task["seed"],
        **extra,
    }
    atomic.write_text(sidecar_path(data_dir, task), json.dumps(doc, indent=1) + "\n")
    return doc


def read_sidecar(data_dir, task: dict) -> dict | None:
    try:
        return json.loads(sidecar_path(data_dir, task).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def verify_task(data_dir, task: dict, full: bool = True) -> str | None:
    """None when the task's shard and sidecar prove it complete, else the reason it is not."""
    sc = read_sidecar(data_dir, task)
    if sc is None:
        return "no sidecar"
    if sc.get("config_hash") != task["config_hash"]:
        return "sidecar is from another configuration"
    sp = shard_path(data_dir, task)
    if not sp.is_file():
        return "shard missing"
    if sp.stat().st_size != sc.get("bytes"):
        return "shard size differs from its sidecar"
    if sc.get("rows") != task["frames"]:
        return f"shard has {sc.get('rows')} rows, the plan {task['frames']}"
    if full and sha256_file(sp) != sc.get("sha256"):
        return "shard sha256 differs from its sidecar"
    return None


BINARY_COLUMNS = ("rgb_png", "depth", "labels_png")


def rows_of_batch(batch: pa.RecordBatch):
    """Rows of a record batch as dicts; binary columns as zero-copy Arrow buffers (not Python bytes)."""
    cols = dict(zip(batch.schema.names, batch.columns))
    for i in range(batch.num_rows):
        row = {}
        for name, col in cols.items():
            v = col[i]
            if name in BINARY_COLUMNS:
                row[name] = v.as_buffer() if v.is_valid else None
            else:
                row[name] = v.as_py()
        yield row


def decode_row(row: dict) -> dict:
    """A shard row (dict of Python values; binary values as bytes or buffers) → frame with numpy arrays."""
    h, w = int(row["height"]), int(row["width"])
    out = {k: v for k, v in row.items() if k not in ("rgb_png", "depth", "labels_png", "meta_json", "camera_params")}
    if row.get("rgb_png") is not None:
        out["rgb"] = frames.decode_png(row["rgb_png"], rgb=True)
    if row.get("depth") is not None:
        out["depth"] = np.frombuffer(row["depth"], dtype="<f4").reshape(h, w).copy()
    if row.get("labels_png") is not None:
        out["labels"] = frames.decode_png(row["labels_png"], rgb=False)
    for k, shape in (("K", (3, 3)), ("cam2world", (4, 4)), ("tree_to_world", (4, 4)), ("box_to_world", (4, 4))):
        if k in row:
            out[k] = None if row[k] is None else np.asarray(row[k], dtype=np.float64).reshape(shape)
    if row.get("meta_json") is not None:
        out["meta"] = json.loads(row["meta_json"])
    if row.get("camera_params") is not None:
        out["camera_params"] = json.loads(row["camera_params"])
    out.setdefault("camera_model", "pinhole")
    out.setdefault("depth_kind", "planar")
    return out


def shard_metadata(path) -> dict:
    md = pq.ParquetFile(str(path)).schema_arrow.metadata or {}
    return json.loads(md.get(b"orchardgen", b"{}"))
