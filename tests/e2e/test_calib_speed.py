"""calibrate fit decodes every frame once (issue 20): scores from each frame's moments equal the scores from
its pixels; frames where a line gives depths <= 0 are read again and scored from their pixels.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_calib_speed.py.
"""

import math

import numpy as np
import pytest

from orchardgen import frames, vocab
from orchardgen.calib import fit as cfit
from orchardgen.depth import pairs as dpairs
from tests.helpers.calib import _same, calib_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A synthetic dataset of three shards with a good and a wild prediction set (tests/helpers/calib.py)."""
    return calib_dataset(tmp_path_factory.mktemp("calib_speed") / "data")


def test_label_mask_is_frames_mask():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 256, (37, 53)).astype(np.uint8)
    for name in vocab.MASKS:
        np.testing.assert_array_equal(dpairs.label_mask(labels, name), frames.mask(labels, name))
        np.testing.assert_array_equal(dpairs.label_mask(labels.astype(np.int32), name), frames.mask(labels, name))


def test_jobs_workers_serve_both_passes_and_stop_with_their_owner(data, cli, tmp_path, monkeypatch):
    """``--jobs 2``: one set of worker processes serves both passes of a fit (the shards' results in shard
    order, the same numbers as one process), and it is stopped when the fit that owns it returns."""
    from orchardgen import parallel

    made, stopped = [], []

    class Counted(parallel.ProcessPoolExecutor):
        def __init__(self, *a, **k):
            made.append(self)
            super().__init__(*a, **k)

        def shutdown(self, *a, **k):
            stopped.append(self)
            super().shutdown(*a, **k)

    monkeypatch.setattr(parallel, "ProcessPoolExecutor", Counted)
    one = cfit.fit(data, "good", cfit.FitSpec(mask="tree"))
    assert made == []  # one job: nothing started
    two = cfit.fit(data, "good", cfit.FitSpec(mask="tree"), jobs=2, rescore_pixels=True)  # two passes, one pool
    assert len(made) == 1 and stopped == made
    _same(one, cfit.fit(data, "good", cfit.FitSpec(mask="tree"), rescore_pixels=True))
    _same(two, one)
    res = cli("calibrate", "fit", data, "--pred", "good", "--mask", "tree", "--jobs", "2", "--out",
              tmp_path / "calib.json")
    assert res.exit_code == 0, res.output
    assert len(made) == 2 and stopped == made  # the command's fit owned (and stopped) its own


def test_workers_map_in_item_order_and_start_afresh_after_an_error():
    """:class:`orchardgen.parallel.Workers`: results in the items' order whatever the weights say; an error is
    the first item's in that order, and the next map starts fresh processes."""
    from orchardgen import parallel

    items = [3, -1, 5, -2, 7]
    with parallel.Workers(2) as pool:
        assert pool.map(abs, items, weights=items) == [abs(i) for i in items]
        assert pool.map(abs, items, chunksize=2) == [abs(i) for i in items]
        with pytest.raises(ValueError, match="math domain error"):
            pool.map(math.sqrt, items, weights=[0, 0, 0, 0, 9])  # the last starts first; item 1 fails first
        assert pool._pool is None
        assert pool.map(abs, items) == [abs(i) for i in items]
    assert pool._pool is None
    assert parallel.Workers(1).map(abs, items) == [abs(i) for i in items]
