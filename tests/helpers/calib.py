"""Comparisons for the calibration speed tests: flattened fit results, equal up to rounding."""

import math

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.depth.predictions import Writer
from tests.helpers.shards import make_dataset


def _flat(d, pre=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _flat(v, f"{pre}.{k}")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _flat(v, f"{pre}[{i}]")
    else:
        yield pre, d


def _same(a: dict, b: dict, rel=1e-9):
    fa, fb = dict(_flat(a)), dict(_flat(b))
    assert fa.keys() == fb.keys()
    for k, x in fa.items():
        y = fb[k]
        if isinstance(x, float) and isinstance(y, float):
            assert (math.isnan(x) and math.isnan(y)) or x == pytest.approx(y, rel=rel, abs=1e-12), k
        else:
            assert x == y, k


def calib_dataset(root):
    """A synthetic dataset (3 shards, 6 frames each) with prediction sets "good" (small noise) and "wild"
    (large noise); every third frame has rows of NaN (left out of the fit, scored at the floor)."""
    root = make_dataset(root, shards=(("t0", "train", "box"), ("t2", "train", "box"), ("t1", "val", "box")), n=6)
    ds = dataset.open(root)
    rng = np.random.default_rng(3)
    for name, how in (("good", "good"), ("wild", "wild")):
        w = Writer(root, name, "metric", {"test": True})
        for e in ds.shards:
            def gen(e=e, how=how):
                for i, f in enumerate(ds.rows(e, columns=["frame_id", "depth"])):
                    g = f["depth"].astype(np.float64)
                    p = (g - 0.1) / 1.5 + rng.normal(0, 0.01 if how == "good" else 0.4, g.shape)
                    if i % 3 == 1:
                        p[::4, :] = np.nan  # non-finite predictions: left out of the fit, at the floor
                    yield f["frame_id"], p.astype(np.float32)
            w.write_task(e["task_id"], gen())
        w.finish([], [])
    return root
