"""``orchardgen dataset validate``: prove a dataset directory is whole and sane.

Checks: every shard listed in the manifest exists, opens (footer), matches its sha256 and row count,
reads with page-checksum verification; shards on disk that the manifest does not list; per frame:
finite non-negative depth of the right size, known label ids, a sane K, rigid poses, split and tree as
the shard's path says; frame ids unique; no tree in two splits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from orchardgen import camera, frames
from orchardgen.dataset import manifest as manifests
from orchardgen.dataset import shard as shards

KNOWN_LABELS = np.array(sorted(frames.LABELS.values()), dtype=np.uint8)


def _frame_problems(row: dict) -> list[str]:
    out = []
    h, w = row["height"], row["width"]
    depth = np.frombuffer(row["depth"], dtype="<f4")
    if depth.size != h * w:
        return [f"depth has {depth.size} values, expected {h}x{w}"]
    if not np.all(np.isfinite(depth)):
        out.append("depth has non-finite values")
    elif depth.min() < 0:
        out.append(f"depth has negative values (min {depth.min():g})")
    try:
        labels = frames.decode_png(row["labels_png"], rgb=False)
        rgb = frames.decode_png(row["rgb_png"], rgb=True)
    except ValueError as exc:
        return out + [f"image does not decode: {exc}"]
    if labels.shape != (h, w) or rgb.shape != (h, w, 3):
        out.append(f"image sizes {rgb.shape[:2]} / {labels.shape} do not match {h}x{w}")
    bad = np.setdiff1d(np.unique(labels), KNOWN_LABELS)
    if bad.size:
        out.append(f"unknown label ids {bad.tolist()}")
    K = np.asarray(row["K"], dtype=np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)):
        out.append("K is not 9 finite numbers")
    else:
        K = K.reshape(3, 3)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[0, 1] == 0 and K[1, 0] == 0
                and -w <= K[0, 2] <= 2 * w and -h <= K[1, 2] <= 2 * h):
            out.append(f"K is not a sane pinhole matrix: {K.round(3).tolist()}")
    for key in ("cam2world", "tree_to_world", "box_to_world"):
        m = row[key]
        if m is None:
            if key != "box_to_world" or row["box_present"]:
                out.append(f"{key} missing")
            continue
        if len(m) != 16 or not camera.is_rigid(np.asarray(m).reshape(4, 4), tol=1e-5):
            out.append(f"{key} is not a rigid 4x4 transform")
    return out


def validate(data_dir, sample_every: int = 1) -> list[str]:
    """All problems found, as lines naming the shard (and frame). Empty when the dataset is valid."""
    data = Path(data_dir)
    problems: list[str] = []
    man = manifests.load(data)
    listed = {e["path"] for e in man["shards"]}
    for p in sorted((data / "shards").rglob("*")) if (data / "shards").is_dir() else []:
        rel = str(p.relative_to(data))
        if p.is_file() and rel not in listed:
            problems.append(f"{rel}: file under shards/ that the manifest does not list")
    split_of_tree: dict[str, set[str]] = {}
    for split, trees in man["splits"].items():
        for t in trees:
            split_of_tree.setdefault(t, set()).add(split)
    seen_ids: dict[str, str] = {}
    for e in man["shards"]:
        rel = e["path"]
        p = data / rel
        split_of_tree.setdefault(e["tree_id"], set()).add(e["split"])
        if Path(rel).parts[:3] != ("shards", e["split"], e["tree_id"]):
            problems.append(f"{rel}: path does not match its split {e['split']!r} and tree {e['tree_id']!r}")
        if not p.is_file():
            problems.append(f"{rel}: missing")
            continue
        if p.stat().st_size != e["bytes"]:
            problems.append(f"{rel}: {p.stat().st_size} bytes, the manifest says {e['bytes']}")
        if shards.sha256_file(p) != e["sha256"]:
            problems.append(f"{rel}: sha256 differs from the manifest (corrupt or replaced)")
        try:
            pf = pq.ParquetFile(str(p), page_checksum_verification=True)
            if pf.metadata.num_rows != e["rows"]:
                problems.append(f"{rel}: {pf.metadata.num_rows} rows, the manifest says {e['rows']}")
            for rg in range(pf.num_row_groups):
                for i, row in enumerate(pf.read_row_group(rg).to_pylist()):
                    fid = row["frame_id"]
                    if fid in seen_ids:
                        problems.append(f"{rel}: frame {fid} also in {seen_ids[fid]}")
                    seen_ids[fid] = rel
                    if row["tree_id"] != e["tree_id"] or row["split"] != e["split"]:
                        problems.append(f"{rel}: frame {fid}: tree/split {row['tree_id']}/{row['split']}"
                                        f" differ from the shard's {e['tree_id']}/{e['split']}")
                    split_of_tree.setdefault(row["tree_id"], set()).add(row["split"])
                    if i % sample_every == 0:
                        problems += [f"{rel}: frame {fid}: {m}" for m in _frame_problems(row)]
        except OSError as exc:  # no footer, bad page checksum, truncated file
            problems.append(f"{rel}: cannot be read: {str(exc).splitlines()[0]}")
    for tree, splits in sorted(split_of_tree.items()):
        if len(splits) > 1:
            problems.append(f"tree {tree} is in more than one split: {', '.join(sorted(splits))}")
    return problems
