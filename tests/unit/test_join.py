"""The one ground truth ⋈ prediction join (orchardgen/depth/join.py) and its users, on synthetic shards."""

import logging

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.depth import join
from orchardgen.depth import pairs as dpairs
from orchardgen.depth.predictions import PredictionSet, Writer
from orchardgen.errors import InputError
from tests.helpers.shards import make_dataset

SHARDS = (("t0", "train", "stereo"), ("t1", "train", "stereo"), ("t2", "val", "stereo"))


@pytest.fixture
def data(tmp_path):
    return make_dataset(tmp_path / "d", SHARDS, n=6)


def _write(d, name, keep=lambda e, i, fid: True, value=lambda f: f["depth"] * 2.0 + 1.0, shape=None, order=None):
    ds = dataset.open(d)
    w = Writer(d, name, "metric", {"test": True})
    for e in ds.shards:
        fs = [f for i, f in enumerate(ds.rows(e, columns=["frame_id", "depth"])) if keep(e, i, f["frame_id"])]
        if order is not None:
            fs = order(fs)
        w.write_task(e["task_id"], ((f["frame_id"], value(f) if shape is None else np.zeros(shape, np.float32))
                                    for f in fs))
    w.finish([], [])
    return PredictionSet(d, name)


def test_pairs_in_shard_order_with_missing_counted(data, caplog):
    # t0: every other frame; t1: none; t2: all.
    ps = _write(data, "p", keep=lambda e, i, fid: e["tree_id"] == "t2" or (e["tree_id"] == "t0" and i % 2 == 0))
    ds = dataset.open(data)
    got = list(join.pairs(ds, ps, ds.shards, columns=["depth", "labels"]))
    want = [f["frame_id"] for e in ds.shards for i, f in enumerate(ds.rows(e, columns=["frame_id"]))
            if e["tree_id"] == "t2" or (e["tree_id"] == "t0" and i % 2 == 0)]
    assert [f["frame_id"] for f, _ in got] == want and len(want) == 9
    for f, p in got:
        assert np.array_equal(p, f["depth"] * 2.0 + 1.0) and "labels" in f and "rgb" not in f
    cov = join.coverage(ps, ds.shards)
    assert (cov.frames, cov.with_prediction, cov.missing) == (18, 9, 9)
    assert cov.to_dict() == {"frames_with_prediction": 9, "frames_missing_prediction": 9}
    with caplog.at_level(logging.WARNING, logger="orchardgen.join"):
        cov.warn()
        join.coverage(ps, ds.select(tree="t2")).warn()  # nothing missing: no line
    assert [r.getMessage() for r in caplog.records] == ["9 frames have no prediction in p"]
    # calib's frame pairs are the same join.
    fps = list(dpairs.iter_pairs(data, ps, ds.shards, with_geometry=True))
    assert [fp.frame_id for fp in fps] == want and all(fp.K.shape == (3, 3) for fp in fps)
    assert all(fp.box_size == (0.07, 0.07, 0.15) for fp in fps if fp.box_to_world is not None)


def test_extra_out_of_order_and_wrong_shape_are_errors(data):
    ds = dataset.open(data)
    ps = _write(data, "rev", order=lambda fs: fs[::-1])
    with pytest.raises(InputError, match="not in the shard's row order"):
        list(join.pairs(ds, ps, ds.shards))
    ps = _write(data, "small", shape=(4, 4))
    with pytest.raises(InputError, match=r"prediction \(4, 4\) does not match the ground truth \(16, 24\)"):
        list(join.pairs(ds, ps, ds.shards, columns=["depth"]))


def test_view_groups_go_through_the_join(data):
    from orchardgen.refine.data import view_groups

    # Only the first stereo pair of each shard has predictions: one pair → two groups (each view a target).
    ps = _write(data, "g", keep=lambda e, i, fid: i < 2)
    groups = list(view_groups(data, "train", ps.name, pairs=1, size=(16, 8)))
    assert len(groups) == 4 and {g["tree_id"] for g in groups} == {"t0", "t1"}
    assert all(g["rgb"].shape == (2, 3, 8, 16) and g["split"] == "train" for g in groups)
    ds = dataset.open(data)
    e = ds.select(tree="t1")[0]
    assert [g["frame_ids"] for g in view_groups(data, "train", ps.name, 1, (16, 8), entries=[e])] == \
        [g["frame_ids"] for g in groups if g["tree_id"] == "t1"]
