"""Shard RGB/label codecs (png, qoi, zstd): bit-exact round trips, a mixed dataset (PNG shard + new-codec shards)
reads and validates, a damaged new-codec cell is caught. Synthetic frames (no Blender)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from orchardgen import dataset, frames
from orchardgen.dataset import columns, manifest, recipe, shard
from orchardgen.dataset.validate import validate
from tests.helpers.shards import H, W, synthetic_frame, write_sidecar

CODECS = frames.RGB_CODECS


def _write_mixed(root, codecs=CODECS, n=4, seed=0):
    """One shard per codec (trees t_<codec>), n synthetic frames each; returns the dataset root and the frames
    written (frame_id → (rgb, labels, depth))."""
    rng = np.random.default_rng(seed)
    entries, splits, truth = [], {}, {}
    for codec in codecs:
        tree, split, cs = f"t_{codec}", "train", "box"
        task = f"{tree}.bark.{cs}"
        work = root / ".work" / task
        ids = []
        for i in range(n):
            fid, rgb, depth, labels, meta = synthetic_frame(i, tree, task, "lr"[i % 2], rng)
            rgb[: H // 2, : W // 2] = 17  # some flat area, as renders have
            frames.write(work, fid, rgb, depth, labels, meta)
            ids.append(fid)
            truth[fid] = (rgb, labels, depth)
        path = root / "shards" / split / tree / f"{task}.parquet"
        md = shard.file_metadata({"task_id": task, "tree_id": tree, "split": split, "material": "bark",
                                  "camera_set": cs, "seed": 7}, {}, codec)
        rows = [shard.frame_row(work, fid, split, codec) for fid in ids]
        shard.write(path, iter(rows), len(rows), md)
        entries.append({"path": str(path.relative_to(root)), "task_id": task, "tree_id": tree, "split": split,
                        "material": "bark", "camera_set": cs, "rows": n, "bytes": path.stat().st_size,
                        "sha256": shard.sha256_file(path)})
        write_sidecar(root, entries[-1], ids)
        splits.setdefault(split, []).append(tree)
    doc = {"schema": manifest.MANIFEST_SCHEMA, "name": "codecs", "splits": splits, "shards": entries,
           "totals": {"frames": n * len(entries), "shards": len(entries), "trees": len(entries),
                      "bytes": sum(e["bytes"] for e in entries)}}
    (root / "dataset.json").write_text(json.dumps(doc, indent=1))
    return root, truth


@pytest.mark.parametrize("codec", CODECS)
def test_codec_cells_round_trip_bit_exactly(codec):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    labels = rng.integers(0, 8, (H, W), dtype=np.uint8)
    row = {"width": W, "height": H}
    if codec == "png":
        got = columns.decode({**row, "rgb_png": frames.encode_png(rgb), "labels_png": frames.encode_png(labels)})
    else:
        cell = frames.encode_qoi(rgb) if codec == "qoi" else frames.encode_zstd(rgb)
        got = columns.decode({**row, f"rgb_{codec}": cell, "labels_zstd": frames.encode_zstd(labels)})
    assert got["rgb"].dtype == np.uint8 and np.array_equal(got["rgb"], rgb)
    assert got["labels"].dtype == np.uint8 and np.array_equal(got["labels"], labels)
    assert got["rgb"].flags.writeable and got["labels"].flags.writeable


def test_mixed_dataset_reads_validates_and_records_the_codec(tmp_path):
    root, truth = _write_mixed(tmp_path / "d")
    ds = dataset.open(root)
    got = list(ds.frames())
    assert len(got) == 4 * len(CODECS)
    for f in got:
        rgb, labels, depth = truth[f["frame_id"]]
        assert np.array_equal(f["rgb"], rgb) and np.array_equal(f["labels"], labels)
        assert np.array_equal(f["depth"], depth)
        assert not any(k.startswith(("rgb_", "labels_")) for k in f)
    # Projections by decoded or stored names find each shard's own encoding.
    for names in (["rgb", "labels"], ["rgb_png", "labels_png"]):
        fs = list(ds.frames(columns=["frame_id", *names]))
        assert all(np.array_equal(f["rgb"], truth[f["frame_id"]][0]) for f in fs) and len(fs) == len(got)
    assert columns.columns_for(["labels"]) == ["width", "height", "labels_png"]
    for e in ds.shards:
        codec = e["tree_id"][2:]
        md = shard.shard_metadata(ds.path(e))
        assert md["rgb_codec"] == codec and md["labels_codec"] == ("png" if codec == "png" else "zstd")
        t = pq.read_table(ds.path(e), columns=["rgb_png", "rgb_qoi", "rgb_zstd", "labels_png", "labels_zstd"])
        filled = {n for n in t.column_names if t.column(n).null_count == 0}
        assert filled == {f"rgb_{codec}", "labels_png" if codec == "png" else "labels_zstd"}
        assert all(t.column(n).null_count == t.num_rows for n in set(t.column_names) - filled)
    assert validate(root) == []


def test_older_png_shards_and_new_codec_shards_read_together(tmp_path):
    from tests.helpers.shards import make_dataset

    old = make_dataset(tmp_path / "old", version=3)  # an orchardgen.shard/3 dataset: PNG, no codec columns
    assert "rgb_zstd" not in pq.ParquetFile(next(old.rglob("*.parquet"))).schema_arrow.names
    fs = list(dataset.open(old).frames(columns=["rgb", "labels"]))
    assert len(fs) == 8 and all(f["rgb"].shape == (H, W, 3) and f["labels"].shape == (H, W) for f in fs)
    assert validate(old) == []


def _damage(root, codec, column, change):
    """Rewrite the codec's shard with ``change(cell)`` in the first row's ``column`` (manifest and sidecar kept
    consistent, so only the cell is wrong)."""
    ds = dataset.open(root)
    entry = next(e for e in ds.shards if e["tree_id"] == f"t_{codec}")
    p = ds.path(entry)
    t = pq.read_table(p)
    rows = t.to_pylist()
    rows[0][column] = change(rows[0][column])
    md = json.loads(t.schema.metadata[b"orchardgen"])
    shard.write(p, iter(rows), len(rows), md)
    man = json.loads((root / "dataset.json").read_text())
    e = next(e for e in man["shards"] if e["task_id"] == entry["task_id"])
    e.update(bytes=p.stat().st_size, sha256=shard.sha256_file(p))
    (root / "dataset.json").write_text(json.dumps(man))
    write_sidecar(root, e)
    return rows[0]


@pytest.mark.parametrize("codec, column, change, words", [
    ("zstd", "rgb_zstd", lambda c: c[: len(c) // 2], "rgb_zstd"),
    ("zstd", "rgb_zstd", lambda c: frames.encode_zstd(np.zeros((H, W + 1, 3), np.uint8)), "expected"),
    ("zstd", "labels_zstd", lambda c: frames.encode_zstd(np.full((H, W), 9, np.uint8)), "unknown label ids [9]"),
    ("qoi", "rgb_qoi", lambda c: c[:20] + bytes(len(c) - 20), "rgb_qoi"),
    ("qoi", "rgb_qoi", lambda c: b"nope" + c[4:], "not a QOI image"),
    ("qoi", "labels_zstd", lambda c: None, "label image missing"),
])
def test_validate_catches_a_damaged_new_codec_cell(tmp_path, codec, column, change, words):
    root, _ = _write_mixed(tmp_path / "d", codecs=("png", codec))
    row = _damage(root, codec, column, change)
    assert columns.problems(row) and any(words in p for p in columns.problems(row)), columns.problems(row)
    probs = validate(root)
    assert probs and any(words in p for p in probs) and all(f"t_{codec}" in p for p in probs), probs


def test_recipe_option_and_plan_render():
    assert recipe.DEFAULT_RGB_CODEC in CODECS
    field = recipe.DatasetRecipe.__dataclass_fields__["rgb_codec"]
    assert field.default == recipe.DEFAULT_RGB_CODEC
    with pytest.raises(ValueError, match="rgb_codec"):
        columns.FrameFiles.__init__(object.__new__(columns.FrameFiles), ".", "x", "train", "jpeg")
