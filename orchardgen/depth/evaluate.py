"""``orchardgen predictions eval``: depth metrics of a metric prediction set on a split, with plots.

Every masked GT pixel in the depth range is scored; a prediction ≤ 0 or non-finite at the floor, counted
(``invalid_pixels``, ``invalid_fraction``). Metrics are given pixel-pooled and per image then averaged
(the headline). With a second set (``against``), both are scored on the frames they share only, and the
document says how many frames that is and how many each set has that the other lacks.
"""

from __future__ import annotations

import numpy as np

from orchardgen.dataset.select import rows_of, split_entries
from orchardgen.depth import by_part, join, metrics, provenance, sensor_score
from orchardgen.depth import pairs as dpairs
from orchardgen.depth.metrics import check_floor
from orchardgen.errors import InputError
from orchardgen.depth.predictions import PredictionSet
from orchardgen.parallel import Workers

SAMPLE_PER_FRAME = 2000
SAMPLE_CAP = 400_000


def _pass(args):
    """Metrics of one shard, and a bounded, seeded sample of (gt, pred) pixels for the plots."""
    import zlib

    data_dir, pred_name, entry, mask, lo, hi, floor, depth_kind, only = args
    ps = PredictionSet(data_dir, pred_name)
    acc = metrics.MetricAccumulator(floor)
    cuts = by_part.CutErrors(floor)
    gs, prs = [], []
    for f in dpairs.iter_pairs(data_dir, ps, [entry], depth_kind=depth_kind, stage="eval", with_parts=True):
        if only is not None and f.frame_id not in only:
            continue
        cuts.add(by_part.cut_samples(f, (lo, hi)), lambda s: s.values(f.pred))  # visible spur cut points
        # Every masked GT pixel is scored: an invalid prediction at the floor, counted (never dropped).
        m = dpairs.label_mask(f.labels, mask) & (f.gt > 0) & (f.gt >= lo) & (f.gt <= hi)
        if not m.any():
            continue
        p = f.pred[m].astype(np.float64)
        g = f.gt[m].astype(np.float64)
        acc.add_frame(p, g, f.frame_id)
        ok = np.isfinite(p) & (p > 0)  # the plots show the valid predictions
        rng = np.random.default_rng(zlib.crc32(f.frame_id.encode()))
        idx = rng.choice(int(ok.sum()), size=min(SAMPLE_PER_FRAME, int(ok.sum())), replace=False)
        gs.append(g[ok][idx])
        prs.append(p[ok][idx])
    g = np.concatenate(gs) if gs else np.zeros(0)
    p = np.concatenate(prs) if prs else np.zeros(0)
    return acc, g, p, cuts


def _metric_set(data_dir, name: str, option: str) -> PredictionSet:
    ps = PredictionSet(data_dir, name)
    if ps.kind != "metric":
        raise InputError(f"{option}: {name} holds {ps.kind} predictions; calibrate them first"
                         " (orchardgen calibrate fit, then predictions calibrate)")
    return ps


def _score(data_dir, ps, entries, mask, lo, hi, floor, depth_kind, pool: Workers, only=None):
    parts = pool.map(_pass, [(str(data_dir), ps.name, e, mask, lo, hi, floor, depth_kind,
                              None if only is None else only.get(e["task_id"], set())) for e in entries],
                     rows_of(entries))
    acc = metrics.MetricAccumulator(floor)
    for p in parts:
        acc.merge(p[0])
    return acc, parts


def _cut_points(parts) -> dict:
    """The cut-point depth error of the frames scored (:class:`orchardgen.depth.by_part.CutErrors`; None
    where no frame has pruning ground truth) and the frames without it."""
    cuts = by_part.CutErrors()
    for p in parts:
        cuts.merge(p[3])
    return {"cut_point_depth_error": cuts.report(), "frames_without_parts": cuts.frames_without_parts}


def evaluate(data_dir, pred_name: str, mask: str = "trunk", depth_range=(0.01, 20.0), split: str = "val",
             jobs: int = 1, floor: float = metrics.FLOOR_M, depth_kind: str | None = None,
             against: str | None = None, split_draw: dict | None = None) -> tuple[dict, dict]:
    """Metrics of ``pred_name`` (and the plots' samples). ``against``: a second metric set; both are then
    scored on the frames they share only (``doc["against"]`` holds the second set's metrics, ``doc["shared"]``
    the frame counts). ``split_draw``: the trees re-drawn at read time, ``split`` then train or val
    (:func:`orchardgen.dataset.select.split_entries`). ``jobs``: worker processes, one set for every pass."""
    with Workers(jobs) as pool:
        return _evaluate(data_dir, pred_name, mask, depth_range, split, pool, floor, depth_kind, against, split_draw)


def _evaluate(data_dir, pred_name: str, mask: str, depth_range, split: str, pool: Workers, floor: float,
              depth_kind: str | None, against: str | None, split_draw: dict | None) -> tuple[dict, dict]:
    ps = _metric_set(data_dir, pred_name, "--pred")
    other = _metric_set(data_dir, against, "--against") if against is not None else None
    if other is not None and other.name == ps.name:
        raise InputError(f"--against: {against} is the --pred set itself")
    lo, hi = depth_range
    if not (0 <= lo < hi):
        raise InputError(f"--range: must be MIN MAX with 0 <= MIN < MAX, got {lo} {hi}")
    by_split, draw = split_entries(data_dir, (split,), split_draw)
    entries = by_split[split]
    if not entries:
        raise InputError(f"{data_dir}: no shards in split {split!r}")
    check_floor(floor)
    depth = dpairs.check_depth_kinds(data_dir, ps, entries, depth_kind, "eval")
    if other is not None:
        dpairs.check_depth_kinds(data_dir, other, entries, depth_kind, "eval")
    cov = join.coverage(ps, entries)
    cov.warn()
    only, shared = None, None
    if other is not None:
        only, counts = {}, {"frames_compared": 0, f"frames_only_in_{ps.name}": 0, f"frames_only_in_{other.name}": 0}
        for e in entries:
            a, b = set(ps.frame_ids(e["task_id"])), set(other.frame_ids(e["task_id"]))
            only[e["task_id"]] = a & b
            counts["frames_compared"] += len(a & b)
            counts[f"frames_only_in_{ps.name}"] += len(a - b)
            counts[f"frames_only_in_{other.name}"] += len(b - a)
        if not counts["frames_compared"]:
            raise InputError(f"--against: {ps.name} and {other.name} share no frame in split {split!r}")
        shared = {**counts, "note": f"both sets are scored on the {counts['frames_compared']} frames they share only"}
    acc, parts = _score(data_dir, ps, entries, mask, lo, hi, floor, depth_kind, pool, only)
    out = acc.result()
    if out["pixels"] == 0:
        raise InputError(f"--pred {pred_name}: no valid {mask} pixels in split {split!r} within {lo}–{hi} m")
    try:  # a diagnostic: a set of one value on these pixels scores, it just has no line
        f = acc.fit.fit()
        fit, line = (f.alpha, f.beta), {"gt_vs_pred_alpha": f.alpha, "gt_vs_pred_beta": f.beta}
    except ValueError as exc:
        fit, line = None, {"gt_vs_pred_alpha": None, "gt_vs_pred_beta": None, "note": str(exc)}
    doc = {"pred": pred_name, "mask": mask, "split": split, "range_m": [lo, hi], "depth_kind": depth["depth_kind"],
           **cov.to_dict(), **out,
           "fitted_line": line,
           "images": acc.images, **_cut_points(parts), "split_draw": draw,
           "provenance": provenance.record(data_dir, ps, mask=mask, depth_kind=depth["depth_kind"], floor_m=floor)}
    if other is not None:
        oacc, oparts = _score(data_dir, other, entries, mask, lo, hi, floor, depth_kind, pool, only)
        doc["shared"] = shared
        doc["against"] = {"pred": other.name, **oacc.result(), "images": oacc.images, **_cut_points(oparts),
                          "provenance": provenance.record(data_dir, other, mask=mask,
                                                          depth_kind=depth["depth_kind"], floor_m=floor)}
    for d, s in ((doc, ps), (doc.get("against"), other)):  # a sensor's set: coverage, RMSE over measured pixels
        if d is not None and sensor_score.is_sensor_set(s):
            d["sensor"] = sensor_score.score(data_dir, s, entries, mask, lo, hi, floor, depth_kind, only, pool)
    g = np.concatenate([p[1] for p in parts])
    pr = np.concatenate([p[2] for p in parts])
    step = max(1, len(g) // SAMPLE_CAP)
    plots = {"gt": g[::step], "pred": pr[::step], "fit": fit}
    return doc, plots


def _rows(doc: dict, prefix: str = "", width: int = 14) -> list[str]:
    names = metrics.NAMES
    out = []
    for label, m in (("pooled", doc["pooled"]), ("per-image", doc["per_image"]),
                     ("median-scaled", doc["median_scaled"]["pooled"])):
        out.append(f"{prefix + label:{width}s}" + "".join(f"{m[n]:10.4g}" for n in names))
    return out


def table(doc: dict) -> str:
    names = metrics.NAMES
    other = doc.get("against")
    width = 27 if other else 14
    rows = [f"{'':{width}s}" + "".join(f"{n:>10s}" for n in names)]
    if other is None:
        rows += _rows(doc)
    else:
        rows += _rows(doc, f"{doc['pred'][:12]} ", width) + _rows(other, f"{other['pred'][:12]} ", width)

    def counts(d):
        return (f"{d['pred']} on {doc['split']} {doc['mask']} pixels in {doc['range_m'][0]:g}–{doc['range_m'][1]:g} m:"
                f" {d['frames']} frames, {d['pixels']} pixels, {d['invalid_pixels']} invalid predictions"
                f" ({100 * d['invalid_fraction']:.3g} %) scored at the {1000 * d['floor_m']:g} mm floor")

    if other is None:
        rows.append(counts(doc) + f", {doc['frames_missing_prediction']} frames without a prediction")
    else:
        sh = doc["shared"]
        rows += [counts(doc), counts(other),
                 f"compared on the {sh['frames_compared']} frames both sets have; left out:"
                 f" {sh['frames_only_in_' + doc['pred']]} frames only in {doc['pred']},"
                 f" {sh['frames_only_in_' + other['pred']]} only in {other['pred']}"]
    for d in (doc, other):
        if d is not None and "cut_point_depth_error" in d:
            rows.append(f"{d['pred']}: cut points (visible spurs, {doc['split']}): {by_part.line(d['cut_point_depth_error'])}")
    rows += [sensor_score.line(d["sensor"], d, d["floor_m"]) for d in (doc, other) if d is not None and "sensor" in d]
    return "\n".join(rows) + "\n"


def write_plots(plots: dict, prefix) -> list[str]:
    """pred-vs-GT density with the fitted line, and the residual against depth, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from orchardgen import atomic

    g, p = plots["gt"], plots["pred"]
    lo, hi = np.percentile(np.concatenate([g, p]), [0.2, 99.8])
    pad = 0.05 * (hi - lo + 1e-6)
    lo, hi = max(0.0, lo - pad), hi + pad
    out = []
    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=120)
    h, xe, ye = np.histogram2d(g, np.clip(p, lo, hi), bins=120, range=((lo, hi), (lo, hi)))
    ax.imshow(np.log1p(h.T), origin="lower", extent=(lo, hi, lo, hi), cmap="magma", aspect="auto")
    xs = np.array([lo, hi])
    ax.plot(xs, xs, color="white", lw=0.8, ls="--", label="prediction = GT")
    if plots["fit"] is not None:  # none for a set of one value on these pixels
        a, b = plots["fit"]
        ax.plot(xs, (xs - b) / a if a else xs, color="cyan", lw=1.0,
                label=f"least squares: GT = {a:.3f}·pred + {b:.3f}")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("ground-truth depth (m)")
    ax.set_ylabel("predicted depth (m)")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(f"prediction against ground truth (log density, {len(g)} sampled pixels)", fontsize=8)
    path = f"{prefix}_density.png"
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
    out.append(path)

    r = p - g
    edges = np.linspace(g.min(), g.max() + 1e-9, 31)
    which = np.digitize(g, edges) - 1
    centres, q10, q50, q90 = [], [], [], []
    for i in range(len(edges) - 1):
        sel = r[which == i]
        if sel.size >= 20:
            centres.append((edges[i] + edges[i + 1]) / 2)
            a10, a50, a90 = np.percentile(sel, [10, 50, 90])
            q10.append(a10)
            q50.append(a50)
            q90.append(a90)
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
    ax.fill_between(centres, q10, q90, alpha=0.3, label="10–90 %")
    ax.plot(centres, q50, label="median")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("ground-truth depth (m)")
    ax.set_ylabel("prediction − GT (m)")
    ax.set_title("residual against depth", fontsize=9)
    ax.legend(fontsize=7)
    path = f"{prefix}_residual.png"
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
    out.append(path)
    return out
