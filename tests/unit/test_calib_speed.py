"""calibrate fit decodes every frame once (issue 20): scores from each frame's moments equal the scores from
its pixels; frames where a line gives depths <= 0 are read again and scored from their pixels."""


import cv2
import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.calib import data as cdata, fit as cfit, sweep as sw
from orchardgen.depth import pairs as dpairs
from orchardgen import frames
from tests.helpers.calib import _same, calib_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A synthetic dataset of three shards with a good and a wild prediction set (tests/helpers/calib.py)."""
    return calib_dataset(tmp_path_factory.mktemp("calib_speed") / "data")


@pytest.mark.parametrize("pred", ["good", "wild"])
@pytest.mark.parametrize("mask, pre", [("tree", cdata.Preprocess()), ("trunk", cdata.Preprocess()),
                                       ("trunk", cdata.Preprocess(winsor=(2.0, 98.0), min_gt_std=0.01)),
                                       ("tree", cdata.Preprocess(erosion=1, winsor=(2.0, 98.0), min_gt_std=0.01))])
def test_moments_score_as_pixels(data, pred, mask, pre, monkeypatch):
    spec = cfit.FitSpec(mask=mask, pre=pre)
    reads = []
    orig = cfit._pass2
    monkeypatch.setattr(cfit, "_pass2", lambda a: reads.append(a[-1]) or orig(a))
    one = cfit.fit(data, pred, spec)
    n_again = sum(len(r) for r in reads)
    reads.clear()
    ref = cfit.fit(data, pred, spec, rescore_pixels=True)
    assert reads and all(r is None for r in reads)
    _same(one, ref)
    if pred == "good":
        assert n_again == 0  # every line positive over every frame's predictions: no frame read twice
    assert one["global"]["val_invalid_pixels"] > 0  # the NaN predictions, at the floor


def test_wild_predictions_are_read_again(data, monkeypatch):
    """Noisy predictions with a line that goes below zero: those frames are scored from their pixels."""
    reads = []
    orig = cfit._pass2
    monkeypatch.setattr(cfit, "_pass2", lambda a: reads.append(a[-1]) or orig(a))
    cfit.fit(data, "wild", cfit.FitSpec(mask="tree"))
    assert sum(len(r) for r in reads) > 0


def test_sweep_erosions_from_the_pixel_list(data):
    """The sweep's per-frame statistics equal those computed on whole-frame masks."""
    ds = dataset.open(data)
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(data, "good")
    grid = sw.Grid()
    f = next(dpairs.iter_pairs(data, ps, [ds.shards[0]]))
    stats, std, left = sw.frame_grid_stats(f, "tree", ps.kind, grid)
    for ei, r in enumerate(grid.erosion):
        region = cdata.eroded(frames.mask(f.labels, "tree"), r) & (f.gt > 0)
        m = region & np.isfinite(f.pred)
        assert left[ei, 0] == np.count_nonzero(region) - np.count_nonzero(m)
        if m.any():
            assert std[ei] == np.std(f.gt[m].astype(np.float64))


@pytest.mark.parametrize("seed", range(6))
def test_eroded_at_is_opencv_erosion(seed):
    """The bit-packed erosion of the sweep equals one OpenCV erosion per radius at every listed pixel:
    odd sizes, masks touching the border, masks smaller than the disc, and the full-frame list."""
    rng = np.random.default_rng(seed)
    for trial in range(12):
        h, w = int(rng.integers(1, 70)), int(rng.integers(1, 150))
        m = rng.random((h, w)) < rng.uniform(0.4, 0.995)
        if trial % 2:
            m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
        radii = (0, 1, 2, 3, 5, 10) if trial % 3 else (4, 7, 13, 31)
        idx = np.flatnonzero(m) if trial % 4 else np.arange(m.size)
        got = cdata.eroded_at(m, radii, idx)
        for r, g in zip(radii, got):
            if r == 0:
                assert g is None
            else:
                np.testing.assert_array_equal(g, cdata.eroded(m, r).ravel()[idx])
    m = rng.random((20, 30)) < 0.9
    big = cdata.eroded_at(m, (0, 70), np.flatnonzero(m))  # wider than a 64-bit word: OpenCV itself
    np.testing.assert_array_equal(big[1], cdata.eroded(m, 70)[m])


def test_percentiles_are_numpys_bit_for_bit():
    rng = np.random.default_rng(0)
    qsets = [sorted({q for pair in sw.PAPER_WINSOR for q in pair}), [50], [0], [100],
             [2.5, 97.5], [10, 10, 90], [33.3, 66.6, 12.5], [49, 50, 51]]
    for trial in range(600):
        n = int(rng.integers(1, 300)) if trial % 5 else int(rng.integers(1000, 6000))
        x = rng.normal(size=n) * 10 ** rng.uniform(-3, 3)
        if trial % 3 == 0:
            x = np.round(x, 1)  # ties
        qs = qsets[trial % len(qsets)] if trial % 7 else list(rng.uniform(0, 100, int(rng.integers(1, 6))))
        np.testing.assert_array_equal(cdata.percentiles(x, qs), np.percentile(x, qs))
        x32 = x.astype(np.float32)  # the percentiles of its float64 values
        np.testing.assert_array_equal(cdata.percentiles(x32, qs), np.percentile(x32.astype(np.float64), qs))


def test_clipped_stats_are_the_stats_of_the_clipped_rows():
    rng = np.random.default_rng(1)
    x = 2.0 + np.abs(rng.standard_t(3, 5000))  # positive: 1/x is monotone
    y = 0.7 * x + rng.normal(0, 0.1, x.size)
    pct = np.percentile(x, [0, 1, 5, 10, 30, 70, 90, 95, 99, 100])
    for pairs in ([(0, 9), (1, 8), (2, 7), (3, 6)], [(4, 5), (0, 9)], [(5, 6), (3, 4)]):  # the last: no middle
        bounds = np.array([[pct[a], pct[b]] for a, b in pairs])
        ref = sw._stats(np.stack([np.clip(x, a, b) for a, b in bounds]), y)
        for tail in (sw._tails(x, bounds), None):  # the pixels some row may clip; None: all of them
            np.testing.assert_allclose(sw._clipped_stats(x, y, bounds, tail), ref, rtol=1e-11, atol=1e-9)
        # the tails found in another monotone space of x (the sweep finds them once, in the prediction's)
        inv = np.stack([1 / bounds[:, 1], 1 / bounds[:, 0]], axis=1)
        ref_inv = sw._stats(np.stack([np.clip(1 / x, a, b) for a, b in inv]), y)
        np.testing.assert_allclose(sw._clipped_stats(1 / x, y, inv, sw._tails(x, bounds)), ref_inv, rtol=1e-11,
                                   atol=1e-9)


@pytest.mark.parametrize("how", ["good", "signs"])
def test_sweep_frame_statistics_equal_each_configuration_computed_alone(data, how):
    """Every (erosion, winsorisation, space) row of a frame equals that configuration's own statistics on
    whole-frame masks: clip the eroded pixels' predictions at their percentiles, convert, leave out the
    pixels not finite in any row. ``signs``: predictions of both signs and zeros (the general path)."""
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(data, "good")
    grid = sw.Grid()
    f = next(dpairs.iter_pairs(data, ps, [dataset.open(data).shards[0]]))
    if how == "signs":
        f.pred = f.pred - np.float32(np.median(f.pred[np.isfinite(f.pred)]))
        f.pred[::7, ::5] = 0.0
    stats, std, left = sw.frame_grid_stats(f, "tree", ps.kind, grid)
    for ei, r in enumerate(grid.erosion):
        region = cdata.eroded(frames.mask(f.labels, "tree"), r) & (f.gt > 0)
        m = region & np.isfinite(f.pred)
        if not m.any():
            assert not stats[ei].any() and left[ei].tolist() == [np.count_nonzero(region)] * len(grid.spaces)
            continue
        p, g = f.pred[m].astype(np.float64), f.gt[m].astype(np.float64)
        P = np.stack([np.clip(p, *np.percentile(p, [lo, hi])) for lo, hi in grid.winsor])
        for si, space in enumerate(grid.spaces):
            x, y = cdata.to_space(P, g, space, ps.kind)
            ok = np.isfinite(x).all(axis=0) & np.isfinite(y)
            assert left[ei, si] == np.count_nonzero(region) - np.count_nonzero(ok)
            np.testing.assert_allclose(stats[ei, :, si], sw._stats(x[:, ok], y[ok]), rtol=1e-10, atol=1e-9)


