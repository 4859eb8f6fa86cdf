"""Box-anchor calibration (paper §2.4): a box of known size at a known place in front of the camera as a
metric reference, in four strategies, all fitted on train frames and scored in metres on validation
trunk pixels:

* ``fix_beta``: the line goes through the box's mean (x̄_B, ȳ_B); α is fitted on trunk pixels centred on
  it, β = ȳ_B − α·x̄_B;
* ``fix_alpha``: α = ȳ_B / x̄_B (mean box depth over mean box prediction), β = mean trunk residual ȳ_T − α·x̄_T;
* ``per_shot_alpha``: one α per shot and one β shared by all shots (joint least squares on trunk pixels);
* ``lambda_merge``: minimise Σ_trunk (αx+β−y)² + λ·Σ_box (αx+β−y)² for each λ.

``base`` is the trunk-only fit. The box's depth comes from the ground truth (``gt``: box-labelled pixels)
or, as a robot would have it, from its known geometry (``geometry``: the box's size and pose ray-cast
through the frame's own lens and pose, no ground truth needed: K for pinhole frames, the fisheye's rays
for fisheye frames, as planar z or range like the frame's depth).

Scoring is that of ``calibrate fit``: every scored pixel (mask ∩ GT > 0), invalid calibrated depths at the
floor and counted, RMSE per image then averaged (the headline, which also picks the best λ) and pooled.
"""

from __future__ import annotations

import math

import numpy as np

from orchardgen.calib import data as cdata
from orchardgen.calib.fit import AVERAGING, CUT_NOTE, FitSpec, fit_values
from orchardgen.dataset.select import rows_of, split_entries
from orchardgen.depth import by_part, join, provenance
from orchardgen.depth import pairs as dpairs
from orchardgen.depth.metrics import RMSE, check_floor
from orchardgen.lsq import Accumulator
from orchardgen.errors import InputError
from orchardgen.depth.predictions import PredictionSet
from orchardgen.parallel import Workers
from orchardgen.vocab import LABELS

PAPER_LAMBDAS = (0.0, 1e-5, 1e-4, 0.005, 0.05, 0.1, 0.25, 1.0, 2.0)


def box_depth_map(K, cam2world, box_to_world, size, height: int, width: int, lens=None,
                  depth_kind: str = "planar") -> np.ndarray:
    """Depth of the box's surface at every pixel centre (0 where the ray misses it), by ray–box intersection
    in the box's own frame. The rays are the frame's own lens: a :class:`orchardgen.fisheye.FisheyeLens`
    (``lens``), else the pinhole ``K``. ``depth_kind``: ``planar`` (z along the optical axis; 0 for fisheye
    rays that do not point forward) or ``range`` (distance along the ray)."""
    from orchardgen import fisheye

    if depth_kind not in dpairs.DEPTH_KINDS:
        raise ValueError(f"depth_kind must be planar or range, got {depth_kind!r}")
    if isinstance(lens, fisheye.FisheyeLens):
        if (lens.height, lens.width) != (height, width):
            raise InputError(f"fisheye lens {lens.width}x{lens.height} does not match the frame {width}x{height}")
        d_cam, seen = fisheye.pixel_rays(lens)  # unit rays
    else:
        K = np.asarray(K, float)
        v, u = np.mgrid[0:height, 0:width]
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)
        seen = np.ones((height, width), bool)
    box_from_cam = np.linalg.inv(np.asarray(box_to_world, float)) @ np.asarray(cam2world, float)
    R, t = box_from_cam[:3, :3], box_from_cam[:3, 3]
    d = d_cam @ R.T  # ray directions in the box frame; the camera centre is at t
    half = np.asarray(size, float) / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - t) / d
        t2 = (half - t) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmax > 0) & seen
    s = np.maximum(tmin, 0.0)  # the ray parameter at the entry point, in units of d_cam
    if depth_kind == "planar":
        z = d_cam[..., 2]
        out = np.where(hit & (z > 1e-6), s * z, 0.0)
    else:
        out = np.where(hit, s * np.linalg.norm(d_cam, axis=-1), 0.0)
    return out.astype(np.float32)


def _box_pixels(f: dpairs.FramePair, source: str):
    """(box mask, box depth) of a frame, or None when the frame has no box."""
    if f.box_to_world is None:
        return None
    if source == "gt":
        m = (f.labels == LABELS["box"]) & (f.gt > 0)
        return m, f.gt
    if not f.box_size:
        raise InputError(f"frame {f.frame_id}: no box size in its metadata, cannot use --box-depth geometry")
    depth = box_depth_map(f.K, f.cam2world, f.box_to_world, f.box_size, *f.gt.shape, lens=f.lens,
                          depth_kind=f.depth_kind)
    return depth > 0, depth


def _pass1(args):
    data_dir, pred_name, entry, spec, source, camera_sets = args
    ps = PredictionSet(data_dir, pred_name)
    trunk, box, shots = Accumulator(), Accumulator(), {}
    frames = box_frames = 0
    left = 0
    for f in dpairs.iter_pairs(data_dir, ps, [entry], with_geometry=True, depth_kind=spec.depth_kind,
                              stage="calibrate anchors"):
        if camera_sets and f.camera_set not in camera_sets:
            continue
        frames += 1
        x, y, std, lo = fit_values(f, spec, ps.kind)
        left += lo
        if x.size and std >= spec.pre.min_gt_std:
            a = Accumulator.of(x, y)
            trunk.merge(a)
            shots.setdefault(f.shot_key, Accumulator()).merge(a)
        bp = _box_pixels(f, source)
        if bp is not None:
            m = bp[0] & np.isfinite(f.pred)
            if m.any():
                x, y = cdata.to_space(f.pred[m], bp[1][m], spec.space, ps.kind)
                ok = np.isfinite(x) & np.isfinite(y)
                box.merge(Accumulator.of(x[ok], y[ok]))
                box_frames += 1
    return trunk, box, shots, frames, box_frames, left


def strategies(trunk: Accumulator, box: Accumulator, shots: dict, lambdas) -> dict:
    """α, β of every strategy ({'per_shot_alpha': {'alpha': {shot: α}, 'beta': β}} for the per-shot one)."""
    base = trunk.fit()
    out = {"base": (base.alpha, base.beta)}
    if box.w > 0:
        bx, by = box.mx, box.my
        sxx = trunk.cxx + trunk.w * (trunk.mx - bx) ** 2
        sxy = trunk.cxy + trunk.w * (trunk.mx - bx) * (trunk.my - by)
        a = sxy / sxx
        out["fix_beta"] = (a, by - a * bx)
        a = by / bx
        out["fix_alpha"] = (a, trunk.my - a * trunk.mx)
        for lam in lambdas:
            f = trunk.copy().merge(box.scaled(lam)).fit()
            out[f"lambda_{lam:g}"] = (f.alpha, f.beta)
    # Per-shot α, one β: normal equations in raw sums rebuilt from each shot's centred statistics.
    usable = {k: a for k, a in shots.items() if a.cxx > 0}
    if usable:
        Sxx = {k: a.cxx + a.w * a.mx ** 2 for k, a in usable.items()}
        Sx = {k: a.w * a.mx for k, a in usable.items()}
        Sxy = {k: a.cxy + a.w * a.mx * a.my for k, a in usable.items()}
        num = sum(a.w * a.my for a in usable.values()) - sum(Sx[k] * Sxy[k] / Sxx[k] for k in usable)
        den = sum(a.w for a in usable.values()) - sum(Sx[k] ** 2 / Sxx[k] for k in usable)
        beta = num / den if den > 0 else base.beta
        out["per_shot_alpha"] = {"alpha": {k: (Sxy[k] - beta * Sx[k]) / Sxx[k] for k in usable}, "beta": beta}
    return out


def _pass2(args):
    data_dir, pred_name, entry, spec, strat, camera_sets = args
    ps = PredictionSet(data_dir, pred_name)
    out = {k: RMSE(spec.floor) for k in strat}
    cuts = {k: by_part.CutErrors(spec.floor) for k in strat}
    fallback = 0
    for f in dpairs.iter_pairs(data_dir, ps, [entry], depth_kind=spec.depth_kind, stage="calibrate anchors",
                              with_parts=True):
        if camera_sets and f.camera_set not in camera_sets:
            continue
        cs = by_part.cut_samples(f)  # the visible spur cut points (None: no pruning ground truth)
        raw = None if cs is None else cs.values(f.pred)
        m = dpairs.scored_pixels(f, spec.mask)  # every one scored: invalid ones at the floor, counted
        scored = bool(m.any())
        if not scored and cs is None:
            continue
        p, g = f.pred[m], f.gt[m].astype(np.float64)
        for k, ab in strat.items():
            if k == "per_shot_alpha":
                a = ab["alpha"].get(f.shot_key)
                if a is None:
                    fallback += scored
                    a = strat["base"][0]
                ab = (a, ab["beta"])
            if scored:
                out[k].add(cdata.calibrated_depth(p, *ab, spec.space, ps.kind), g)
            cuts[k].add(cs, None if cs is None else cdata.calibrated_depth(raw, *ab, spec.space, ps.kind))
    return out, fallback, cuts


def anchor_sweep(data_dir, pred_name: str, spec: FitSpec, source: str = "gt", lambdas=PAPER_LAMBDAS,
                 camera_sets=None, jobs: int = 1, val_split: str = "val", split_draw: dict | None = None) -> dict:
    """``camera_sets``: names, with position ranges (``cam[0:4]``); ``split_draw``: the trees re-drawn at
    read time (:func:`orchardgen.dataset.select.split_entries`); ``jobs``: worker processes, one set for both
    passes."""
    with Workers(jobs) as pool:
        return _anchor_sweep(data_dir, pred_name, spec, source, lambdas, camera_sets, pool, val_split, split_draw)


def _anchor_sweep(data_dir, pred_name: str, spec: FitSpec, source: str, lambdas, camera_sets, pool: Workers,
                  val_split: str, split_draw: dict | None) -> dict:
    if source not in ("gt", "geometry"):
        raise InputError(f"--box-depth: must be gt or geometry, got {source!r}")
    check_floor(spec.floor)
    from orchardgen.dataset.select import parse_camera_sets

    selectors = parse_camera_sets(sorted(camera_sets) if camera_sets else None, "--camera-set")
    by_split, draw = split_entries(data_dir, (spec.train_split, val_split), split_draw,
                                   camera_set=None if selectors is None else [str(c) for c in selectors])
    train, val = by_split[spec.train_split], by_split[val_split]
    camera_sets = None if selectors is None else {c.name for c in selectors}  # frames: their entries' rows
    if not train or not val:
        raise InputError(f"{data_dir}: the anchor sweep needs train and validation shards"
                         + (f" in camera sets {', '.join(camera_sets)}" if camera_sets else ""))
    ps = PredictionSet(data_dir, pred_name)
    depth = dpairs.check_depth_kinds(data_dir, ps, train + val, spec.depth_kind, "calibrate anchors")
    cov = join.coverage(ps, train + val)
    cov.warn()
    p1 = pool.map(_pass1, [(str(data_dir), pred_name, e, spec, source, camera_sets) for e in train], rows_of(train))
    trunk = Accumulator.sum(p[0] for p in p1)
    box = Accumulator.sum(p[1] for p in p1)
    shots = {}
    for p in p1:
        for k, a in p[2].items():
            shots.setdefault(k, Accumulator()).merge(a)
    if trunk.w == 0:
        raise InputError(f"--pred {pred_name}: no train trunk pixels to fit")
    if not trunk.cxx > 0:
        raise InputError(f"--pred {pred_name}: the predictions have one value on every train trunk pixel:"
                         " α and β are undetermined")
    if box.w == 0:
        raise InputError(f"--pred {pred_name}: no train frame shows the box (use camera sets with box = true)")
    strat = strategies(trunk, box, shots, lambdas)
    p2 = pool.map(_pass2, [(str(data_dir), pred_name, e, spec, strat, camera_sets) for e in val], rows_of(val))
    res = {k: RMSE(spec.floor) for k in strat}
    cuts = {k: by_part.CutErrors(spec.floor) for k in strat}
    fallback = 0
    for part, fb, cut in p2:
        fallback += fb
        for k, v in part.items():
            res[k].merge(v)
            cuts[k].merge(cut[k])
    lam = {k: res[k].per_image for k in strat if k.startswith("lambda_") and res[k].n}
    best_lam = min(lam, key=lambda k: lam[k]) if lam else None
    rows = {}
    for k, v in strat.items():
        rep = res[k].report("val")
        del rep["val_frames"]
        rows[k] = {**rep, **({"alpha": v[0], "beta": v[1]} if isinstance(v, tuple) else
                             {"beta": v["beta"], "alpha_per_shot": v["alpha"]}),
                   "val_cut_point_depth_error": cuts[k].report()}
    return {
        "pred": pred_name, "space": spec.space, "mask": spec.mask, "config": spec.pre.to_dict(),
        "depth_kind": depth["depth_kind"], "floor_m": spec.floor, "averaging": AVERAGING,
        "selected_by": "val_rmse_per_image",
        "box_depth": source, "lambdas": list(lambdas), **cov.to_dict(), "strategies": rows,
        "best_lambda": None if best_lam is None else float(best_lam.split("_", 1)[1]),
        "train": {"frames": sum(p[3] for p in p1), "box_frames": sum(p[4] for p in p1), "box_pixels": box.w,
                  "trunk_pixels": trunk.w, "trunk_pixels_left_out": sum(p[5] for p in p1)},
        "val_frames": max((r.images for r in res.values()), default=0),
        "per_shot_fallbacks": fallback,
        "cut_points": {"frames": cuts["base"].frames, "frames_without_parts": cuts["base"].frames_without_parts,
                       "note": "val_cut_point_depth_error of each strategy: " + CUT_NOTE},
        "split_draw": draw,
        "provenance": provenance.record(data_dir, ps, mask=spec.mask, space=spec.space, config=spec.pre.to_dict(),
                                        depth_kind=depth["depth_kind"], floor_m=spec.floor, box_depth=source),
    }


def _cut_line(doc: dict, names, best) -> str:
    """The table's line of the cut-point depth error (RMSE at the cut pixels) per strategy."""
    s = doc["strategies"]

    def c(k):
        d = s.get(k, {}).get("val_cut_point_depth_error") if k else None
        return "n/a" if d is None or d["rmse"] is None else f"{d['rmse']:.4f}"

    n = next((d["count"] for k in names if (d := s.get(k, {}).get("val_cut_point_depth_error"))), None)
    if n is None:
        return "cut-point depth error: n/a (no pruning ground truth: shards before orchardgen.shard/3)"
    return (f"cut-point depth error (RMSE m at {n} visible spur cut points): "
            + ", ".join(f"{k} {c(k)}" for k in names) + f", λ-merge {c(best)}")


def table3(doc: dict) -> str:
    s = doc["strategies"]

    def f(k, key="val_rmse_per_image"):
        v = s.get(k, {}).get(key)
        return "n/a" if v is None or math.isnan(v) else f"{v:.4f}"

    best = f"lambda_{doc['best_lambda']:g}" if doc["best_lambda"] is not None else None
    names = ("base", "fix_beta", "fix_alpha", "per_shot_alpha")
    lines = [f"{'model':20s} {'':10s} {'base':>8s} {'fix β':>8s} {'fix α':>8s} {'shot α':>8s} {'λ-merge':>8s}"]
    for label, key in (("per image", "val_rmse_per_image"), ("pooled", "val_rmse_pooled")):
        lines.append(f"{doc['pred']:20s} {label:10s} " + " ".join(f"{f(k, key):>8s}" for k in names)
                     + f" {f(best, key) if best else 'n/a':>8s}")
    worst = max(s, key=lambda k: s[k]["val_invalid_pixels"])
    lines += [f"RMSE in metres on validation {doc['mask']} pixels, per image then averaged (the headline, which"
              f" picks λ) and pixel-pooled; box depth from {doc['box_depth']}; best λ = {doc['best_lambda']}",
              f"invalid pixels scored at the {1000 * doc['floor_m']:g} mm floor: at most"
              f" {s[worst]['val_invalid_pixels']} of {s[worst]['val_pixels']}"
              f" ({100 * s[worst]['val_invalid_fraction']:.3g} %, {worst})",
              "λ sweep (per image): " + ", ".join(f"{k.split('_', 1)[1]}: {f(k)}" for k in s if k.startswith("lambda_")),
              _cut_line(doc, names, best)]
    return "\n".join(lines) + "\n"
