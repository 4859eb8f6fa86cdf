"""The streaming least-squares accumulator and the box-anchor strategies on constructed data."""

import itertools

import numpy as np
import pytest

from orchardgen.calib.anchor import strategies
from orchardgen.lsq import Accumulator


def _lstsq(x, y, w=None):
    A = np.stack([x, np.ones_like(x)], axis=1)
    if w is not None:
        s = np.sqrt(w)
        return np.linalg.lstsq(A * s[:, None], y * s, rcond=None)[0]
    return np.linalg.lstsq(A, y, rcond=None)[0]


def test_agrees_with_lstsq_to_1e9():
    rng = np.random.default_rng(1)
    x = rng.uniform(0.5, 6, 5000)
    y = 1.7 * x - 0.3 + rng.normal(0, 0.2, x.size)
    a, b = _lstsq(x, y)
    acc = Accumulator()
    for chunk in np.array_split(np.arange(x.size), 37):
        acc.add(x[chunk], y[chunk])
    f = acc.fit()
    assert f.alpha == pytest.approx(a, rel=1e-9) and f.beta == pytest.approx(b, rel=1e-9)
    assert f.n == x.size
    # Weighted, too.
    w = rng.uniform(0.1, 3, x.size)
    a, b = _lstsq(x, y, w)
    f = Accumulator.of(x[:2000], y[:2000], w[:2000]).merge(Accumulator.of(x[2000:], y[2000:], w[2000:])).fit()
    assert f.alpha == pytest.approx(a, rel=1e-9) and f.beta == pytest.approx(b, rel=1e-9)


def test_sse_of_any_line_from_statistics():
    rng = np.random.default_rng(2)
    x, y = rng.normal(3, 1, 999), rng.normal(2, 1, 999)
    acc = Accumulator.of(x, y)
    for a, b in ((1.0, 0.0), (0.3, 1.2), (-2.0, 5.0)):
        assert acc.sse(a, b) == pytest.approx(np.sum((y - a * x - b) ** 2), rel=1e-10)


def test_stable_where_raw_sums_fail():
    rng = np.random.default_rng(3)
    n = 200_000
    x = 1e4 + rng.uniform(0, 1e-3, n)
    y = 2.5 * (x - 1e4) + 7.0 + 1e4 * 0.0 + rng.normal(0, 1e-7, n)
    truth = _lstsq(x - 1e4, y)  # well conditioned reference: alpha 2.5
    acc = Accumulator()
    for chunk in np.array_split(np.arange(n), 50):
        acc.add(x[chunk], y[chunk])
    f = acc.fit()
    assert f.alpha == pytest.approx(truth[0], rel=1e-6)
    # The paper's raw normal equations in float64 lose α entirely here.
    Sxx, Sx, Sxy, Sy = (x * x).sum(), x.sum(), (x * y).sum(), y.sum()
    raw = np.linalg.solve([[Sxx, Sx], [Sx, n]], [Sxy, Sy])
    assert abs(raw[0] - truth[0]) / truth[0] > 1e-3


def test_merge_order_invariance():
    rng = np.random.default_rng(4)
    parts = [Accumulator.of(rng.normal(i, 1 + i, 300), rng.normal(-i, 2, 300)) for i in range(6)]
    fits = []
    for perm in itertools.islice(itertools.permutations(parts), 0, 720, 37):
        fits.append(Accumulator.sum(p.copy() for p in perm).fit())
    # Tree-shaped merges too.
    a = parts[0].copy().merge(parts[1]).merge(parts[2].copy().merge(parts[3]))
    b = parts[4].copy().merge(parts[5])
    fits.append(a.merge(b).fit())
    for f in fits:
        assert f.alpha == pytest.approx(fits[0].alpha, rel=1e-12) and f.beta == pytest.approx(fits[0].beta, rel=1e-12)


def test_scaled_is_weighting():
    rng = np.random.default_rng(5)
    x1, y1 = rng.normal(2, 1, 100), rng.normal(1, 1, 100)
    x2, y2 = rng.normal(4, 1, 50), rng.normal(3, 1, 50)
    lam = 0.05
    f = Accumulator.of(x1, y1).merge(Accumulator.of(x2, y2).scaled(lam)).fit()
    w = np.concatenate([np.ones(100), np.full(50, lam)])
    a, b = _lstsq(np.concatenate([x1, x2]), np.concatenate([y1, y2]), w)
    assert f.alpha == pytest.approx(a, rel=1e-9) and f.beta == pytest.approx(b, rel=1e-9)


def test_degenerate_inputs():
    with pytest.raises(ValueError):
        Accumulator().fit()
    with pytest.raises(ValueError):
        Accumulator.of(np.full(10, 2.0), np.arange(10.0)).fit()


def test_box_strategies_recover_constructed_answers():
    rng = np.random.default_rng(6)
    # Trunk: y = 2x + 1 exactly; box: a cluster whose mean lies on y = 3x - 2.
    xt = rng.uniform(1, 3, 400)
    trunk = Accumulator.of(xt, 2 * xt + 1)
    xb = rng.normal(0.5, 0.01, 100)
    box = Accumulator.of(xb, np.full(100, 3 * 0.5 - 2) + (xb - 0.5) * 0)
    bx, by = box.mx, box.my
    # Shots: two shots with α 2 and 4 and a shared β = 0.5.
    xs1, xs2 = rng.uniform(1, 2, 200), rng.uniform(1, 2, 200)
    shots = {"set/0": Accumulator.of(xs1, 2 * xs1 + 0.5), "set/1": Accumulator.of(xs2, 4 * xs2 + 0.5)}
    s = strategies(trunk, box, shots, (0.0, 1.0))
    assert s["base"] == pytest.approx((2.0, 1.0))
    # fix β: line through the box mean, slope fitted on trunk pixels centred on it.
    a = np.sum((xt - bx) * (2 * xt + 1 - by)) / np.sum((xt - bx) ** 2)
    assert s["fix_beta"] == pytest.approx((a, by - a * bx))
    # fix α: α = mean box GT / mean box prediction; β = mean trunk residual.
    a = by / bx
    assert s["fix_alpha"] == pytest.approx((a, np.mean(2 * xt + 1 - a * xt)))
    assert s["per_shot_alpha"]["beta"] == pytest.approx(0.5)
    assert s["per_shot_alpha"]["alpha"] == pytest.approx({"set/0": 2.0, "set/1": 4.0})
    assert s["lambda_0"] == pytest.approx((2.0, 1.0))
    xa = np.concatenate([xt, xb])
    ya = np.concatenate([2 * xt + 1, np.full(100, by)])
    assert s["lambda_1"] == pytest.approx(tuple(_lstsq(xa, ya)), rel=1e-9)
