"""``orchardgen refine sweep``: the ablation grid (model × inputs × pairs × fusion) over seeds, each run
trained, used to predict the validation split (a prediction set for ``predictions eval``) and scored on the target mask
at ``base.score_at`` (working size by default, as the seed did) — a table like the paper's Table 15:
validation RMSE per view then averaged (the headline) and pixel-pooled, mean ± std over seeds. Every run
starts from ``base`` (arch, lr, epochs, patience, size, dino, calib: its ``config.json``); a grid with a
DINOv2 refiner on the tiny random encoder says **NOT PRETRAINED** above its table (and in its rows,
``pretrained``).

A killed sweep continues with ``resume=True``: every run with a ``latest/`` resumes from it (a finished run
has nothing left to train and only predicts again), the rest start afresh; ``overwrite=True`` replaces the
runs instead. A run stopped by SIGTERM stops the sweep (:class:`StoppedBySignal`)."""

from __future__ import annotations

import csv
import io
import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from orchardgen import atomic, ids
from orchardgen.refine.config import RefineConfig
from orchardgen.refine.train import clear_run, holds_run, predict, train

NOT_PRETRAINED = "**NOT PRETRAINED**"  # as the study's tables say it


class StoppedBySignal(Exception):
    """A run of the sweep stopped on SIGTERM after saving its ``latest/``: rerun the sweep with resume."""

    def __init__(self, run: Path):
        super().__init__(f"SIGTERM: {run} saved; continue the sweep with --resume")
        self.run = run


def _resumable(run: Path) -> bool:
    return any((run / d / "train_state.json").is_file() for d in ("latest", ".old-latest"))


def _stats(values: list[float]) -> tuple[float, float]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if len(v) < len(values) or not v:
        return float("nan"), float("nan")
    return float(np.mean(v)), float(np.std(v))


def sweep(data_dir, out_dir, base: RefineConfig, models=None, inputs=None, pairs=None, fusions=None,
          seeds=None, *, resume: bool = False, overwrite: bool = False, split_draw: dict | None = None,
          device: str = "cpu") -> list[dict]:
    """Train every (model, inputs, pairs, fusion) × seed from ``base`` (an axis left None: ``base``'s value),
    predict the validation split and score it on ``base.target``'s mask at ``base.score_at``. ``split_draw``:
    the trees re-drawn at read time for every run (``split_seed``, ...; recorded in each row, ``split_draw``);
    ``device``: where every run trains and predicts."""
    models, inputs = models or (base.model,), inputs or (base.inputs,)
    pairs, fusions, seeds = pairs or (base.pairs,), fusions or (base.fusion,), seeds or (base.seed,)
    pred, mask, score_at = base.pred, base.target, base.score_at
    out = Path(out_dir)
    rows = []
    for model, inp, n, fusion in itertools.product(models, inputs, pairs, fusions):
        tag = f"{model}_{inp}_p{n}_{'fusion' if fusion else 'nofusion'}"
        per_view, pooled, invalid = [], [], []
        for seed in seeds:
            run = ids.join(out / "runs", "run", f"{tag}_s{seed}", where="run name")
            cfg = replace(base, model=model, inputs=inp, pairs=n, fusion=fusion, seed=seed)
            if overwrite or (resume and holds_run(run) and not _resumable(run)):
                clear_run(run)  # (resume: killed before its first checkpoint, nothing to continue)
            s = train(data_dir, cfg, run, resume=resume and _resumable(run),  # a finished run: nothing to do
                      split_draw=split_draw, device=device)
            if s["stopped"] == "sigterm":
                raise StoppedBySignal(run)
            doc = predict(run, data_dir, f"{pred}.refine.{tag}.s{seed}", cfg.val_split, score_at, split_draw,
                          device)
            score = doc["refine_score"][cfg.val_split]
            per_view.append(score["rmse_per_view"])
            pooled.append(score["rmse_pooled"])
            invalid.append(score["invalid_fraction"])
        (pv_mean, pv_std), (po_mean, po_std) = _stats(per_view), _stats(pooled)
        dino = base.dino if model == "dino" and inp != "depth" else None  # the RGB encoder, if the run has one
        rows.append({"model": model, "arch": base.arch, "dino": dino, "pretrained": dino != "tiny",
                     "inputs": inp, "pairs": n, "fusion": fusion, "seeds": len(seeds),
                     "mask": mask, "score_at": score_at,
                     "val_rmse_per_view_mean": pv_mean, "val_rmse_per_view_std": pv_std,
                     "val_rmse_pooled_mean": po_mean, "val_rmse_pooled_std": po_std,
                     "invalid_fraction_max": max(invalid), "val_rmse_per_view": per_view, "val_rmse_pooled": pooled,
                     "split_draw": s.get("split_draw")})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["model", "arch", "dino", "pretrained", "inputs", "pairs", "fusion", "seeds", "mask", "score_at",
                                        "val_rmse_per_view_mean", "val_rmse_per_view_std", "val_rmse_pooled_mean",
                                        "val_rmse_pooled_std", "invalid_fraction_max"],
                       lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    atomic.write_text(out / "sweep.csv", buf.getvalue())
    atomic.write_json(out / "sweep.json", rows)
    at = "working size" if score_at == "working" else "full resolution"
    lines = []
    tiny = [r for r in rows if not r["pretrained"]]
    if tiny:
        lines += [f"DINOv2: tiny (a small random encoder) — {NOT_PRETRAINED}: the dino rows test the pipeline, not"
                  " the method", ""]
    elif any(r["dino"] for r in rows):
        lines += [f"DINOv2: {next(r['dino'] for r in rows if r['dino'])}", ""]
    lines += [f"| model | inputs | pairs | fusion | val RMSE {mask} (m), per view, mean ± std over {len(seeds)} seeds"
              f" ({at}) | pooled, mean ± std | invalid (max) |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']}{'' if r['pretrained'] else ' (NOT PRETRAINED)'} | {r['inputs']} | {r['pairs']} | {'on' if r['fusion'] else 'off'} |"
                     f" {r['val_rmse_per_view_mean']:.4f} ± {r['val_rmse_per_view_std']:.4f} |"
                     f" {r['val_rmse_pooled_mean']:.4f} ± {r['val_rmse_pooled_std']:.4f} |"
                     f" {r['invalid_fraction_max']:.2%} |")
    atomic.write_text(out / "table.md", "\n".join(lines) + "\n")
    return rows
