"""``calibrate sweep``: the paper's preprocessing grid (winsorisation × erosion × minimum GT std × fit
space) at the cost of about one fit, not one fit per configuration.

Every frame is read and decoded once. Train frames: for each erosion radius the valid pixels are found
once, the winsorisation percentiles are computed in one call, and the statistics of every (erosion,
winsorisation, space) combination are kept *per frame* (a few hundred floats), with the frame's GT std
per erosion; the min-GT-std filter and the fits are then applied to those per-frame statistics with the
exact two-level merge. Validation frames: every distinct fitted line is scored in metres on every scored
pixel (mask ∩ GT > 0), exactly from moments where that is exact, otherwise in one vectorised evaluation
per frame. A calibrated depth ≤ 0 or non-finite (and a non-finite prediction) is scored at the floor and
counted, for every configuration alike, and configurations are ranked by their validation RMSE per image
(then averaged) with those pixels included: none wins by dropping pixels. Each row also gives the
pixel-pooled RMSE.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

from orchardgen.calib import data as cdata
from orchardgen.calib.fit import AVERAGING
from orchardgen.dataset.select import rows_of, split_entries
from orchardgen.depth import join, provenance
from orchardgen.depth import pairs as dpairs
from orchardgen.depth.metrics import FLOOR_M, RMSE, check_floor
from orchardgen.lsq import dot
from orchardgen.errors import InputError
from orchardgen.depth.predictions import PredictionSet
from orchardgen.parallel import Workers

PAPER_WINSOR = ((0, 100), (1, 99), (2, 98), (3, 97), (5, 95), (10, 90))
PAPER_EROSION = (0, 1, 2, 3, 5, 10)
PAPER_MIN_STD = (0.0, 0.02, 0.05, 0.10, 0.25)
#: The key configurations are ranked by (smallest first).
SELECT = "val_rmse_per_image"
#: Values (lines × pixels) of one block of the validation pass's pixel-by-pixel scoring: 2 MB of float64.
CHUNK_VALUES = 1 << 18
#: Above this, 1/v is finite (and positive) in float64.
TINY = 1e-300


@dataclass(frozen=True)
class Grid:
    winsor: tuple = PAPER_WINSOR
    erosion: tuple = PAPER_EROSION
    min_gt_std: tuple = PAPER_MIN_STD
    spaces: tuple = cdata.SPACES

    @property
    def size(self) -> int:
        return len(self.winsor) * len(self.erosion) * len(self.min_gt_std) * len(self.spaces)


def _stats(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[w, mx, my, cxx, cyy, cxy] rows for a (k, n) stack of x against y (n,) or (k, n) (two passes: the
    means, then the centred sums)."""
    n = x.shape[-1]
    mx = x.mean(axis=-1)
    my = y.mean(axis=-1)
    dx = x - mx[..., None]
    dy = y - my[..., None]
    return np.stack([np.full(mx.shape, float(n)), mx, np.broadcast_to(my, mx.shape),
                     np.einsum("...i,...i->...", dx, dx), np.broadcast_to(np.einsum("...i,...i->...", dy, dy), mx.shape),
                     np.einsum("...i,...i->...", dx, np.broadcast_to(dy, dx.shape))], axis=-1)


def _tails(x: np.ndarray, bounds: np.ndarray) -> np.ndarray | None:
    """The pixels some row ``(lo, hi)`` of ``bounds`` may clip: those outside [largest lo, smallest hi] (the
    others are clipped by no row); None when that middle is empty."""
    lo_max, hi_min = bounds[:, 0].max(), bounds[:, 1].min()
    return np.flatnonzero((x < lo_max) | (x > hi_min)) if lo_max <= hi_min else None


def _clipped_stats(x: np.ndarray, y: np.ndarray, bounds: np.ndarray, tail: np.ndarray | None) -> np.ndarray:
    """:func:`_stats` of ``np.clip(x, lo, hi)`` for each row ``(lo, hi)`` of ``bounds`` against y (x, y
    finite). ``tail`` (:func:`_tails`, or the same pixels found in another monotone space of x): every pixel
    outside it is clipped by no row, so its sums are the whole frame's less the tail's, and each row clips
    only the tail (a fifth of the pixels for the paper's winsorisations); None: every pixel is clipped.
    Values are shifted by their means first, so that the raw sums below keep their digits (nothing
    cancels)."""
    n = x.size
    cx, cy = x.mean(), y.mean()
    xs, ys = x - cx, y - cy
    s1, sxx, sxy = float(xs.sum()), dot(xs, xs), dot(xs, ys)
    sy, syy = float(ys.sum()), dot(ys, ys)
    if tail is not None:
        xt, yt = xs[tail], ys[tail]
        s1, sxx, sxy = s1 - float(xt.sum()), sxx - dot(xt, xt), sxy - dot(xt, yt)
    else:
        xt, yt = xs, ys
        s1 = sxx = sxy = 0.0
    # Every row at once; clip(x - c, lo - c, hi - c) == clip(x, lo, hi) - c: subtracting c keeps the order of
    # every pair.
    X = np.clip(xt[None, :], (bounds[:, :1] - cx), (bounds[:, 1:] - cx))
    s1 = s1 + X.sum(axis=1)
    sxx = sxx + np.einsum("ij,ij->i", X, X)
    sxy = sxy + np.einsum("ij,j->i", X, yt)
    out = np.empty((len(bounds), 6))
    out[:, 0] = n
    out[:, 1] = cx + s1 / n
    out[:, 2] = cy + sy / n
    out[:, 3] = np.maximum(sxx - s1 * s1 / n, 0.0)
    out[:, 4] = max(syy - sy * sy / n, 0.0)
    out[:, 5] = sxy - s1 * sy / n
    return out


def _monotone(p: np.ndarray, space: str, kind: str) -> bool:
    """Whether the fit space's x is a monotone function of the prediction over ``p`` (the identity, or a
    reciprocal of values of one sign), so that clipping commutes with it."""
    if (space == "depth") == (kind != "disparity"):
        return True
    return bool(p.min() > 0 or p.max() < 0)


def frame_grid_stats(f: dpairs.FramePair, mask: str, kind: str, grid: Grid):
    """(stats[E, W, S, 6], gt_std[E], left_out[E, S]) for one frame; rows of zeros where a combination has no
    pixel; ``left_out``: pixels of the fit region whose prediction (in the fit space, after any winsorisation)
    is not finite.

    Every eroded mask lies inside the mask: the pixels of each erosion are picked from the list of the mask's
    pixels with GT > 0 (row-major, as boolean indexing of the frame picks them), all erosions from one
    bit-packed pass (:func:`orchardgen.calib.data.eroded_at`). In a fit space whose x is monotone in the
    prediction, the winsorisation clips x at the percentiles' own x (clipping commutes with a monotone map,
    bit for bit), so each space is converted once per erosion, not once per winsorisation."""
    E, Wn, S = len(grid.erosion), len(grid.winsor), len(grid.spaces)
    out = np.zeros((E, Wn, S, 6))
    std = np.zeros(E)
    left = np.zeros((E, S), dtype=np.int64)
    qs = sorted({q for pair in grid.winsor for q in pair})
    pos = {q: i for i, q in enumerate(qs)}
    labels_mask = np.ascontiguousarray(dpairs.label_mask(f.labels, mask))
    idx, gt0 = dpairs.scored_index(f, mask)  # the pixels of labels_mask & (gt > 0), row-major
    pred0 = f.pred.reshape(-1)[idx]
    fin0 = np.isfinite(pred0)
    keeps = cdata.eroded_at(labels_mask, grid.erosion, idx)
    for ei, keep in enumerate(keeps):
        if keep is None:
            n_region = idx.size
            m = fin0
        else:
            n_region = int(np.count_nonzero(keep))
            m = keep & fin0
        left[ei] = n_region - int(np.count_nonzero(m))
        if not m.any():
            continue
        p32 = pred0[m]
        p = p32.astype(np.float64)
        g = gt0[m].astype(np.float64)
        std[ei] = g.std()
        pct = cdata.percentiles(p32, qs)
        # The pixels some winsorisation clips, found once in the prediction's own values: the same pixels
        # may be clipped in every space monotone in it (the others lie between every row's bounds there too).
        tail = _tails(p, np.stack([[pct[pos[a]], pct[pos[b]]] for a, b in grid.winsor]))
        for si, space in enumerate(grid.spaces):
            x, y = cdata.to_space(p, g, space, kind)
            if _monotone(p, space, kind) and np.isfinite(x).all() and np.isfinite(y).all():
                tx, _ = cdata.to_space(pct, pct, space, kind)
                lo = np.array([tx[pos[a]] for a, _ in grid.winsor])
                hi = np.array([tx[pos[b]] for _, b in grid.winsor])
                left[ei, si] = n_region - y.size
                out[ei, :, si] = _clipped_stats(x, y, np.stack([np.minimum(lo, hi), np.maximum(lo, hi)], axis=1),
                                                tail)
                continue
            # The general case (a prediction of either sign under a reciprocal, or a value that is not finite
            # in this space): clip, convert each row, and leave out a pixel not finite in any row.
            P = np.empty((Wn, p.size))
            for wi, (a, b) in enumerate(grid.winsor):
                np.clip(p, pct[pos[a]], pct[pos[b]], out=P[wi])
            x, y = cdata.to_space(P, g, space, kind)
            ok = np.isfinite(x).all(axis=0) & np.isfinite(y)
            x, y = x[:, ok], y[ok]
            left[ei, si] = n_region - y.size
            if y.size:
                out[ei, :, si] = _stats(x, y)
    return out, std, left


def combine(stats: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Exact merge of per-frame statistics (F, ..., 6) over the frames selected by ``keep`` (F, ...)."""
    w = np.where(keep, stats[..., 0], 0.0)
    W = w.sum(axis=0)
    safe = np.where(W > 0, W, 1.0)
    mx = (w * stats[..., 1]).sum(axis=0) / safe
    my = (w * stats[..., 2]).sum(axis=0) / safe
    dx = stats[..., 1] - mx
    dy = stats[..., 2] - my
    k = keep.astype(float)
    cxx = (k * stats[..., 3] + w * dx * dx).sum(axis=0)
    cyy = (k * stats[..., 4] + w * dy * dy).sum(axis=0)
    cxy = (k * stats[..., 5] + w * dx * dy).sum(axis=0)
    return np.stack([W, mx, my, cxx, cyy, cxy], axis=-1)


def _train_pass(args):
    data_dir, pred_name, entry, mask, grid, depth_kind = args
    ps = PredictionSet(data_dir, pred_name)
    stats, stds, lefts = [], [], []
    for f in dpairs.iter_pairs(data_dir, ps, [entry], depth_kind=depth_kind, stage="calibrate sweep"):
        s, sd, lo = frame_grid_stats(f, mask, ps.kind, grid)
        stats.append(s)
        stds.append(sd)
        lefts.append(lo)
    return stats, stds, lefts


def _val_pass(args):
    """Score every (α, β, space) in metres on one shard's validation frames, on every scored pixel.

    Per frame and line: the squared-error sum over the frame's scored pixels, a calibrated depth ≤ 0 or
    non-finite at the floor (and counted); the per-line sums of each frame go into an :class:`RMSE`
    (:meth:`RMSE.add_sums`: pooled and per image). A pixel whose prediction is not finite in a space is
    invalid for every line of that space: its floor error is added once. Depth-space lines whose calibrated
    depth is positive over the frame's whole (finite) prediction range are scored exactly from the frame's
    moments (Σ(αx+β−g)² needs no pixels); the rest, and every inverse-space line, pixel by pixel, all lines
    of a frame in one vectorised evaluation."""
    from orchardgen.lsq import Accumulator

    data_dir, pred_name, entry, mask, alphas, betas, spaces, uncal, depth_kind, floor = args
    ps = PredictionSet(data_dir, pred_name)
    C = len(alphas)
    scores = [RMSE(floor) for _ in range(C)]
    unc = RMSE(floor)
    frames = 0
    by_space = {sp: np.flatnonzero(spaces == sp) for sp in cdata.SPACES}
    for f in dpairs.iter_pairs(data_dir, ps, [entry], depth_kind=depth_kind, stage="calibrate sweep"):
        m = dpairs.scored_pixels(f, mask)
        if not m.any():
            continue
        frames += 1
        p, g_all = f.pred[m], f.gt[m].astype(np.float64)
        n_f = g_all.size
        sse = np.zeros(C)
        invalid = np.zeros(C, dtype=np.int64)
        for space, idx in by_space.items():
            if idx.size == 0:
                continue
            x, _ = cdata.to_space(p, g_all, space, ps.kind)
            fin = np.isfinite(x)
            if not fin.all():  # invalid for every line of this space: at the floor
                miss = g_all[~fin] - floor
                sse[idx] += dot(miss, miss)
                invalid[idx] += int(miss.size)
                x, g = x[fin], g_all[fin]
            else:
                g = g_all
            if g.size == 0:
                continue
            # αx + β at the ends of the frame's x range: where it is positive (above the reciprocal's overflow)
            # and finite at both, it is so at every pixel (rounding is monotone), and the line's depths need no
            # check.
            a, b = alphas[idx], betas[idx]
            ends = np.stack([a * x.min() + b, a * x.max() + b])
            low = np.where(np.isfinite(ends).all(axis=0), ends.min(axis=0), -np.inf)
            if space == "depth":
                exact = low > 0
                if exact.any():
                    acc = Accumulator.of(x, g)
                    r = acc.my - a * acc.mx - b
                    e2 = np.maximum(acc.cyy - 2 * a * acc.cxy + a * a * acc.cxx + acc.w * r * r, 0.0)
                    sse[idx[exact]] += e2[exact]
                idx, low = idx[~exact], low[~exact]
            safe = low > TINY
            # A few lines at a time, so that each (lines, pixels) block stays in the cache across the passes
            # below (each line's sums are the same whatever the block).
            rows = max(1, min(48, CHUNK_VALUES // max(1, g.size)))
            for group, checked in ((idx[safe], False), (idx[~safe], True)):
                for chunk in (group[i:i + rows] for i in range(0, group.size, rows)):
                    v = alphas[chunk, None] * x[None, :]
                    v += betas[chunk, None]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        d = v if space == "depth" else np.reciprocal(v, out=v)
                    if checked:
                        ok = np.isfinite(d) & (d > 0)
                        n_ok = ok.sum(axis=1)
                        if n_ok.sum() < ok.size:
                            d[~ok] = floor
                        invalid[chunk] += g.size - n_ok
                    d -= g[None, :]
                    sse[chunk] += np.einsum("ij,ij->i", d, d)
        for c in range(C):
            scores[c].add_sums(float(sse[c]), n_f, int(invalid[c]))
        if uncal:
            unc.add(p, g_all)
    return scores, unc, frames


def sweep(data_dir, pred_name: str, mask: str = "trunk", grid: Grid = Grid(), jobs: int = 1,
          train_split: str = "train", val_split: str = "val", floor: float = FLOOR_M,
          depth_kind: str | None = None, split_draw: dict | None = None) -> dict:
    """``split_draw``: the trees re-drawn at read time (:func:`orchardgen.dataset.select.split_entries`);
    ``jobs``: worker processes, one set for the train and validation passes."""
    with Workers(jobs) as pool:
        return _sweep(data_dir, pred_name, mask, grid, pool, train_split, val_split, floor, depth_kind, split_draw)


def _sweep(data_dir, pred_name: str, mask: str, grid: Grid, pool: Workers, train_split: str, val_split: str,
           floor: float, depth_kind: str | None, split_draw: dict | None) -> dict:
    ps = PredictionSet(data_dir, pred_name)
    check_floor(floor)
    by_split, draw = split_entries(data_dir, (train_split, val_split), split_draw)
    train, val = by_split[train_split], by_split[val_split]
    if not train or not val:
        raise InputError(f"{data_dir}: the sweep needs shards in both the {train_split!r} and {val_split!r} splits")
    depth = dpairs.check_depth_kinds(data_dir, ps, train + val, depth_kind, "calibrate sweep")
    cov = join.coverage(ps, train + val)
    cov.warn()
    parts = pool.map(_train_pass, [(str(data_dir), pred_name, e, mask, grid, depth_kind) for e in train],
                     rows_of(train))
    stats = np.array([s for p in parts for s in p[0]])  # (F, E, W, S, 6)
    stds = np.array([s for p in parts for s in p[1]])  # (F, E)
    lefts = np.array([s for p in parts for s in p[2]])  # (F, E, S)
    if stats.size == 0:
        raise InputError(f"--pred {pred_name}: no train frame has a prediction")
    rows = []
    E, Wn, S = len(grid.erosion), len(grid.winsor), len(grid.spaces)
    for t in grid.min_gt_std:
        keep = np.broadcast_to((stds >= t)[:, :, None, None], stats.shape[:-1]) & (stats[..., 0] > 0)
        tot = combine(stats, keep)  # (E, W, S, 6)
        frames_kept = (stds >= t).sum(axis=0)
        left_kept = np.where((stds >= t)[:, :, None], lefts, 0).sum(axis=0)  # (E, S)
        for ei in range(E):
            for wi in range(Wn):
                for si in range(S):
                    w_, mx, my, cxx, cyy, cxy = tot[ei, wi, si]
                    ok = w_ > 0 and cxx > 0
                    a = cxy / cxx if ok else math.nan
                    rows.append({"winsor_lo": grid.winsor[wi][0], "winsor_hi": grid.winsor[wi][1],
                                 "erosion": grid.erosion[ei], "min_gt_std": t, "space": grid.spaces[si],
                                 "alpha": a, "beta": my - a * mx if ok else math.nan, "fit_pixels": int(w_),
                                 "fit_pixels_left_out": int(left_kept[ei, si]),
                                 "fit_frames": int(frames_kept[ei])})
    # Configurations that end in the same line (common: a GT-std threshold that leaves out no frame) are
    # scored once.
    lines = {}
    for r in rows:
        if math.isfinite(r["alpha"]):
            lines.setdefault((r["alpha"], r["beta"], r["space"]), len(lines))
    keys = list(lines)
    alphas = np.array([k[0] for k in keys], dtype=np.float64)
    betas = np.array([k[1] for k in keys], dtype=np.float64)
    spaces = np.array([k[2] for k in keys], dtype=object)
    vparts = pool.map(_val_pass, [(str(data_dir), pred_name, e, mask, alphas, betas, spaces, ps.kind == "metric",
                                   depth_kind, floor) for e in val], rows_of(val))
    scores = [RMSE(floor) for _ in keys]
    unc = RMSE(floor)
    for part in vparts:
        for acc, one in zip(scores, part[0]):
            acc.merge(one)
        unc.merge(part[1])
    for r in rows:
        i = lines.get((r["alpha"], r["beta"], r["space"]))
        rep = scores[i].report("val") if i is not None else RMSE.empty_report("val")
        if i is None or not scores[i].n:
            rep["val_rmse_per_image"] = rep["val_rmse_pooled"] = math.nan
        del rep["val_frames"]
        r.update(rep)
    scored = [r for r in rows if math.isfinite(r[SELECT])]
    if not scored:
        raise InputError(f"--pred {pred_name}: no configuration could be fitted and scored")
    best = min(scored, key=lambda r: r[SELECT])
    base = next((r for r in rows if (r["winsor_lo"], r["winsor_hi"]) == (0, 100) and r["erosion"] == 0
                 and r["min_gt_std"] == 0 and r["space"] == "depth"), None)

    def pick(r, key):
        return r[key] if r is not None else None

    summary = {
        "pred": pred_name, "kind": ps.kind, "mask": mask, "configurations": len(rows),
        "depth_kind": depth["depth_kind"], "floor_m": floor, "selected_by": SELECT, "averaging": AVERAGING,
        **cov.to_dict(),
        "train_frames": int(stats.shape[0]), "val_frames": int(sum(p[2] for p in vparts)),
        "uncalibrated_val_rmse_per_image": unc.per_image if unc.n else None,
        "uncalibrated_val_rmse_pooled": unc.pooled if unc.n else None,
        "uncalibrated_val_invalid_pixels": unc.invalid, "uncalibrated_val_invalid_fraction": unc.invalid_fraction,
        "calibrated_val_rmse_per_image": pick(base, "val_rmse_per_image"),
        "calibrated_val_rmse_pooled": pick(base, "val_rmse_pooled"),
        "best_preprocessing_val_rmse_per_image": best["val_rmse_per_image"],
        "best_preprocessing_val_rmse_pooled": best["val_rmse_pooled"],
        "best": best,
        "split_draw": draw,
        "provenance": provenance.record(data_dir, ps, mask=mask, depth_kind=depth["depth_kind"], floor_m=floor,
                                        selected_by=SELECT),
    }
    return {"rows": rows, "summary": summary}


CSV_FIELDS = ("winsor_lo", "winsor_hi", "erosion", "min_gt_std", "space", "alpha", "beta", "fit_pixels",
              "fit_pixels_left_out", "fit_frames", "val_rmse_per_image", "val_rmse_pooled", "val_pixels",
              "val_invalid_pixels", "val_invalid_fraction")


def to_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r[k] for k in CSV_FIELDS})
    return buf.getvalue()


def table2(summary: dict) -> str:
    """A summary in the shape of the paper's Table 2: validation RMSE per image then averaged (pixel-pooled in
    brackets), invalid pixels scored at the floor."""
    def f(v):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"

    def both(key):
        return f"{f(summary[key + '_per_image'])} ({f(summary[key + '_pooled'])})"

    b = summary["best"]
    return (f"{'model':24s} {'uncal. RMSE (m)':>18s} {'calib. RMSE (m)':>18s} {'best preproc. (m)':>18s}\n"
            f"{summary['pred']:24s} {both('uncalibrated_val_rmse'):>18s} {both('calibrated_val_rmse'):>18s}"
            f" {both('best_preprocessing_val_rmse'):>18s}\n"
            f"RMSE per image, then averaged (pixel-pooled in brackets); ranked by {summary['selected_by']}\n"
            f"best: winsor ({b['winsor_lo']:g}, {b['winsor_hi']:g}), erosion {b['erosion']} px, min GT std"
            f" {b['min_gt_std']:g} m, {b['space']} space: alpha {b['alpha']:.6g}, beta {b['beta']:.6g}"
            f" ({summary['mask']} mask, {summary['train_frames']} train / {summary['val_frames']} val frames,"
            f" {summary['configurations']} configurations); invalid: {b['val_invalid_pixels']} of"
            f" {b['val_pixels']} validation pixels ({100 * b['val_invalid_fraction']:.3g} %) scored at the"
            f" {1000 * summary['floor_m']:g} mm floor\n")
