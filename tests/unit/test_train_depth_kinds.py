"""A camera-blind training run never mixes planar and range depth (issue 14: depth kinds checked everywhere)."""

import json
import shutil

import pytest

from orchardgen.errors import InputError
from tests.helpers.shards import make_dataset


def test_training_refuses_a_split_that_mixes_planar_and_range_depth(tmp_path):
    pytest.importorskip("torch")
    from orchardgen.train.data import ShardFrames

    a = make_dataset(tmp_path / "a", shards=(("t0", "train", "box"), ("t1", "val", "box")))
    b = make_dataset(tmp_path / "b", shards=(("t2", "train", "fish"),), fish=True)
    # One dataset: the pinhole shards of a and the fisheye shard of b.
    for sub in ("shards", "sidecars"):
        shutil.copytree(b / sub, a / sub, dirs_exist_ok=True)
    doc = json.loads((a / "dataset.json").read_text())
    more = json.loads((b / "dataset.json").read_text())
    doc["shards"] += more["shards"]
    doc["splits"]["train"] += more["splits"]["train"]
    doc["totals"]["frames"] += more["totals"]["frames"]
    doc["totals"]["shards"] += more["totals"]["shards"]
    (a / "dataset.json").write_text(json.dumps(doc, indent=1))

    with pytest.raises(InputError, match="mixes planar and range depth"):
        ShardFrames(a, "train", size=14)
    assert ShardFrames(a, "train", size=14, camera_sets=["box"])  # one kind: fine
    assert ShardFrames(a, "train", size=14, camera_sets=["fish"])
    assert ShardFrames(a, "train", size=14, camera_order=1)  # the camera-aware adapter takes each frame's own kind


def test_eval_refuses_to_convert_the_ground_truth_under_a_camera_aware_prediction(tmp_path):
    from orchardgen import dataset
    from orchardgen.depth.pairs import check_depth_kinds

    data = make_dataset(tmp_path / "fish", shards=(("t0", "val", "fish"),), fish=True)
    entries = dataset.open(data).select()

    class Preds:
        name = "daa"

        def __init__(self, model):
            self.manifest = {"source": {"model": model}}

        def frame_ids(self, task_id):
            return [r["frame_id"] for r in dataset.open(data).rows(entries[0], columns=["frame_id"], decode=False)]

    frame_kind = Preds({"depth_kind": "frame"})
    assert check_depth_kinds(data, frame_kind, entries, "range", "eval")["frames_converted"] == 0
    with pytest.raises(InputError, match="each frame's own depth kind"):
        check_depth_kinds(data, frame_kind, entries, "planar", "eval")
    with pytest.raises(InputError, match="range depth from a fisheye"):
        check_depth_kinds(data, frame_kind, entries, None, "eval")
    # A camera-blind prediction may be scored against converted ground truth, as before.
    assert check_depth_kinds(data, Preds({}), entries, "planar", "eval")["frames_converted"] == 4
    for source in ({"model": "runs/refine"}, "imported", None, {"model": None}):  # other sources: no such check
        p = Preds({})
        p.manifest = {"source": source}
        assert check_depth_kinds(data, p, entries, "planar", "eval")["frames_converted"] == 4
