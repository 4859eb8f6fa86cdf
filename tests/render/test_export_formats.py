"""`dataset export` in each format, read back by the library its users use (HF datasets, webdataset, pycocotools,
OpenCV, PIL, imageio), values compared with the reader's frames; staging and one-line refusals."""

import json
import os

import numpy as np
import pytest

from orchardgen import dataset

pytestmark = pytest.mark.blender  # the shared tiny dataset is rendered once per session


@pytest.fixture(scope="module")
def frames_by_id(ref):
    return {f["frame_id"]: f for f in dataset.open(ref)}


def _export(cli, ref, out, *args):
    res = cli("dataset", "export", ref, "--out", out, *args)
    assert res.exit_code == 0, res.output
    return res


def test_hf_export_loads_with_typed_features_and_splits(ref, frames_by_id, tmp_path, cli, monkeypatch):
    import datasets
    from PIL import Image

    from orchardgen.dataset import export_hf

    out = tmp_path / "hf"
    res = _export(cli, ref, out, "--format", "hf")
    assert "exported 12 frames as hf" in res.output and "train 8, validation 4" in res.output
    hf = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "cache"))
    assert sorted(hf) == ["train", "validation"] and hf["train"].num_rows == 8 and hf["validation"].num_rows == 4
    feats = hf["train"].features
    assert isinstance(feats["rgb"], datasets.Image) and isinstance(feats["labels"], datasets.Image)
    assert feats["depth"] == datasets.Array2D((120, 160), "float32")
    assert feats["part_ids"] == datasets.Array2D((120, 160), "int32")
    assert feats["radius"] == datasets.Array2D((120, 160), "float32")
    assert feats["K"] == datasets.Array2D((3, 3), "float64") and feats["cam2world"] == datasets.Array2D((4, 4), "float64")
    assert feats["shot"] == datasets.Value("int32") and feats["box_present"] == datasets.Value("bool")
    assert feats["seed"] == datasets.Value("int64")
    # The Arrow types written without `datasets` are the features' own storage types.
    ours = export_hf.arrow_schema(export_hf.features(120, 160, True))
    theirs = datasets.Features.from_dict(export_hf.features(120, 160, True)).arrow_schema
    for name in ours.names:
        t = theirs.field(name).type
        assert ours.field(name).type == getattr(t, "storage_type", t), name
    seen = 0
    for split, want_split in (("train", "train"), ("validation", "val")):
        rows = hf[split]
        arrays = rows.with_format("numpy")
        for i in range(rows.num_rows):
            r, a = rows[i], arrays[i]
            f = frames_by_id[r["frame_id"]]
            assert f["split"] == want_split
            assert isinstance(r["rgb"], Image.Image) and r["rgb"].mode == "RGB"
            assert np.array_equal(np.asarray(r["rgb"]), f["rgb"])
            assert np.array_equal(np.asarray(r["labels"]), f["labels"])
            assert a["depth"].dtype == np.float32 and np.array_equal(a["depth"], f["depth"])
            assert np.array_equal(a["part_ids"], f["part_ids"])  # (HF's numpy format gives integers as int64)
            assert np.array_equal(a["radius"], f["radius"]) and np.array_equal(a["cylinder_ids"], f["cylinder_ids"])
            # float64 exactly (HF's numpy format would give float32 by default: read the Python values)
            assert np.array_equal(np.array(r["K"]), f["K"]) and np.array_equal(np.array(r["cam2world"]), f["cam2world"])
            assert (r["box_to_world"] is None) == (not f["box_present"])
            assert r["shot"] == f["shot"] and r["seed"] == f["seed"] and r["view"] == f["view"]
            assert json.loads(r["parts"]) == f["parts"] and json.loads(r["meta_json"]) == f["meta"]
            seen += 1
    assert seen == 12
    card = (out / "README.md").read_text()
    assert card.startswith("---\n") and "license:" in card and "config_name" in card
    assert "planar z along the optical axis" in card and "How it was made" in card
    import pandas as pd

    df = pd.read_parquet(next((out / "data").glob("validation-*.parquet")))
    assert len(df) == 4 and df["rgb"].iloc[0]["bytes"][:4] == b"\x89PNG"


def _readers():
    import cv2
    import imageio.v3 as iio
    from PIL import Image

    return {"opencv": lambda p: cv2.imread(str(p), cv2.IMREAD_UNCHANGED),
            "pil": lambda p: np.array(Image.open(p)),
            "imageio": lambda p: iio.imread(p)}


def test_files_export_reads_back_with_opencv_pil_and_imageio(ref, frames_by_id, tmp_path, cli):
    out = tmp_path / "files"
    _export(cli, ref, out, "--split", "validation")
    index = json.loads((out / "index.json").read_text())
    assert index["depth_format"]["format"] == "tiff" and len(index["frames"]) == 4
    assert sorted(p.name for p in out.iterdir()) == ["index.json", "val"]
    for e in index["frames"]:
        f = frames_by_id[e["frame_id"]]
        assert np.array_equal(e["K"], f["K"]) and np.array_equal(e["cam2world"], f["cam2world"])
        assert set(e["files"]) == {"rgb", "depth", "labels", "part_ids", "cylinder_ids", "radius", "meta"}
        for lib, read in _readers().items():
            rgb = read(out / e["files"]["rgb"])
            assert np.array_equal(rgb[..., ::-1] if lib == "opencv" else rgb, f["rgb"]), lib
            depth = read(out / e["files"]["depth"])
            assert depth.dtype == np.float32 and np.array_equal(depth, f["depth"]), lib
            labels = read(out / e["files"]["labels"])
            assert labels.dtype == np.uint8 and np.array_equal(labels, f["labels"]), lib
            for kind in ("part_ids", "cylinder_ids"):
                ids_ = read(out / e["files"][kind])
                assert ids_.dtype == np.uint16 and np.array_equal(ids_, f[kind]), (lib, kind)
            assert np.array_equal(read(out / e["files"]["radius"]), f["radius"]), lib
        meta = json.loads((out / e["files"]["meta"]).read_text())
        assert meta["parts"] == f["parts"] and meta["K"] == f["meta"]["K"]


def test_files_export_png16_millimetres_and_exr_that_opencv_reads(ref, frames_by_id, tmp_path, cli, monkeypatch):
    import subprocess
    import sys

    out = tmp_path / "png16"
    _export(cli, ref, out, "--split", "val", "--camera-set", "front", "--depth-format", "png16")
    index = json.loads((out / "index.json").read_text())
    assert index["depth_format"] == {"format": "png16", "dtype": "uint16", "unit": "mm", "scale": 0.001,
                                     "no_surface": 0}
    for e in index["frames"]:
        f = frames_by_id[e["frame_id"]]
        for lib, read in _readers().items():
            mm = read(out / e["files"]["depth"])
            assert mm.dtype == np.uint16, lib
            assert np.abs(mm * 0.001 - f["depth"]).max() <= 0.0005 + 1e-7 and np.array_equal(mm == 0, f["depth"] == 0)
    out = tmp_path / "exr"
    _export(cli, ref, out, "--split", "val", "--camera-set", "front", "--depth-format", "exr")
    e = json.loads((out / "index.json").read_text())["frames"][0]
    # OpenCV reads EXR only with OPENCV_IO_ENABLE_OPENEXR=1 set before its first EXR read: a fresh interpreter.
    code = ("import sys, cv2, numpy as np; a = cv2.imread(sys.argv[1], cv2.IMREAD_UNCHANGED);"
            " np.save(sys.argv[2], a)")
    subprocess.run([sys.executable, "-c", code, str(out / e["files"]["depth"]), str(tmp_path / "cv.npy")],
                   check=True, env={**os.environ, "OPENCV_IO_ENABLE_OPENEXR": "1"})
    got = np.load(tmp_path / "cv.npy")
    assert got.dtype == np.float32 and np.array_equal(got, frames_by_id[e["frame_id"]]["depth"])
    assert (got > 0).any()


def test_webdataset_export_streams_decoded_images_and_depth(ref, frames_by_id, tmp_path, cli):
    import webdataset as wds

    out = tmp_path / "wds"
    _export(cli, ref, out, "--format", "webdataset")
    index = json.loads((out / "shards.json").read_text())
    assert {k: v["frames"] for k, v in index["splits"].items()} == {"train": 8, "validation": 4}
    n = 0
    for split, info in index["splits"].items():
        for s in wds.WebDataset(str(out / info["pattern"]), shardshuffle=False).decode("rgb8"):
            f = frames_by_id[s["json"]["frame_id"]]
            assert s["__key__"] == f["frame_id"].replace(".", "-")
            assert s["rgb.png"].dtype == np.uint8 and np.array_equal(s["rgb.png"], f["rgb"])
            assert s["depth.npy"].dtype == np.float32 and np.array_equal(s["depth.npy"], f["depth"])
            assert np.array_equal(s["labels.npy"], f["labels"]) and np.array_equal(s["part_ids.npy"], f["part_ids"])
            assert np.array_equal(s["json"]["K"], f["K"]) and np.array_equal(s["json"]["cam2world"], f["cam2world"])
            n += 1
    assert n == 12


def test_coco_ground_truth_scores_ap_1_with_the_recorded_settings(ref, frames_by_id, tmp_path, cli):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    out = tmp_path / "coco"
    res = _export(cli, ref, out, "--format", "coco")
    assert "at most" in res.output
    doc = json.loads((out / "annotations.json").read_text())
    most = doc["info"]["max_annotations_per_image"]
    per_image = {}
    for a in doc["annotations"]:
        per_image[a["image_id"]] = per_image.get(a["image_id"], 0) + 1
    assert most == max(per_image.values()) and doc["info"]["coco_eval"]["maxDets"][-1] >= most
    gt = COCO(str(out / "annotations.json"))
    results = [{"image_id": a["image_id"], "category_id": a["category_id"], "segmentation": a["segmentation"],
                "bbox": a["bbox"], "score": 1.0} for a in doc["annotations"]]
    for iou in ("segm", "bbox"):
        E = COCOeval(gt, gt.loadRes(results), iou)
        E.params.maxDets = doc["info"]["coco_eval"]["maxDets"]
        E.evaluate()
        E.accumulate()
        E.summarize()
        assert E.stats[0] == pytest.approx(1.0), iou


def test_refusals_are_one_line_and_leave_nothing(ref, tmp_path, cli, monkeypatch):
    from orchardgen.dataset import export_files
    from orchardgen.errors import InputError

    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "x").write_text("mine")
    res = cli("dataset", "export", ref, "--out", taken)
    assert res.exit_code == 2 and res.output.strip().splitlines() == [
        f"orchardgen: error: --out: {taken}: exists and is not an empty folder"]
    assert sorted(p.name for p in taken.iterdir()) == ["x"]
    res = cli("dataset", "export", ref, "--out", tmp_path / "n", "--depth-format", "jpg")
    assert res.exit_code == 2 and "--depth-format" in res.output and not (tmp_path / "n").exists()
    res = cli("dataset", "export", ref, "--out", tmp_path / "n", "--format", "hf", "--depth-format", "png16")
    assert res.exit_code == 2 and "--depth-format: only for --format files" in res.output
    calls = []

    def failing(depth, fmt, frame_id, _real=export_files.depth_file):
        calls.append(frame_id)
        if len(calls) == 3:
            raise InputError(f"frame {frame_id}: made to fail")
        return _real(depth, fmt, frame_id)

    monkeypatch.setattr(export_files, "depth_file", failing)
    res = cli("dataset", "export", ref, "--out", tmp_path / "half")
    assert res.exit_code == 2 and "made to fail" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # no OUT, no staging folder


