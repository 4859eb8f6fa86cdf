"""``calibrate fit`` and ``predictions calibrate``: α, β from train trees, scored on validation trees.

Pass 1 streams every frame once and accumulates preprocessed statistics: the global and per-shot fits
from train frames only, per-tree fits from each tree's own frames (non-finite predictions are left out of
the fit and counted). Pass 2 streams every frame again and scores the fits in metres on every scored pixel
(mask ∩ GT > 0; preprocessing only shapes the fit): a calibrated depth ≤ 0 or non-finite is scored at the
floor and counted (:class:`orchardgen.depth.metrics.RMSE`), and every RMSE is given per image then
averaged (``*_rmse_per_image``, the headline) and pixel-pooled (``*_rmse_pooled``). Shards reduce in
parallel (``jobs``): their statistics merge in any order.

Per-tree fits use a tree's own ground truth, so they cannot transfer to unseen trees: they are reported
for analysis only, on each split, as the output says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orchardgen import __version__
from orchardgen.calib import data as cdata
from orchardgen.dataset.select import entries_for, rows_of, seeded, selects, split_entries
from orchardgen.depth import by_part, join, provenance
from orchardgen.depth import pairs as dpairs
from orchardgen.depth.metrics import FLOOR_M, RMSE, check_floor
from orchardgen.depth.pairs import pairs_of
from orchardgen.lsq import Accumulator, dot
from orchardgen.errors import InputError
from orchardgen.depth.predictions import PredictionSet
from orchardgen.documents.calibration import Calibration
from orchardgen.parallel import Workers

PER_TREE_NOTE = ("per-tree fits use each tree's own ground truth: they cannot transfer to unseen trees and are"
                 " reported for analysis only")
AVERAGING = ("*_rmse_per_image: the RMSE of each image, averaged over images (the headline); *_rmse_pooled: the"
             " RMSE of all pixels at once; invalid pixels (calibrated depth <= 0 or non-finite) are scored at"
             " floor_m and counted")


@dataclass(frozen=True)
class FitSpec:
    mask: str = "trunk"
    space: str = "depth"
    pre: cdata.Preprocess = field(default_factory=cdata.Preprocess)
    train_split: str = "train"
    floor: float = FLOOR_M  # metres: invalid calibrated depths are scored here
    depth_kind: str | None = None  # None: planar pinhole frames only; planar / range: convert to it


def fit_values(f: dpairs.FramePair, spec: FitSpec, kind: str):
    """Preprocessed ``(x, y, gt_std, left_out)`` of one frame for the fit: ``left_out`` counts the pixels of
    the (eroded) mask with GT > 0 whose prediction, or its value in the fit space, is not finite (left out of
    the fit, counted); x and y are empty when no pixel is left to fit."""
    base = cdata.fit_region(f, spec.mask, spec.pre.erosion)
    m = base & np.isfinite(f.pred)
    left = int(np.count_nonzero(base)) - int(np.count_nonzero(m))
    if not m.any():
        return np.zeros(0), np.zeros(0), 0.0, left
    pred = cdata.winsorize(f.pred[m].astype(np.float64), *spec.pre.winsor)
    gt = f.gt[m]
    x, y = cdata.to_space(pred, gt, spec.space, kind)
    ok = np.isfinite(x) & np.isfinite(y)
    left += int(ok.size - np.count_nonzero(ok))
    return x[ok], y[ok], float(np.std(gt.astype(np.float64))), left


@dataclass
class ScoreMoments:
    """What pass 2 needs of one frame's scored pixels (mask ∩ GT > 0) to score any depth-space line exactly
    without its pixels: the moments of (x, GT) over the pixels whose x (the prediction in the depth space) is
    finite, the range of x there, and the floor error of the others (invalid for every line)."""

    frame_id: str
    split: str
    shot_key: str
    tree_id: str
    acc: Accumulator
    x_min: float
    x_max: float
    n_bad: int  # scored pixels whose x is not finite: at the floor for every line
    bad_sse: float  # Σ (floor − GT)² over them

    def sse(self, alpha: float, beta: float):
        """(squared-error sum, invalid pixels) of ``depth = α·x + β`` over the frame's scored pixels, or None
        when the line gives a depth ≤ 0 somewhere (those pixels need the frame itself)."""
        a = self.acc
        if a.w == 0:
            return self.bad_sse, self.n_bad
        if not (alpha * self.x_min + beta > 0 and alpha * self.x_max + beta > 0):
            return None
        r = a.my - alpha * a.mx - beta
        e2 = max(a.cyy - 2 * alpha * a.cxy + alpha * alpha * a.cxx + a.w * r * r, 0.0)
        if not math.isfinite(e2):
            return None
        return e2 + self.bad_sse, self.n_bad

    @property
    def n(self) -> int:
        return int(self.acc.w) + self.n_bad


def score_moments(f: dpairs.FramePair, spec: FitSpec, kind: str, with_values: bool = False):
    """:class:`ScoreMoments` of one frame (None: no scored pixel); ``with_values``: also the (x, GT) of its
    finite-x pixels, ``(moments, x, g)``."""
    idx, g = dpairs.scored_index(f, spec.mask)  # the pixels and order of f.pred[m], f.gt[m]: the same sums
    if not idx.size:
        return (None, None, None) if with_values else None
    x, g = cdata.to_space(f.pred.reshape(-1)[idx], g, "depth", kind)
    fin = np.isfinite(x)
    if fin.all():
        bad_sse, n_bad = 0.0, 0
    else:
        miss = g[~fin] - spec.floor
        bad_sse, n_bad = dot(miss, miss), int(miss.size)
        x, g = x[fin], g[fin]
    sm = ScoreMoments(f.frame_id, f.split, f.shot_key, f.tree_id, Accumulator.of(x, g),
                      float(x.min()) if x.size else math.nan, float(x.max()) if x.size else math.nan,
                      n_bad, bad_sse)
    return (sm, x, g) if with_values else sm


def _fit_is_scoring(spec: FitSpec, kind: str) -> bool:
    """Whether a frame's fit pixels and values are its scored finite-x ones (no erosion, no winsorisation,
    depth space, x finite exactly where the prediction is): the fit then reuses :func:`score_moments`."""
    lo, hi = spec.pre.winsor
    return spec.space == "depth" and spec.pre.erosion <= 0 and lo <= 0 and hi >= 100 and kind != "disparity"


def _pass1(args):
    data_dir, pred_name, entry, spec, cut_split = args
    ps = PredictionSet(data_dir, pred_name)
    out = {"global": Accumulator(), "per_shot": {}, "per_tree": {}, "frames": 0, "skipped_std": 0, "empty": 0,
           "left_out": 0, "moments": [], "cuts": []}
    reuse = _fit_is_scoring(spec, ps.kind)
    # The cut-point error of the split it is reported on (validation): each frame's cut points and its raw
    # prediction there, a few numbers, calibrated once the fits are known.
    cuts = entry.get("selected_as", entry["split"]) == cut_split
    for f in pairs_of(data_dir, ps, entry, depth_kind=spec.depth_kind, stage="calibrate fit", with_parts=cuts):
        out["frames"] += 1
        if cuts:
            cs = by_part.cut_samples(f)
            out["cuts"].append((f.shot_key, cs, None if cs is None else cs.values(f.pred)))
        if spec.space == "depth":  # pass 2 then scores this frame from these, without decoding it again
            sm, _, gs = score_moments(f, spec, ps.kind, with_values=True)
            if sm is not None:
                out["moments"].append(sm)
        if reuse:  # the fit's pixels are the scored finite ones: the same statistics
            a = sm.acc if sm is not None else Accumulator()
            left = sm.n_bad if sm is not None else 0
            empty = a.w == 0
            std = float(np.std(gs)) if not empty and spec.pre.min_gt_std > 0 else 0.0
        else:
            x, y, std, left = fit_values(f, spec, ps.kind)
            empty = x.size == 0
        if f.split == spec.train_split:
            out["left_out"] += left
        if empty:
            out["empty"] += 1
            continue
        if std < spec.pre.min_gt_std:
            out["skipped_std"] += 1
            continue
        if not reuse:
            a = Accumulator.of(x, y)
        out["per_tree"].setdefault(f.tree_id, Accumulator()).merge(a)
        if f.split == spec.train_split:
            out["global"].merge(a)
            out["per_shot"].setdefault(f.shot_key, Accumulator()).merge(a)
    return out


def _lines_of(shot_key, tree_id, split, fits, metric: bool):
    """(result key, accumulator key, (α, β)) of every line a frame is scored with."""
    g, shots, trees = fits["global"], fits["per_shot"], fits["per_tree"]
    out = []
    if g is not None:
        out.append(("global", split, g))
    if shot_key in shots:
        out += [("per_shot", split, shots[shot_key]), ("per_shot_keys", (shot_key, split), shots[shot_key])]
    if tree_id in trees:
        out.append(("per_tree", tree_id, trees[tree_id]))
    if metric:
        out.append(("uncal", split, (1.0, 0.0)))  # as predicted: ≤ 0 or non-finite at the floor
    return out


def _score_moments(moments, fits, spec: FitSpec, metric: bool):
    """Pass 2 from pass 1's :class:`ScoreMoments` (depth space): the result dicts of :func:`_pass2`, and the
    frame ids some line of which gives a depth ≤ 0 somewhere (scored from their pixels by :func:`_pass2`)."""
    out = {"global": {}, "per_shot": {}, "per_shot_keys": {}, "per_tree": {}, "uncal": {}}
    again = set()
    for sm in moments:
        lines = _lines_of(sm.shot_key, sm.tree_id, sm.split, fits, metric)
        sums = [sm.sse(*ab) for _, _, ab in lines]
        if any(s is None for s in sums):
            again.add(sm.frame_id)
            continue
        for (res, key, _), (sse, bad) in zip(lines, sums):
            out[res].setdefault(key, RMSE(spec.floor)).add_sums(sse, sm.n, bad)
    return out, again


def _pass2(args):
    data_dir, pred_name, entry, spec, fits, only = args
    ps = PredictionSet(data_dir, pred_name)
    g, shots, trees = fits["global"], fits["per_shot"], fits["per_tree"]
    out = {"global": {}, "per_shot": {}, "per_shot_keys": {}, "per_tree": {}, "uncal": {}}

    def acc(d, key):
        return d.setdefault(key, RMSE(spec.floor))

    for f in pairs_of(data_dir, ps, entry, depth_kind=spec.depth_kind, stage="calibrate fit"):
        if only is not None and f.frame_id not in only:
            continue
        m = dpairs.scored_pixels(f, spec.mask)  # every one is scored: invalid ones at the floor, counted
        if not m.any():
            continue
        pred, gt = f.pred[m], f.gt[m].astype(np.float64)
        s = f.split
        if g is not None:
            acc(out["global"], s).add(cdata.calibrated_depth(pred, *g, spec.space, ps.kind), gt)
        if f.shot_key in shots:
            cal = cdata.calibrated_depth(pred, *shots[f.shot_key], spec.space, ps.kind)
            acc(out["per_shot"], s).add(cal, gt)
            acc(out["per_shot_keys"], (f.shot_key, s)).add(cal, gt)
        if f.tree_id in trees:
            acc(out["per_tree"], f.tree_id).add(cdata.calibrated_depth(pred, *trees[f.tree_id], spec.space, ps.kind),
                                                gt)
        if ps.kind == "metric":
            acc(out["uncal"], s).add(pred, gt)  # as predicted: ≤ 0 or non-finite at the floor
    return out


CUT_NOTE = ("depth error at the pixel of each visible spur cut point (calibrated depth - GT there; invalid"
            " depths at the floor; to_point: against the cut point's own depth) over the validation frames, per"
            " fit; null where no frame has pruning ground truth (shards before orchardgen.shard/3)")


def cut_points(samples, fits, spec: FitSpec, kind: str, split: str) -> dict:
    """The cut-point depth error (:class:`orchardgen.depth.by_part.CutErrors`) of the validation frames'
    ``(shot key, cut samples, raw prediction there)`` under the global fit, the per-shot fits (frames whose
    shot has a fit) and, for metric sets, as predicted."""
    stages = {"global": by_part.CutErrors(spec.floor), "per_shot": by_part.CutErrors(spec.floor)}
    if kind == "metric":
        stages["uncalibrated"] = by_part.CutErrors(spec.floor)
    g, shots = fits["global"], fits["per_shot"]
    for shot_key, s, raw in samples:
        lines = [("global", g)] + ([("per_shot", shots[shot_key])] if shot_key in shots else []) \
            + ([("uncalibrated", None)] if kind == "metric" else [])
        for name, ab in lines:
            d = None if s is None else raw if ab is None else cdata.calibrated_depth(raw, *ab, spec.space, kind)
            stages[name].add(s, d)
    frames = stages["global"]
    return {"split": split, "frames": frames.frames, "frames_without_parts": frames.frames_without_parts,
            **{k: v.report() for k, v in stages.items()}, "note": CUT_NOTE}


def _merge_dicts(parts, key):
    out = {}
    for p in parts:
        for k, v in p[key].items():
            if k in out:
                out[k].merge(v)
            else:
                out[k] = v
    return out


def _try_fit(acc: Accumulator):
    try:
        f = acc.fit()
        return f.alpha, f.beta
    except ValueError:
        return None


def report(d: dict, key, prefix: str) -> dict:
    """``d[key]``'s :meth:`RMSE.report` (``prefix_rmse_per_image``, ``prefix_rmse_pooled``, ...), or the
    report of nothing scored."""
    return d[key].report(prefix) if key in d else RMSE.empty_report(prefix)


def fit(data_dir, pred_name: str, spec: FitSpec, jobs: int = 1, val_split: str = "val",
        rescore_pixels: bool = False, split_draw: dict | None = None) -> dict:
    """Run both passes and return the calib.json document. ``jobs``: worker processes, one set for both passes.
    ``rescore_pixels``: score every frame from its pixels in a second read (the reference the moments of a
    depth-space fit are tested and timed against)."""
    with Workers(jobs) as pool:
        return _fit(data_dir, pred_name, spec, pool, val_split, rescore_pixels, split_draw)


def _fit(data_dir, pred_name: str, spec: FitSpec, pool: Workers, val_split: str, rescore_pixels: bool,
         split_draw: dict | None) -> dict:
    ps = PredictionSet(data_dir, pred_name)
    if spec.space not in cdata.SPACES:
        raise InputError(f"--space: must be depth or inverse, got {spec.space!r}")
    check_floor(spec.floor)
    by_split, draw = split_entries(data_dir, (spec.train_split, val_split), split_draw)
    if seeded(split_draw) or selects(split_draw):  # the drawn trees and selected frames only, in manifest order
        order = {e["task_id"]: i for i, e in enumerate(entries_for(data_dir))}
        entries = sorted((e for es in by_split.values() for e in es), key=lambda e: order[e["task_id"]])
    else:
        entries = entries_for(data_dir)
    if not any(e.get("selected_as", e["split"]) == spec.train_split for e in entries):
        raise InputError(f"{data_dir}: no shards in the train split {spec.train_split!r}")
    depth = dpairs.check_depth_kinds(data_dir, ps, entries, spec.depth_kind, "calibrate fit")
    cov = join.coverage(ps, entries)  # `calibrate fit` warns from the document (frames.missing_prediction)
    p1 = pool.map(_pass1, [(str(data_dir), pred_name, e, spec, val_split) for e in entries], rows_of(entries))
    glob = Accumulator.sum(p["global"] for p in p1)
    shots = _merge_dicts(p1, "per_shot")
    trees = _merge_dicts(p1, "per_tree")
    g = _try_fit(glob)
    if g is None:
        raise InputError(f"--pred {pred_name}: no train pixels with spread to fit (mask {spec.mask!r},"
                         f" {sum(p['frames'] for p in p1)} frames, {sum(p['skipped_std'] for p in p1)} left out by"
                         " --min-gt-std)")
    shot_fits = {k: f for k, a in shots.items() if (f := _try_fit(a)) is not None}
    tree_fits = {k: f for k, a in trees.items() if (f := _try_fit(a)) is not None}
    fits = {"global": g, "per_shot": shot_fits, "per_tree": tree_fits}
    if spec.space == "depth" and not rescore_pixels:
        # Depth-space lines are scored exactly from each frame's moments (Σ(αx+β−y)² needs no pixels) when
        # they give a positive depth over the frame's whole range of x; only frames where some line does not
        # are read again, and scored from their pixels.
        p2, again = [], {}
        for p, e in zip(p1, entries):
            part, ids = _score_moments(p["moments"], fits, spec, ps.kind == "metric")
            p2.append(part)
            if ids:
                again[e["task_id"]] = ids
        redo = [(str(data_dir), pred_name, e, spec, fits, again[e["task_id"]]) for e in entries
                if e["task_id"] in again]
        p2 += pool.map(_pass2, redo, [len(r[-1]) for r in redo])
    else:
        p2 = pool.map(_pass2, [(str(data_dir), pred_name, e, spec, fits, None) for e in entries],
                      rows_of(entries))
    gl, ps_, psk, pt, un = (_merge_dicts(p2, k) for k in ("global", "per_shot", "per_shot_keys", "per_tree", "uncal"))

    tr, va = spec.train_split, val_split

    def scores(d, key_train, key_val):
        return {**report(d, key_train, "train"), **report(d, key_val, "val")}

    split_of_tree = {e["tree_id"]: e.get("selected_as", e["split"]) for e in entries}
    doc = {
        "orchardgen_version": __version__,
        "pred": pred_name, "kind": ps.kind, "space": spec.space, "mask": spec.mask,
        "config": spec.pre.to_dict(), "depth_kind": depth["depth_kind"], "floor_m": spec.floor,
        "averaging": AVERAGING,
        "splits": {"train": tr, "validation": va},
        "split_draw": draw,
        "frames": {"with_prediction": cov.with_prediction, "missing_prediction": cov.missing,
                   "fit_frames": sum(p["frames"] for p in p1),
                   "left_out_min_gt_std": sum(p["skipped_std"] for p in p1),
                   "without_valid_pixels": sum(p["empty"] for p in p1),
                   "depth_converted": depth["frames_converted"]},
        "fit_pixels": {"used": glob.w, "left_out_non_finite": sum(p["left_out"] for p in p1),
                       "note": "train pixels whose prediction is not finite (in the fit space) are left out of the"
                               " fit and counted; scoring puts them at the floor"},
        "global": {"alpha": g[0], "beta": g[1], "n": glob.w, **scores(gl, tr, va)},
        "per_shot": {
            **scores(ps_, tr, va),
            "note": "one fit per camera set and shot index (the same camera pose across trees), from train frames",
            "shots": {k: {"alpha": f[0], "beta": f[1], "n": shots[k].w, **scores(psk, (k, tr), (k, va))}
                      for k, f in sorted(shot_fits.items())},
        },
        "per_tree": {
            "note": PER_TREE_NOTE,
            "trees": {k: {"alpha": f[0], "beta": f[1], "n": trees[k].w, "split": split_of_tree.get(k),
                          **(pt[k].to_dict() if k in pt else {"rmse_per_image": None, "rmse_pooled": None})}
                      for k, f in sorted(tree_fits.items())},
        },
    }
    if ps.kind == "metric":
        doc["uncalibrated"] = scores(un, tr, va)
    doc["cut_point_depth_error"] = cut_points([c for p in p1 for c in p["cuts"]], fits, spec, ps.kind, va)
    doc["provenance"] = provenance.record(data_dir, ps, mask=spec.mask, space=spec.space, config=spec.pre.to_dict(),
                                          depth_kind=depth["depth_kind"], floor_m=spec.floor)
    return doc


def apply(data_dir, calib: Calibration, pred_name: str, out_name: str, granularity: str = "global",
          force: bool = False, where: str = "--calib") -> dict:
    """Write a new (metric) prediction set: the calibration applied to every frame of ``pred_name``, after
    :func:`orchardgen.depth.provenance.check_provenance` (``force``: a mismatch is a warning). Pixels the fit
    maps to no positive depth are stored non-finite and counted (the manifest's ``calibration``); ``predictions eval``
    scores them at the floor."""
    from orchardgen.depth.predictions import Writer

    ps = PredictionSet(data_dir, pred_name)
    if calib.kind != ps.kind:
        raise InputError(f"--calib: fitted on {calib.kind} predictions, but {pred_name} holds {ps.kind}")
    provenance.check_provenance(calib, data_dir, ps, force, where)
    space = calib.space
    if granularity not in ("global", "per_shot"):
        raise InputError(f"--granularity: must be global or per_shot, got {granularity!r}")
    body = calib.to_json()
    w = Writer(data_dir, out_name, "metric", {"calibrated_from": pred_name, "calib": {k: body[k] for k in (
        "space", "mask", "config", "global", "provenance")}, "granularity": granularity})
    from orchardgen import dataset

    ds = dataset.open(data_dir)
    count = {"pixels": 0, "invalid": 0}
    for e in entries_for(data_dir):
        shot_of = {row["frame_id"]: f"{row['camera_set']}/{row['shot']}"
                   for row in ds.rows(e, columns=["frame_id", "camera_set", "shot"], decode=False)}

        def rows(e=e, shot_of=shot_of):
            for fid, p in ps.iter_task(e["task_id"]):
                ab = calib.line(granularity, shot_of.get(fid))
                d = cdata.calibrated_depth(p, *ab, space, ps.kind).astype(np.float32)
                count["pixels"] += d.size
                count["invalid"] += int(d.size - np.count_nonzero(np.isfinite(d)))
                yield fid, d

        if ps.frame_ids(e["task_id"]):
            w.write_task(e["task_id"], rows())
    n, bad = count["pixels"], count["invalid"]
    return w.finish(ps.manifest.get("missing", []), [], {"calibration": {
        "pixels": n, "invalid_pixels": bad, "invalid_fraction": bad / n if n else 0.0,
        "note": "pixels the calibration maps to no positive depth (or without a prediction) are stored as NaN;"
                " eval scores them at its floor and counts them"}})
