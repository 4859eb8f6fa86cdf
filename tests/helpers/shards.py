"""Synthetic datasets written by the real shard writer, without Blender: ``make_dataset`` (a finished dataset of
random frames), ``synthetic_frame`` (one frame and its metadata), ``write_sidecar`` (a manifest entry's sidecar)."""

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen import camera, fisheye, frames
from orchardgen.dataset import columns, manifest, shard

W, H = 24, 16


def synthetic_frame(i: int, tree: str, task: str, view: str, rng, fish: bool = False):
    """Frame ``i`` of a task (W×H, random pixels, the metadata a render writes), fisheye where ``fish``."""
    fid = f"{task}.{i // 2:04d}.{view}"
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]])
    c2w = camera.look_at((0.12 * (1 if view == "r" else -1), -2.0 - i, 1.0), (0, 0, 1.0))
    lens = camera.Lens(28.0, 36.0, 24.0, "AUTO", W, H)
    meta = {
        "frame_id": fid, "tree_id": tree, "material": task.split(".")[1], "camera_set": task.split(".")[2],
        "shot": i // 2, "view": view, "group_id": f"{task}.g{i // 2:04d}", "width": W, "height": H,
        "K": K.tolist(), "cam2world": c2w.tolist(), "tree_to_world": np.eye(4).tolist(), "box_present": i % 2 == 0,
        "box_to_world": np.eye(4).tolist() if i % 2 == 0 else None, "box_size": [0.07, 0.07, 0.15], "seed": 7,
        "camera_model": "pinhole", "depth_kind": "planar", "camera_params": lens.to_dict(),
        "timings": {"render_s": 1.0},
    }
    if fish:
        fl = fisheye.FisheyeLens("fisheye_equisolid", W, H, math.radians(170), lens_mm=9.0)
        meta.update(camera_model=fl.model, depth_kind="range", camera_params=fl.to_dict(), K=fisheye.linear_K(fl).tolist())
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = np.where(rng.random((H, W)) < 0.2, 0.0, rng.uniform(0.5, 6.0, (H, W))).astype(np.float32)
    labels = rng.integers(0, 8, (H, W), dtype=np.uint8)
    return fid, rgb, depth, labels, meta


def make_dataset(root: Path, shards=(("t0", "train", "box"), ("t1", "val", "box")), n: int = 4, version: int = 2,
                 fish: bool = False, seed: int = 0) -> Path:
    """A finished dataset of synthetic frames: one shard per (tree, split, camera set), ``n`` frames each
    (stereo pairs l/r), written by the shard writer (``version`` 1: the /1 columns and schema)."""
    rng = np.random.default_rng(seed)
    entries, splits = [], {}
    for tree, split, cs in shards:
        task = f"{tree}.bark.{cs}"
        work = root / ".work" / task
        ids = []
        for i in range(n):
            fid, rgb, depth, labels, meta = synthetic_frame(i, tree, task, "lr"[i % 2], rng, fish)
            frames.write(work, fid, rgb, depth, labels, meta)
            ids.append(fid)
        path = root / "shards" / split / tree / f"{task}.parquet"
        md = {"schema": f"orchardgen.shard/{version}", "task": {"task_id": task}}
        rows = [shard.frame_row(work, fid, split) for fid in ids]
        if version == columns.SCHEMA_VERSION:
            shard.write(path, iter(rows), len(rows), md)
        else:
            schema = columns.arrow_schema(version).with_metadata({"orchardgen": json.dumps(md)})
            path.parent.mkdir(parents=True, exist_ok=True)
            table = pa.Table.from_pylist([{k: r[k] for k in schema.names} for r in rows], schema=schema)
            pq.write_table(table, str(path), row_group_size=3)
        entries.append({"path": str(path.relative_to(root)), "task_id": task, "tree_id": tree, "split": split,
                        "material": "bark", "camera_set": cs, "rows": n, "bytes": path.stat().st_size,
                        "sha256": shard.sha256_file(path)})
        write_sidecar(root, entries[-1], ids)
        splits.setdefault(split, [])
        if tree not in splits[split]:
            splits[split].append(tree)
    doc = {"schema": manifest.MANIFEST_SCHEMA, "name": "synthetic", "splits": splits, "shards": entries,
           "totals": {"frames": n * len(entries), "shards": len(entries), "trees": len({e["tree_id"] for e in entries}),
                      "bytes": sum(e["bytes"] for e in entries)}}
    (root / "dataset.json").write_text(json.dumps(doc, indent=1))
    return root


def write_sidecar(root: Path, entry: dict, frame_ids=None) -> None:
    """The sidecar of a manifest entry, as a build writes it (sha256, size and rows of the shard on disk)."""
    p = root / entry["path"]
    pf = pq.ParquetFile(p)
    doc = {"schema": shard.SIDECAR_SCHEMA, "task_id": entry["task_id"], "task_index": 0, "shard": entry["path"],
           "rows": pf.metadata.num_rows, "bytes": p.stat().st_size, "sha256": shard.sha256_file(p),
           "config_hash": "synthetic", "seed": 7,
           "frames": frame_ids if frame_ids is not None else pf.read(columns=["frame_id"])["frame_id"].to_pylist()}
    (root / "sidecars").mkdir(parents=True, exist_ok=True)
    (root / "sidecars" / f"{entry['task_id']}.json").write_text(json.dumps(doc, indent=1))
