"""Shards: one Parquet file per task, frames of exactly one tree, one row per frame, plus a JSON sidecar that
lets a rerun prove the shard is complete.

The columns (names, Arrow types, encoders, decoders, validators, compression, the schema version that
added each) are defined once, in :mod:`orchardgen.dataset.columns`; this module builds the writer's schema
and the row codec from that table. The schema is :data:`SHARD_SCHEMA`, ``orchardgen.shard/<N>`` with N =
``columns.SCHEMA_VERSION``; each column records the version that added it, and shards of older versions
read the same (the columns they lack are left out of the frame). Plain Arrow types only, so pyarrow, pandas
and Hugging Face ``datasets`` read them.

RGB and labels are stored in the shard's codec (``rgb_codec``: ``png``, ``qoi`` or ``zstd``,
:data:`orchardgen.frames.RGB_CODECS`), each in its own column (``rgb_png`` / ``rgb_qoi`` / ``rgb_zstd``,
``labels_png`` / ``labels_zstd``; the others null), so a reader decodes any shard, older PNG ones included.

File metadata key ``orchardgen`` holds JSON: schema, conventions, label ids, box size, task, versions and
the codecs (``rgb_codec``, ``labels_codec``).
Files are written as ``*.tmp``, fsynced and renamed, with page checksums on.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen import atomic, frames, ids
from orchardgen.dataset import columns, fields
from orchardgen.errors import InputError
from orchardgen.vocab import LABELS

SHARD_SCHEMA = f"orchardgen.shard/{columns.SCHEMA_VERSION}"
SIDECAR_SCHEMA = "orchardgen.sidecar/1"
ROW_GROUP_ROWS = 4

ARROW_SCHEMA = columns.arrow_schema()
#: Already-compressed PNG bytes are stored as they are; everything else zstd (per column in the table).
COMPRESSION = columns.compression()


def frame_row(directory, frame_id: str, split: str, rgb_codec: str = "png") -> dict:
    """One shard row from a frame on disk (files as written by the render worker), RGB and labels in the
    encoding of ``rgb_codec``."""
    return columns.encode(columns.FrameFiles(directory, frame_id, split, rgb_codec))


def labels_codec(rgb_codec: str) -> str:
    """How a shard of ``rgb_codec`` stores its labels (png shards keep the PNG; the others zstd)."""
    return "png" if rgb_codec == "png" else "zstd"


def file_metadata(task: dict, first_meta: dict, rgb_codec: str = "png") -> dict:
    return {
        "rgb_codec": rgb_codec,
        "labels_codec": labels_codec(rgb_codec),
        "schema": SHARD_SCHEMA,
        "conventions": frames.CONVENTIONS,
        "label_ids": LABELS,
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


def shard_relpath(task: dict) -> str:
    """``shards/<split>/<tree_id>/<task_id>.parquet``: where a task's shard sits in its dataset (ids checked)."""
    return str(shard_path(Path(), task))


def shard_path(data_dir, task: dict) -> Path:
    """The shard of a task (a plan task or a manifest entry: ``split``, ``tree_id``, ``task_id``), each id
    checked on its way into the path (:func:`orchardgen.ids.join`)."""
    split_dir = ids.join(Path(data_dir) / "shards", "split", task["split"], where="split")
    tree_dir = ids.join(split_dir, "tree", task["tree_id"], where="tree_id")
    return ids.join(tree_dir, "task", task["task_id"], ".parquet", where="task_id")


def sidecar_path(data_dir, task: dict) -> Path:
    return ids.join(Path(data_dir) / "sidecars", "task", task["task_id"], ".json", where="task_id")


def write_sidecar(data_dir, task: dict, rows: int, extra: dict) -> dict:
    sp = shard_path(data_dir, task)
    doc = {
        "schema": SIDECAR_SCHEMA,
        "task_id": task["task_id"],
        "task_index": task["index"],
        "shard": shard_relpath(task),
        "rows": rows,
        "bytes": sp.stat().st_size,
        "sha256": sha256_file(sp),
        "config_hash": task["config_hash"],
        "seed": task["seed"],
        **extra,
    }
    atomic.write_json(sidecar_path(data_dir, task), doc)
    return doc


def load_sidecar(path, task: dict) -> dict:
    """A task's sidecar, its shape checked: a damaged one (not UTF-8 or JSON, a folder, a field of the wrong
    type, another task's sidecar under this task's name) is a one-line :class:`InputError` naming the file."""
    doc = fields.read_object(path, "a shard sidecar")
    if doc.get("schema") != SIDECAR_SCHEMA:
        raise InputError(f"{path}: schema: expected {SIDECAR_SCHEMA!r}, got {doc.get('schema')!r}"[:300])
    tid = fields.ident("task", fields.get(doc, "task_id", path), path, "task_id")
    if tid != task["task_id"]:
        raise InputError(f"{path}: task_id: {tid!r} is another task's (this is the sidecar of {task['task_id']!r});"
                         " delete it to rebuild the task")
    want = shard_relpath(task)
    if fields.get(doc, "shard", path) != want:
        raise InputError(f"{path}: shard: must be {want!r}, got {doc['shard']!r}"[:400])
    rows = fields.count(fields.get(doc, "rows", path), path, "rows")
    fields.count(fields.get(doc, "bytes", path), path, "bytes")
    fields.sha256(fields.get(doc, "sha256", path), path, "sha256")
    fields.string(fields.get(doc, "config_hash", path), path, "config_hash")
    for key in ("seed", "task_index"):
        if key in doc:
            fields.integer(doc[key], path, key)
    if "frames" in doc:
        frame_ids = fields.array(doc["frames"], path, "frames")
        if len(frame_ids) != rows:
            raise InputError(f"{path}: frames: {len(frame_ids)} frame ids, rows says {rows}")
        for i, fid in enumerate(frame_ids):
            fields.ident("frame", fid, path, f"frames[{i}]")
    for k, v in fields.obj(doc.get("versions", {}), path, "versions").items():
        fields.string(v, path, f"versions.{k}")
    return doc


def read_sidecar(data_dir, task: dict) -> dict | None:
    """The task's sidecar (:func:`load_sidecar`), or None when there is none."""
    p = sidecar_path(data_dir, task)
    if not p.exists() and not p.is_symlink():
        return None
    return load_sidecar(p, task)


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


BINARY_COLUMNS = tuple(c for c in columns.NAMES if c in columns.BINARY)


def rows_of_batch(batch: pa.RecordBatch):
    """Rows of a record batch as dicts; binary columns as zero-copy Arrow buffers (not Python bytes)."""
    cols = dict(zip(batch.schema.names, batch.columns))
    binary = {name: columns.binary_cells(col) for name, col in cols.items() if name in columns.BINARY}  # no copies
    for i in range(batch.num_rows):
        row = {}
        for name, col in cols.items():
            row[name] = binary[name][i] if name in binary else col[i].as_py()
        yield row


def decode_row(row: dict) -> columns.Frame:
    """A shard row (dict of Python values; binary values as bytes or buffers) → frame with numpy arrays
    (:func:`orchardgen.dataset.columns.decode`)."""
    return columns.decode(row)


def shard_metadata(path) -> dict:
    md = pq.ParquetFile(str(path)).schema_arrow.metadata or {}
    return json.loads(md.get(b"orchardgen", b"{}"))
