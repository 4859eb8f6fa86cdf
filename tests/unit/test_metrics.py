"""Every depth metric against a hand-computed example."""

import math
import os

import numpy as np
import pytest

from orchardgen.depth import metrics

GT = np.array([1.0, 2.0, 4.0, 5.0])
PRED = np.array([1.1, 1.6, 4.0, 6.5])


def test_metrics_by_hand():
    m = metrics.image_metrics(PRED, GT)
    diff = [0.1, -0.4, 0.0, 1.5]
    assert m["abs_rel"] == pytest.approx((0.1 / 1 + 0.4 / 2 + 0 + 1.5 / 5) / 4)
    assert m["sq_rel"] == pytest.approx((0.01 / 1 + 0.16 / 2 + 0 + 2.25 / 5) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt(sum(d * d for d in diff) / 4))
    logd = [math.log(g) - math.log(p) for g, p in zip(GT, PRED)]
    assert m["rmse_log"] == pytest.approx(math.sqrt(sum(d * d for d in logd) / 4))
    assert m["log10"] == pytest.approx(sum(abs(math.log10(p) - math.log10(g)) for g, p in zip(GT, PRED)) / 4)
    md, md2 = sum(logd) / 4, sum(d * d for d in logd) / 4
    assert m["silog"] == pytest.approx(math.sqrt(md2 - 0.5 * md * md))
    assert m["silog100"] == pytest.approx(100 * math.sqrt(md2 - md * md))
    ratios = [max(p / g, g / p) for g, p in zip(GT, PRED)]  # 1.1, 1.25, 1.0, 1.3
    assert m["delta1"] == pytest.approx(2 / 4)  # 1.25 itself is not < 1.25
    assert m["delta2"] == pytest.approx(4 / 4) and m["delta3"] == 1.0
    assert ratios[1] == pytest.approx(1.25)
    sst = sum((g - GT.mean()) ** 2 for g in GT)
    assert m["r2"] == pytest.approx(1 - sum(d * d for d in diff) / sst)


def test_pooled_per_image_and_median_scaled():
    acc = metrics.MetricAccumulator()
    acc.add_frame(PRED[:2], GT[:2], "a")
    acc.add_frame(PRED[2:], GT[2:], "b")
    r = acc.result()
    assert r["pooled"]["rmse"] == pytest.approx(metrics.image_metrics(PRED, GT)["rmse"])
    per = [metrics.image_metrics(PRED[:2], GT[:2])["rmse"], metrics.image_metrics(PRED[2:], GT[2:])["rmse"]]
    assert r["per_image"]["rmse"] == pytest.approx(np.mean(per))
    # Median scaling: a prediction off by a constant factor scores perfectly.
    acc = metrics.MetricAccumulator()
    acc.add_frame(GT * 3.0, GT)
    assert acc.result()["median_scaled"]["pooled"]["rmse"] == pytest.approx(0.0, abs=1e-12)
    assert acc.result()["pooled"]["rmse"] > 1
    assert r["frames"] == 2 and r["pixels"] == 4


def test_invalid_pixels_are_clamped_scored_and_counted():
    gt = np.array([1.0, 2.0, 3.0])
    pred = np.array([1.0, np.nan, 3.0])  # 1 NaN pixel in 3
    acc = metrics.MetricAccumulator()
    acc.add_frame(pred, gt, "a")
    r = acc.result()
    assert r["invalid_pixels"] == 1 and r["invalid_fraction"] == pytest.approx(1 / 3)
    assert r["pixels"] == 3
    assert r["pooled"]["rmse"] == pytest.approx(math.sqrt((2.0 - 1e-3) ** 2 / 3))
    rm = metrics.RMSE()
    rm.add(np.array([0.0, -1.0, 2.0]), np.array([1.0, 1.0, 2.0]))
    rm.add(np.array([np.inf]), np.array([2.0]))
    assert rm.invalid == 3 and rm.n == 4 and rm.invalid_fraction == pytest.approx(0.75)
    e1 = math.sqrt(2 * (1 - 1e-3) ** 2 / 3)
    e2 = 2 - 1e-3
    assert rm.per_image == pytest.approx((e1 + e2) / 2)
    assert rm.pooled == pytest.approx(math.sqrt((2 * (1 - 1e-3) ** 2 + (2 - 1e-3) ** 2) / 4))
    other = metrics.RMSE().add_sums(4.0, 4, 1)
    assert rm.merge(other).images == 3 and rm.invalid == 4
    with pytest.raises(ValueError):
        metrics.clamp_scored(np.ones(2), floor=float("nan"))


def test_eval_of_a_set_of_one_value_scores_it_without_a_fitted_line(tmp_path):
    """A model that predicts one value on every scored pixel (a fine-tuned tiny model's saturated head, say) is
    scored like any other; only the diagnostic GT-against-prediction line is undetermined: null, with why, and
    the density plot draws none (it stopped the scale model's study with a traceback)."""
    import numpy as np

    from orchardgen import dataset
    from orchardgen.depth import evaluate
    from orchardgen.depth.predictions import Writer
    from tests.helpers.shards import make_dataset

    d = make_dataset(tmp_path / "d")
    ds = dataset.open(d)
    with Writer(d, "flat", "metric", {"test": True}) as w:
        for e in ds.shards:
            w.write_task(e["task_id"], ((f["frame_id"], np.full(f["depth"].shape, 2.0, np.float32))
                                        for f in ds.rows(e, columns=["frame_id", "depth"])))
        w.finish([], [])
    doc, plots = evaluate.evaluate(d, "flat", "trunk", (0.0, 100.0), "val")
    assert doc["pixels"] > 0 and np.isfinite(doc["pooled"]["rmse"])
    assert doc["fitted_line"]["gt_vs_pred_alpha"] is None and "no spread" in doc["fitted_line"]["note"]
    assert plots["fit"] is None
    paths = evaluate.write_plots(plots, str(tmp_path / "flat"))
    assert paths and all(os.path.isfile(p) for p in paths)
