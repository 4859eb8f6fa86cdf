"""The shard column table: README agreement, schema and codec built from it, round trips, /1 shards, validators,
projection, the lens builder. Synthetic frames (no Blender)."""

import json
import pickle
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from orchardgen import camera, dataset, fisheye, frames, rectify, vocab
from orchardgen.dataset import columns, shard
from orchardgen.dataset.validate import validate
from orchardgen.errors import InputError
from tests.helpers import ROOT
from tests.helpers.shards import H, W, make_dataset, synthetic_frame, write_sidecar


def _readme_columns() -> tuple[str, list[tuple[str, str]]]:
    text = (ROOT / "docs" / "datasets.md").read_text()
    m = re.search(r"^## Shard format \(`([^`]+)`\)\n[^#]*?^\| column \| type \| content \|\n\|[-|]+\|\n((?:\|.*\n)+)",
                  text, re.M)
    assert m, "docs/datasets.md: no '| column | type | content |' table under '## Shard format'"
    out = []
    for line in m.group(2).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        for name in re.findall(r"`([^`]+)`", cells[0]):
            out.append((name, cells[1]))
    return m.group(1), out


def test_readme_shard_table_matches_the_column_table():
    schema, rows = _readme_columns()
    want = [(c.name, columns.type_name(c.type)) for c in columns.COLUMNS]
    assert rows == want, "docs/datasets.md's shard column table differs from orchardgen/dataset/columns.py:COLUMNS"
    assert schema == shard.SHARD_SCHEMA


def test_schema_compression_and_version_come_from_the_table():
    assert shard.ARROW_SCHEMA.names == list(columns.NAMES)
    assert [str(t) for t in shard.ARROW_SCHEMA.types] == [str(c.type) for c in columns.COLUMNS]
    assert shard.COMPRESSION["rgb_png"] == "NONE" and shard.COMPRESSION["labels_png"] == "NONE"
    assert shard.COMPRESSION["depth"] == "ZSTD" and shard.COMPRESSION["K.list.element"] == "ZSTD"
    assert shard.SHARD_SCHEMA == f"orchardgen.shard/{columns.SCHEMA_VERSION}"
    assert max(c.since for c in columns.COLUMNS) == columns.SCHEMA_VERSION
    assert columns.arrow_schema(1).names == [c.name for c in columns.COLUMNS if c.since == 1]
    assert "camera_params" not in columns.arrow_schema(1).names and "camera_params" in columns.arrow_schema(2).names
    assert len(set(columns.decoded_names())) == len(columns.decoded_names())


def test_round_trip_frames_to_shard_to_decoded(tmp_path):
    d = make_dataset(tmp_path / "d")
    ds = dataset.open(d)
    got = list(ds.frames())
    assert len(got) == 8
    rng = np.random.default_rng(0)
    for k, f in enumerate(got[:4]):
        fid, rgb, depth, labels, meta = synthetic_frame(k, "t0", "t0.bark.box", "lr"[k % 2], rng)
        assert f["frame_id"] == fid and f.frame_id == fid
        assert np.array_equal(f["rgb"], rgb) and np.array_equal(f["depth"], depth)
        assert np.array_equal(f["labels"], labels) and f["labels"].dtype == np.uint8
        assert np.allclose(f["K"], meta["K"]) and f["cam2world"].shape == (4, 4)
        assert (f["box_to_world"] is None) == (not meta["box_present"])
        assert f["camera_model"] == "pinhole" and f["depth_kind"] == "planar"
        assert f["camera_params"] == meta["camera_params"] and f["shot"] == k // 2
        assert "timings" not in f["meta"] and f["meta"]["split"] == "train"
        assert set(f) <= set(columns.decoded_names())
        assert "rgb_png" not in f and "meta_json" not in f
    g = pickle.loads(pickle.dumps(got[0]))
    assert isinstance(g, columns.Frame) and g.frame_id == got[0]["frame_id"] and np.array_equal(g.depth, got[0].depth)
    with pytest.raises(AttributeError):
        got[0].nope
    assert ds.get(got[5]["frame_id"])["frame_id"] == got[5]["frame_id"]
    assert validate(d) == []


def test_every_pixel_map_round_trips_through_the_exr_and_its_column(tmp_path):
    """The per-pixel maps are one table (:data:`orchardgen.vocab.PIXEL_MAPS`): each goes into the frame's
    ``.parts.exr`` (its channel), comes back in its dtype, fills its own shard column (raw little-endian) and
    decodes to the same array; rectify resamples the same maps."""
    rng = np.random.default_rng(3)
    fid, rgb, depth, labels, meta = synthetic_frame(0, "t0", "t0.bark.box", "l", rng)
    maps = {m.name: rng.integers(0, 50, (H, W)).astype(m.dtype) for m in vocab.PIXEL_MAPS}
    frames.write(tmp_path, fid, rgb, depth, labels, meta, instances=maps)
    back = frames.read(tmp_path, fid)
    row = shard.frame_row(tmp_path, fid, "train")
    for m in vocab.PIXEL_MAPS:
        assert back[m.name].dtype == np.dtype(m.dtype) and np.array_equal(back[m.name], maps[m.name]), m.name
        col = columns.BY_NAME[m.name]
        assert col.doc == m.doc and col.since == m.since and np.frombuffer(row[m.name], m.raw).size == H * W
        assert col.validate(row[m.name], row) == []
        got = col.decode_cell(row[m.name], row)[m.name]
        assert got.dtype == np.dtype(m.dtype) and np.array_equal(got, maps[m.name]), m.name
    assert rectify.PIXEL_MAP_NAMES == tuple(m.name for m in vocab.PIXEL_MAPS)


def test_rows_project_columns_by_stored_or_decoded_names(tmp_path):
    d = make_dataset(tmp_path / "d")
    ds = dataset.open(d)
    entry = ds.select(split="val")[0]
    fs = list(ds.rows(entry, columns=["frame_id", "labels"]))
    assert len(fs) == 4 and all(f["frame_id"].startswith("t1.") for f in fs)
    assert set(fs[0]) == {"frame_id", "width", "height", "labels", "camera_model", "depth_kind"}
    raw = next(ds.rows(entry, columns=["depth"], decode=False))
    assert set(raw) == {"width", "height", "depth"} and isinstance(raw["depth"], pa.Buffer)
    assert columns.columns_for(("depth", "labels")) == ["width", "height", "depth", "labels_png"]
    assert columns.columns_for(("meta", "rgb_png", "frame_id")) == ["frame_id", "width", "height", "rgb_png",
                                                                   "meta_json"]
    with pytest.raises(ValueError, match="unknown shard column"):
        columns.columns_for(("rgbd",))
    with pytest.raises(InputError, match="depth_kind"):
        next(ds.rows(entry, depth_kind="disparity"))
    # frames() is select() + rows(): the same frames in the same order.
    assert [f["frame_id"] for f in ds.frames(columns=["frame_id"])] == \
        [f["frame_id"] for e in ds.shards for f in ds.rows(e, columns=["frame_id"])]


def test_schema_1_shards_still_read_and_validate(tmp_path):
    d = make_dataset(tmp_path / "d", version=1)
    assert "camera_params" not in pq.ParquetFile(next(d.rglob("*.parquet"))).schema_arrow.names
    ds = dataset.open(d)
    fs = list(ds.frames())
    assert len(fs) == 8 and all("camera_params" not in f for f in fs)
    assert all(f["camera_model"] == "pinhole" and f["depth_kind"] == "planar" for f in fs)
    f = next(ds.rows(ds.shards[0], columns=["frame_id", "depth", "K", "camera_params"]))
    assert "camera_params" not in f and f["depth"].shape == (H, W)
    r = next(ds.frames(depth_kind="range"))
    assert r["depth_kind"] == "range" and np.all(r["depth"] >= fs[0]["depth"])
    assert validate(d) == []


def test_validate_reports_missing_columns_and_bad_cells(tmp_path):
    d = make_dataset(tmp_path / "d", version=1)
    # A /2 shard without the /2 column.
    p = d / dataset.open(d).shards[0]["path"]
    t = pq.read_table(p)
    md = json.loads(t.schema.metadata[b"orchardgen"])
    md["schema"] = "orchardgen.shard/2"
    pq.write_table(t.replace_schema_metadata({"orchardgen": json.dumps(md)}), str(p))
    man = json.loads((d / "dataset.json").read_text())
    man["shards"][0].update(bytes=p.stat().st_size, sha256=shard.sha256_file(p))
    (d / "dataset.json").write_text(json.dumps(man))
    write_sidecar(d, man["shards"][0])
    probs = validate(d)
    assert len(probs) == 1 and "columns missing: camera_params" in probs[0] and man["shards"][0]["path"] in probs[0]
    # Cell validators.
    row = pq.read_table(d / man["shards"][1]["path"]).slice(0, 1).to_pylist()[0]
    assert columns.problems(row) == []
    bad = dict(row, K=[1.0] * 9, cam2world=[0.0] * 16, camera_model="orthographic",
               depth=np.full(H * W, np.nan, "<f4").tobytes(), labels_png=frames.encode_png(np.full((H, W), 9, np.uint8)))
    got = columns.problems(bad)
    for words in ("depth has non-finite", "unknown label ids [9]", "K is not a sane", "cam2world is not a rigid",
                  "camera_model must be pinhole"):
        assert any(words in g for g in got), (words, got)
    assert columns.problems(dict(row, rgb_png=b"nope")) == ["image does not decode: not a PNG image"]
    assert columns.problems(dict(row, depth=b"\0" * 8)) == [f"depth has 2 values, expected {H}x{W}"]
    assert columns.problems(dict(row, box_present=True, box_to_world=None)) == ["box_to_world missing"]


def test_fisheye_frames_convert_through_the_lens_builder(tmp_path):
    d = make_dataset(tmp_path / "d", fish=True)
    ds = dataset.open(d)
    f = next(ds.frames())
    assert f["camera_model"] == "fisheye_equisolid" and f["depth_kind"] == "range"
    lens = camera.lens_from(f["camera_model"], f["camera_params"])
    assert isinstance(lens, fisheye.FisheyeLens) and lens.k == (0.0,) * 5
    g = next(ds.frames(depth_kind="planar"))
    assert np.array_equal(g["depth"], fisheye.range_to_planar(lens, f["depth"])) and g["depth_kind"] == "planar"
    assert validate(d) == []


def test_lens_from():
    lens = camera.Lens(28.0, 36.0, 24.0, "AUTO", 64, 48, shift_x=0.1)
    assert camera.lens_from("pinhole", lens.to_dict()) == lens
    assert camera.lens_from("pinhole", json.dumps(lens.to_dict())) == lens
    K = camera.intrinsics(lens)
    pk = camera.lens_from("pinhole", {"K": K.tolist(), "width": 64, "height": 48})
    assert isinstance(pk, camera.PinholeK) and np.array_equal(camera.intrinsics(pk), K)
    assert camera.lens_from("pinhole", pk.to_dict()) == pk
    fl = fisheye.FisheyeLens("fisheye_polynomial", 64, 48, 3.0, k=(0.0, -0.1, 0.0, 1e-4, 0.0))
    assert camera.lens_from("fisheye_polynomial", fl.to_dict()) == fl
    with pytest.raises(InputError, match="camera_model: must be"):
        camera.lens_from("orthographic", {})
    with pytest.raises(InputError, match="camera_params: not the fields"):
        camera.lens_from("pinhole", {"lens_mm": 28.0})
    with pytest.raises(InputError, match="differs from camera_model"):
        camera.lens_from("fisheye_equisolid", fl.to_dict())
    with pytest.raises(InputError, match="must be an object"):
        camera.lens_from("pinhole", None)
