"""``dataset export --format hf``: Parquet with Hugging Face ``datasets`` features, and a dataset card.

    OUT/README.md                                   the card: YAML header (configs, features, splits), then prose
    OUT/data/<split>-00000-of-00001.parquet          splits named as HF names them: train, validation, test

``datasets.load_dataset(OUT)`` (or the Hub, once OUT is pushed as a dataset repository) gives each split with
typed columns: ``rgb`` and ``labels`` as ``Image`` (PNG; labels 8-bit grey class ids), ``depth`` (float32 metres),
``part_ids`` and ``cylinder_ids`` (int32) and ``radius`` (float32) as ``Array2D`` of the frames' (H, W), ``K``
(3, 3) and ``cam2world``, ``tree_to_world``, ``box_to_world`` (4, 4) as float64 ``Array2D``, the scalar metadata
as typed ``Value`` columns and JSON text for the lens, the parts table and the full metadata. The features are in
each Parquet file's schema metadata (key ``huggingface``) and in the card, so pandas and pyarrow read the same files
(the arrays as nested lists). An ``Array2D`` has one shape: a dataset whose frames differ in size gets one config per
size (``640x360``, ...), the largest group first, each with its own splits.

Written with pyarrow alone (the ``datasets`` package is not needed to export): the Arrow types are the storage
types of the features (``Image``: struct<bytes, path>; ``Array2D``: list<list<T>>), checked against ``datasets``
in tests/render/test_export_formats.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen import atomic, vocab
from orchardgen import __version__
from orchardgen import frames as frames_mod
from orchardgen.dataset.export import hf_split

ROWS_PER_GROUP = 16
#: A new Parquet file after about this many bytes of cells (the Hub's viewer and loaders like files of a few
#: hundred MB).
FILE_BYTES = 500_000_000
_SCALARS = (("frame_id", "string"), ("tree_id", "string"), ("material", "string"), ("camera_set", "string"),
            ("shot", "int32"), ("view", "string"), ("group_id", "string"), ("width", "int32"), ("height", "int32"),
            ("box_present", "bool"), ("seed", "int64"), ("camera_model", "string"), ("depth_kind", "string"))
_ARROW = {"string": pa.string(), "int32": pa.int32(), "int64": pa.int64(), "bool": pa.bool_(),
          "float32": pa.float32(), "float64": pa.float64()}
_IMAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
_MAPS = (("depth", "float32"), ("part_ids", "int32"), ("cylinder_ids", "int32"), ("radius", "float32"))
_MATRICES = (("K", (3, 3)), ("cam2world", (4, 4)), ("tree_to_world", (4, 4)), ("box_to_world", (4, 4)))
_TEXT = ("camera_params", "parts", "meta_json")


def features(height: int, width: int, parts: bool) -> dict:
    """The ``datasets`` features (as ``Features.to_dict()`` writes them) of an export of (H, W) frames."""
    out = {name: {"dtype": t, "_type": "Value"} for name, t in _SCALARS}
    out["rgb"] = {"_type": "Image"}
    out["labels"] = {"_type": "Image"}
    for name, t in _MAPS:
        if name == "depth" or parts:
            out[name] = {"shape": [height, width], "dtype": t, "_type": "Array2D"}
    for name, shape in _MATRICES:
        out[name] = {"shape": list(shape), "dtype": "float64", "_type": "Array2D"}
    for name in _TEXT:
        out[name] = {"dtype": "string", "_type": "Value"}
    return out


def arrow_schema(feats: dict) -> pa.Schema:
    """The Arrow storage schema of ``feats``, with the features in its metadata as ``datasets`` writes them."""
    fields = []
    for name, f in feats.items():
        if f["_type"] == "Image":
            t = _IMAGE
        elif f["_type"] == "Array2D":
            t = pa.list_(pa.list_(_ARROW[f["dtype"]]))
        else:
            t = _ARROW[f["dtype"]]
        fields.append((name, t))
    meta = {"huggingface": json.dumps({"info": {"features": feats}})}
    return pa.schema(fields, metadata=meta)


def array2d(maps: list, dtype: str, shape: tuple[int, int]) -> pa.Array:
    """list<list<dtype>> of (H, W) maps (None: a null cell), built from one flat buffer."""
    h, w = shape
    present = [m is not None for m in maps]
    flat = np.concatenate([np.ascontiguousarray(m, dtype=dtype).reshape(-1) for m in maps if m is not None]) \
        if any(present) else np.zeros(0, dtype)
    n = int(sum(present))
    inner = pa.ListArray.from_arrays(pa.array(np.arange(0, n * h * w + 1, w, dtype=np.int32)), pa.array(flat))
    starts = np.concatenate([[0], np.cumsum(np.where(present, h, 0))]).astype(np.int32)
    mask = None if all(present) else pa.array([not p for p in present])
    return pa.ListArray.from_arrays(pa.array(starts), inner, mask=mask)


def _batch(rows: list[dict], feats: dict, schema: pa.Schema, shape) -> pa.RecordBatch:
    cols = []
    for name, f in feats.items():
        cells = [r.get(name) for r in rows]
        if f["_type"] == "Image":
            cols.append(pa.array([{"bytes": c, "path": None} for c in cells], _IMAGE))
        elif f["_type"] == "Array2D":
            cols.append(array2d(cells, f["dtype"], tuple(f["shape"])))
        else:
            cols.append(pa.array(cells, _ARROW[f["dtype"]]))
    return pa.RecordBatch.from_arrays(cols, schema=schema)


def _row(f) -> dict:
    row = {name: f.get(name) for name, _ in _SCALARS}
    row["rgb"] = frames_mod.encode_png(f["rgb"])
    row["labels"] = frames_mod.encode_png(np.asarray(f["labels"], dtype=np.uint8))
    for name, _ in _MAPS:
        row[name] = f.get(name)
    for name, _ in _MATRICES:
        row[name] = f.get(name)
    row["camera_params"] = atomic.dumps(f.get("camera_params"), f"{f['frame_id']}: camera_params", sort_keys=True)
    row["parts"] = None if f.get("parts") is None else atomic.dumps(f["parts"], f"{f['frame_id']}: parts")
    row["meta_json"] = atomic.dumps(f["meta"], f"{f['frame_id']}: meta", sort_keys=True)
    row["_bytes"] = len(row["rgb"]) + len(row["labels"]) + sum(
        np.asarray(f[n]).nbytes for n, _ in _MAPS if f.get(n) is not None)
    return row


class _SplitWriter:
    """The Parquet files of one (config, split), rolled over at :data:`FILE_BYTES`; named ``-of-N`` at the end."""

    def __init__(self, folder: Path, split: str, feats: dict, shape):
        self.folder, self.split, self.feats, self.shape = folder, split, feats, shape
        self.schema = arrow_schema(feats)
        self.files: list[Path] = []
        self.rows: list[dict] = []
        self.writer = None
        self.file_bytes = 0
        self.count = 0
        self.nbytes = 0

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self.count += 1
        self.nbytes += row["_bytes"]
        if len(self.rows) == ROWS_PER_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self.rows:
            return
        if self.writer is None:
            path = self.folder / f".{self.split}-{len(self.files):05d}.parquet"
            self.folder.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(str(path), self.schema, compression="zstd",
                                           use_dictionary=[n for n, _ in _SCALARS if _ == "string"])
            self.files.append(path)
        self.writer.write_batch(_batch(self.rows, self.feats, self.schema, self.shape))
        self.file_bytes += sum(r["_bytes"] for r in self.rows)
        self.rows = []
        if self.file_bytes >= FILE_BYTES:
            self._close()

    def _close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
            self.file_bytes = 0

    def finish(self) -> list[str]:
        self._flush()
        self._close()
        names = []
        for i, p in enumerate(self.files):
            final = p.with_name(f"{self.split}-{i:05d}-of-{len(self.files):05d}.parquet")
            p.rename(final)  # (synced with the whole export before it is renamed into place)
            names.append(final.name)
        return names


def _config_name(shape) -> str:
    return f"{shape[1]}x{shape[0]}"


def write_hf(ds, frames, out: Path) -> dict:
    # First the sizes and whether frames carry the pruning ground truth (ids and sizes only: no decoding).
    sizes: dict[tuple[int, int], int] = {}
    parts = False
    for e in frames.entries:
        t = ds._table(e, ["height", "width"])
        for h, w in zip(t.column("height").to_pylist(), t.column("width").to_pylist()):
            sizes[(h, w)] = sizes.get((h, w), 0) + 1
        parts = parts or "part_ids" in ds._open(e).schema_arrow.names
    order = sorted(sizes, key=lambda s: (-sizes[s], s))
    single = len(order) == 1
    configs = {s: ("default" if single else _config_name(s)) for s in order}
    writers: dict[tuple, _SplitWriter] = {}
    for f in frames:
        shape = (int(f["height"]), int(f["width"]))
        split = hf_split(f["split"])
        key = (shape, split)
        if key not in writers:
            folder = out / "data" if single else out / "data" / configs[shape]
            writers[key] = _SplitWriter(folder, split, features(*shape, parts), shape)
        writers[key].add(_row(f))
    info = []
    for shape in order:
        splits = []
        for (s, split), w in sorted(writers.items(), key=lambda kv: _split_order(kv[0][1])):
            if s != shape:
                continue
            names = w.finish()
            prefix = "data" if single else f"data/{configs[shape]}"
            splits.append({"name": split, "num_examples": w.count, "num_bytes": w.nbytes,
                           "files": [f"{prefix}/{n}" for n in names], "pattern": f"{prefix}/{split}-*.parquet"})
        info.append({"config_name": configs[shape], "shape": shape, "features": features(*shape, parts),
                     "splits": splits})
    (out / "README.md").write_text(card(ds, info))
    return {"frames": sum(w.count for w in writers.values()), "configs": [c["config_name"] for c in info],
            "splits": {s["name"]: s["num_examples"] for c in info for s in c["splits"]}}


def _split_order(name: str):
    return ({"train": 0, "validation": 1, "test": 2}.get(name, 3), name)


# ------------------------------------------------------------------------------------------------ the card

def _yaml(value, indent: int = 0) -> str:
    """A small YAML emitter for the card's header: mappings, lists, strings (JSON-quoted), numbers, booleans."""
    pad = "  " * indent
    if isinstance(value, dict):
        lines = []
        for k, v in value.items():
            if isinstance(v, (dict, list)) and v:
                lines.append(f"{pad}{k}:\n{_yaml(v, indent + 1)}")
            else:
                lines.append(f"{pad}{k}: {_scalar(v)}")
        return "\n".join(lines)
    if isinstance(value, list):
        lines = []
        for v in value:
            if isinstance(v, dict) and v:
                body = _yaml(v, indent + 1)
                lines.append(f"{pad}- {body[len(pad) + 2:]}")
            elif isinstance(v, list) and v:
                lines.append(f"{pad}- {_scalar(v)}")
            else:
                lines.append(f"{pad}- {_scalar(v)}")
        return "\n".join(lines)
    return f"{pad}{_scalar(value)}"


def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return json.dumps(str(v))


def _yaml_features(feats: dict) -> list[dict]:
    out = []
    for name, f in feats.items():
        if f["_type"] == "Image":
            out.append({"name": name, "dtype": "image"})
        elif f["_type"] == "Array2D":
            out.append({"name": name, "dtype": {"array2_d": {"shape": f["shape"], "dtype": f["dtype"]}}})
        else:
            out.append({"name": name, "dtype": f["dtype"]})
    return out


def _size_category(n: int) -> str:
    for limit, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")):
        if n < limit:
            return name
    return "1M<n<10M"


def card(ds, info: list[dict]) -> str:
    man = ds.manifest
    total = sum(s["num_examples"] for c in info for s in c["splits"])
    header = {
        "license": "other",
        "pretty_name": f"orchardgen {man.get('name')}",
        "task_categories": ["depth-estimation", "image-segmentation"],
        "tags": ["synthetic", "metric-depth", "agriculture", "trees", "pruning", "blender", "orchardgen"],
        "size_categories": [_size_category(total)],
        "configs": [{"config_name": c["config_name"], **({"default": True} if i == 0 and len(info) > 1 else {}),
                     "data_files": [{"split": s["name"], "path": s["pattern"]} for s in c["splits"]]}
                    for i, c in enumerate(info)],
        "dataset_info": [{"config_name": c["config_name"], "features": _yaml_features(c["features"]),
                          "splits": [{"name": s["name"], "num_bytes": s["num_bytes"],
                                      "num_examples": s["num_examples"]} for s in c["splits"]]}
                         for c in info],
    }
    split_trees = {hf_split(k): v for k, v in man.get("splits", {}).items()}
    render = man.get("render", {})
    versions = man.get("versions", {})
    scene = man.get("scene", {})
    lines = [
        "---", _yaml(header), "---", "",
        f"# orchardgen dataset `{man.get('name')}`", "",
        "Synthetic images of dormant apple trees rendered with Blender (Cycles) from cylinder models of the trees,",
        "with exact planar metric depth, per-pixel class labels, the tree parts and their radii, and every camera's",
        "intrinsics and pose: for training and evaluating metric depth estimation and pruning-point detection.", "",
        "## Load it", "",
        "```python",
        "import datasets",
        'ds = datasets.load_dataset("path/to/this/folder")        # or the Hub repository id',
        'f = ds["validation"][0]',
        'f["rgb"], f["labels"]                 # PIL images (RGB; class ids as an 8-bit grey image)',
        'depth = np.asarray(f["depth"], dtype=np.float32)   # (H, W) metres, 0 = no surface',
        "```", "",
        "Use `ds.with_format(\"numpy\")` (or `\"torch\"`) to get the arrays without Python lists (that format gives",
        "floats as float32 and integers as int64; K and the poses are stored as float64: read them as Python lists for",
        "every bit).", "",
        "## Splits", "",
        "Split by tree: no tree appears in two splits.", "",
        "| config | split | frames | trees |", "|---|---|---|---|",
    ]
    for c in info:
        for s in c["splits"]:
            trees = split_trees.get(s["name"], [])
            lines.append(f"| {c['config_name']} | {s['name']} | {s['num_examples']} | {len(trees)}"
                         f" ({', '.join(trees[:6])}{', …' if len(trees) > 6 else ''}) |")
    lines += ["", "## Columns", "",
              "| column | feature | content |", "|---|---|---|"]
    docs = {
        "frame_id": "unique id `tree.material.set.shot.view`", "tree_id": "the tree", "material": "bark material",
        "camera_set": "camera set (a family of camera poses)", "shot": "index of the camera pose within its set",
        "view": "`c`, `l`, `r` or the index within a multi-view group", "group_id": "shared by one stereo / multi-view group",
        "width": "pixels", "height": "pixels", "box_present": "the box anchor (7×7 cm face) is in the scene",
        "seed": "the render task's seed", "camera_model": "`pinhole` or `fisheye_*`",
        "depth_kind": "`planar` (z along the optical axis) or `range` (along the ray; fisheye)",
        "rgb": "8-bit sRGB", "labels": "class ids (table below)",
        "depth": "metres, 0.0 where no surface was hit", "part_ids": "id of the tree part each pixel shows (`parts` records), 0 = none",
        "cylinder_ids": "1 + the cylinder's row in the tree model, 0 elsewhere",
        "radius": "radius (m) of the cylinder surface each pixel shows, 0 elsewhere",
        "K": "intrinsics, OpenCV pixel-centre convention (pixel (0,0) centred at (0,0))",
        "cam2world": "camera-to-world, OpenCV camera frame (x right, y down, z forward)",
        "tree_to_world": "tree-local frame (trunk base at origin) to world", "box_to_world": "box pose, null without the box",
        "camera_params": "JSON: the lens", "parts": "JSON: the part records (cut points, diameters, visibility)",
        "meta_json": "JSON: the frame's full metadata (lighting, render settings, versions)",
    }
    feats = info[0]["features"]
    for name, f in feats.items():
        kind = ("Image" if f["_type"] == "Image" else
                f"Array2D{tuple(f['shape'])} {f['dtype']}" if f["_type"] == "Array2D" else f["dtype"])
        lines.append(f"| `{name}` | {kind} | {docs.get(name, '')} |")
    lines += ["", "## Conventions", ""]
    for k, v in frames_mod.CONVENTIONS.items():
        if k != "labels":
            lines.append(f"- **{k}**: {v}")
    lines += ["- **labels**: " + ", ".join(f"{i} {n}" for n, i in vocab.LABELS.items())
              + "; tree mask = 1 ∪ 2 ∪ 3",
              "- Depth and labels come from one sample through each pixel centre (not anti-aliased), so they line up.",
              "", "## How it was made", "",
              f"- orchardgen {', '.join(versions.get('orchardgen', [])) or __version__} (this export: {__version__}),"
              f" Blender/bpy {', '.join(versions.get('bpy', [])) or '?'}, Cycles on the CPU or GPU",
              f"- scene recipe `{scene.get('name')}` ({scene.get('path')}, sha256 {str(scene.get('sha256'))[:12]}…),"
              f" {render.get('samples')} samples, denoise {render.get('denoise')}, GT-only {render.get('gt_only')}",
              f"- camera sets: {', '.join(man.get('camera_sets', {}) or [])}; tree kinds: {', '.join(man.get('tree_kinds', []))}",
              f"- dataset plan sha256 {man.get('plan_sha256')}",
              "- exported with `orchardgen dataset export --format hf`", "",
              "## Licence", "",
              "`license: other`: set the licence of your tree models and textures here before you publish. The",
              "orchardgen code that made the data is MIT-licensed; the renders carry no third-party image content",
              "unless the recipe used a texture folder.", ""]
    return "\n".join(lines)
