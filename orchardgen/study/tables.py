"""The study's tables (Markdown, CSV, JSON: mean ± std over seeds) and its one-page report.

Every number comes from a per-run JSON the steps wrote (``best.json`` of a calibration sweep, the anchor
JSON, a training run's or refiner's ``summary.json``, ``eval`` JSONs); each table's JSON names those files
(``sources``). std is the sample standard deviation (n − 1) over seeds; one run gives "—".
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
from pathlib import Path

from orchardgen import atomic

NOT_PRETRAINED = "**NOT PRETRAINED**"

#: The paper's tables (004: TRUNK in 2–8, SPUR in 9–15; every study table has a dataset column, so one
#: study table is the analogue of a TRUNK and a SPUR table) and the study table that is their analogue.
PAPER_TABLES = {
    "1": ("stages", "main results: the best of each stage, per dataset"),
    "2": ("calibration", "TRUNK: RMSE by model and stage (uncalibrated, calibrated, best preprocessing)"),
    "3": ("anchors", "TRUNK: box-anchor strategies (base, fix β, fix α, λ-merge)"),
    "4": ("compositions", "TRUNK: view diversity (half-and-half, box-only, cam-only compositions)"),
    "5": ("compositions", "TRUNK: data composition ablation of fine-tuning"),
    "6": ("box_modes", "TRUNK: box-anchor loss modes A–D of fine-tuning"),
    "7": ("refiner_inputs", "TRUNK: refiner encoder, inputs and depth source"),
    "8": ("calib_fusion", "TRUNK: refiner calibration (raw, α β, fine-tuned) × fusion, with best epoch"),
    "9": ("calibration", "SPUR: RMSE by model and stage"),
    "10": ("anchors", "SPUR: box-anchor strategies"),
    "11": ("compositions", "SPUR: view diversity"),
    "12": ("box_modes", "SPUR: box-anchor loss modes"),
    "13": ("refiner_inputs", "SPUR: refiner encoder, inputs and depth source"),
    "14": ("calib_fusion", "SPUR: refiner calibration × fusion"),
    "15": ("stereo_pairs", "SPUR: stereo-pair sweep of the refiners"),
    "16": ("best_refiners", "the best refiner configuration per encoder"),
}
#: Calibrated models scored on each mask: the 'Calib.' column of Tables 2 and 9, on every mask.
CALIBRATION_EVAL_PAPER = ["2", "9"]


def _mean_std(values):
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return None, None, 0
    m = sum(v) / len(v)
    s = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else None
    return m, s, len(v)


def stat(values, seeds=None) -> dict:
    m, s, n = _mean_std(values)
    return {"mean": m, "std": s, "n": n, "values": [None if x is None else float(x) for x in values],
            "seeds": list(seeds) if seeds is not None else None}


def _fmt(c) -> str:
    if isinstance(c, dict) and "mean" in c:
        if c["mean"] is None:
            return "—"
        return f"{c['mean']:.4f} ± {c['std']:.4f}" if c["std"] is not None else f"{c['mean']:.4f} ± —"
    if isinstance(c, float):
        return f"{c:.4g}"
    if isinstance(c, (list, tuple)):
        return ",".join(str(x) for x in c)
    return "" if c is None else str(c)


def _read(path):
    return json.loads(Path(path).read_text())


class Table:
    def __init__(self, name, title, columns, *, paper, notes=(), not_pretrained=False, weights=""):
        self.name, self.title, self.columns = name, title, columns
        self.rows: list[dict] = []
        self.paper = paper
        self.notes = list(notes)
        self.not_pretrained = not_pretrained
        self.weights = weights
        self.sources: list[str] = []

    def header(self) -> list[str]:
        lines = [f"Weights: {self.weights}" + (f" — {NOT_PRETRAINED} (a tiny random model or a test "
                                                  "predictor: the numbers test the pipeline, not the method)" if self.not_pretrained else "")]
        return lines + self.notes

    def markdown(self) -> str:
        out = [f"# {self.title}", "", f"Analogue of the paper's Table(s) {', '.join(self.paper)}.", ""]
        out += [line + "  " for line in self.header()] + [""]
        out.append("| " + " | ".join(c for c, _ in self.columns) + " |")
        out.append("|" + "---|" * len(self.columns))
        for r in self.rows:
            out.append("| " + " | ".join(_fmt(r.get(k)) for _, k in self.columns) + " |")
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        head = []
        for c, k in self.columns:
            if any(isinstance(r.get(k), dict) for r in self.rows):
                head += [f"{k}_mean", f"{k}_std", f"{k}_n"]
            else:
                head.append(k)
        w.writerow(head)
        for r in self.rows:
            row = []
            for c, k in self.columns:
                if any(isinstance(x.get(k), dict) for x in self.rows):
                    v = r.get(k) or {}
                    row += [_num(v.get("mean")), _num(v.get("std")), v.get("n", "")]
                else:
                    row.append(_fmt(r.get(k)))
            w.writerow(row)
        return buf.getvalue()

    def to_json(self) -> dict:
        return {"name": self.name, "title": self.title, "paper_tables": self.paper, "weights": self.weights,
                "not_pretrained": self.not_pretrained, "notes": self.notes,
                "columns": [{"title": c, "key": k} for c, k in self.columns], "rows": self.rows,
                "sources": self.sources, "std": "sample standard deviation (n - 1) over seeds"}


def _num(v):
    return "" if v is None else repr(float(v))


def _tag(seed):
    return "manifest" if seed is None else f"s{seed}"


def _group(steps, kind):
    return [s for s in steps if s.kind == kind]


def build_tables(out, rec, steps) -> list[Table]:
    models = {m.name: m for m in rec.models}
    tabs: list[Table] = []
    seed_note = ("seeds: " + ", ".join(map(str, rec.seeds)) + " (tree-split seeds where a command takes "
                 "--split-seed; the others run on the dataset's own split: seed 'manifest')")

    def model_weights(names):
        ws = [f"{n}: {models[n].source}" for n in names]
        return "; ".join(ws), any(not models[n].pretrained for n in names)

    # ---- calibration (Table 2)
    sweeps = _group(steps, "sweep")
    if sweeps:
        w, np_ = model_weights(sorted({s.meta["model"] for s in sweeps}))
        t = Table("calibration", "Calibration by model and stage (validation RMSE over the mask, m)",
                  [("dataset", "dataset"), ("model", "model"), ("seeds", "seeds"),
                   ("uncalibrated RMSE/img", "uncal"), ("calibrated RMSE/img", "cal"),
                   ("best preprocessing RMSE/img", "best"), ("best (pooled)", "best_pooled"),
                   ("space", "space"), ("val frames", "frames"), ("val pixels", "pixels"),
                   ("invalid px", "invalid")], paper=["2", "9"], weights=w, not_pretrained=np_,
                  notes=[seed_note, "RMSE per image then averaged (the headline); pooled in its own column; "
                         "invalid pixels scored at the 1 mm floor"])
        keys = sorted({(s.meta["dataset"], s.meta["model"]) for s in sweeps})
        for d, m in keys:
            runs = [s for s in sweeps if (s.meta["dataset"], s.meta["model"]) == (d, m)]
            js = [_read(s.outputs[0]) for s in runs]
            t.sources += [s.outputs[0] for s in runs]
            seeds = [_tag(s.meta["seed"]) for s in runs]
            t.rows.append({"dataset": d, "model": m, "seeds": seeds,
                           "uncal": stat([j["uncalibrated_val_rmse_per_image"] for j in js], seeds),
                           "cal": stat([j["calibrated_val_rmse_per_image"] for j in js], seeds),
                           "best": stat([j["best"]["val_rmse_per_image"] for j in js], seeds),
                           "best_pooled": stat([j["best"]["val_rmse_pooled"] for j in js], seeds),
                           "space": sorted({j["best"]["space"] for j in js}),
                           "frames": sorted({j["val_frames"] for j in js}),
                           "pixels": sorted({j["best"]["val_pixels"] for j in js}),
                           "invalid": sum(j["best"]["val_invalid_pixels"] for j in js)})
        tabs.append(t)

    # ---- calibrated sets by mask (Table 6)
    evs = [s for s in _group(steps, "eval") if s.meta.get("set", "").endswith(("_cal",)) or "_cal_s" in s.meta.get("set", "")]
    if evs:
        w, np_ = model_weights(sorted({s.meta["model"] for s in evs}))
        t = Table("calibration_eval", "Calibrated models by mask (eval, validation split)",
                  [("dataset", "dataset"), ("model", "model"), ("mask", "mask"), ("seeds", "seeds"),
                   ("RMSE/img", "rmse"), ("RMSE pooled", "rmse_pooled"), ("AbsRel/img", "abs_rel"),
                   ("δ1/img", "delta1"), ("cut-point RMSE", "cut_rmse"), ("cut points", "cut_points"),
                   ("frames", "frames"), ("pixels", "pixels"), ("invalid", "invalid")],
                  paper=CALIBRATION_EVAL_PAPER, weights=w, not_pretrained=np_,
                  notes=[seed_note, "cut-point RMSE: the depth error at the pixel of each visible spur cut point of"
                         " the seed's validation frames (what a pruning cutter is placed by; — without pruning"
                         " ground truth)"])
        for key in sorted({(s.meta["dataset"], s.meta["model"], s.meta["mask"]) for s in evs}):
            runs = [s for s in evs if (s.meta["dataset"], s.meta["model"], s.meta["mask"]) == key]
            js = [_read(s.outputs[0]) for s in runs]
            t.sources += [s.outputs[0] for s in runs]
            seeds = [_tag(s.meta["seed"]) for s in runs]
            t.rows.append({"dataset": key[0], "model": key[1], "mask": key[2], "seeds": seeds,
                           "rmse": stat([j["per_image"]["rmse"] for j in js], seeds),
                           "rmse_pooled": stat([j["pooled"]["rmse"] for j in js], seeds),
                           "abs_rel": stat([j["per_image"]["abs_rel"] for j in js], seeds),
                           "delta1": stat([j["per_image"]["delta1"] for j in js], seeds),
                           "cut_rmse": stat([_cut(j, "rmse") for j in js], seeds),
                           "cut_points": sorted({_cut(j, "count") for j in js} - {None}),
                           "frames": sorted({j["frames"] for j in js}), "pixels": sorted({j["pixels"] for j in js}),
                           "invalid": sum(j["invalid_pixels"] for j in js)})
        tabs.append(t)

    # ---- box anchors (Table 3)
    anchors = _group(steps, "anchor")
    if anchors:
        w, np_ = model_weights(sorted({s.meta["model"] for s in anchors}))
        t = Table("anchors", "Box-anchor strategies (validation RMSE over the mask, m)",
                  [("dataset", "dataset"), ("model", "model"), ("strategy", "strategy"), ("seeds", "seeds"),
                   ("RMSE/img", "rmse"), ("RMSE pooled", "rmse_pooled"), ("val pixels", "pixels"),
                   ("best λ", "best_lambda")], paper=["3", "10"], weights=w, not_pretrained=np_, notes=[seed_note])
        for d, m in sorted({(s.meta["dataset"], s.meta["model"]) for s in anchors}):
            runs = [s for s in anchors if (s.meta["dataset"], s.meta["model"]) == (d, m)]
            js = [_read(s.outputs[0]) for s in runs]
            t.sources += [s.outputs[0] for s in runs]
            seeds = [_tag(s.meta["seed"]) for s in runs]
            for strat in js[0]["strategies"]:
                got = [j["strategies"].get(strat, {}) for j in js]
                t.rows.append({"dataset": d, "model": m, "strategy": strat, "seeds": seeds,
                               "rmse": stat([g.get("val_rmse_per_image") for g in got], seeds),
                               "rmse_pooled": stat([g.get("val_rmse_pooled") for g in got], seeds),
                               "pixels": sorted({g.get("val_pixels") for g in got if g}),
                               "best_lambda": sorted({str(j.get("best_lambda")) for j in js})})
        tabs.append(t)

    # ---- fine-tuning (Tables 6/12 and 4/5/11)
    trains = _group(steps, "train")
    evals_ft = {(s.meta["run"], s.meta["mask"]): s for s in _group(steps, "eval") if "run" in s.meta}
    for group, name, title, paper in (("mode", "box_modes", "Box-loss modes (fine-tuned DA2, validation)",
                                       ["6", "12"]),
                                      ("composition", "compositions", "Data compositions (fine-tuned DA2, validation)",
                                       ["4", "5", "11"])):
        runs_g = [s for s in trains if s.meta["group"] == group]
        if not runs_g:
            continue
        init = rec.finetune.init
        t = Table(name, title, [("dataset", "dataset"), ("variant", "variant"), ("box mode", "box_mode"),
                                ("camera sets", "camera_sets"), ("seeds", "seeds"),
                                ("val RMSE/img", "rmse"), ("val RMSE pooled", "rmse_pooled"),
                                ("val AbsRel/img", "abs_rel"), ("best epoch", "best_epoch"),
                                ("best epochs", "best_epochs"), ("val frames", "frames"), ("val pixels", "pixels"),
                                ("invalid", "invalid")] +
                  [(f"{m} RMSE/img (eval)", f"eval_{m}") for m in rec.calibration.eval_masks
                   if any((s.meta["run"], m) in evals_ft for s in runs_g)],
                  paper=paper, weights=f"fine-tuned from {'tiny (random DA2)' if init == 'tiny' else init}",
                  not_pretrained=init == "tiny",
                  notes=["seeds: tree-split seeds (train --split-seed S): validation on each seed's own trees; "
                         "best epoch = the epoch selected by validation RMSE (0-based)"])
        for d, v in sorted({(s.meta["dataset"], s.meta["variant"]) for s in runs_g}):
            runs = [s for s in runs_g if (s.meta["dataset"], s.meta["variant"]) == (d, v)]
            js = [_read(s.outputs[0]) for s in runs]
            t.sources += [s.outputs[0] for s in runs]
            seeds = [s.meta["seed"] for s in runs]
            bv = [j["best_val"] for j in js]
            row = {"dataset": d, "variant": v, "box_mode": runs[0].meta["box_mode"],
                   "camera_sets": runs[0].meta["camera_sets"] or ["all"], "seeds": seeds,
                   "rmse": stat([b["val_rmse_per_image"] for b in bv], seeds),
                   "rmse_pooled": stat([b["val_rmse_pooled"] for b in bv], seeds),
                   "abs_rel": stat([b["val_abs_rel_per_image"] for b in bv], seeds),
                   "best_epoch": stat([j["best_epoch"] for j in js], seeds),
                   "best_epochs": [j["best_epoch"] for j in js],
                   "frames": sorted({b["val_frames"] for b in bv}), "pixels": sorted({b["val_pixels"] for b in bv}),
                   "invalid": sum(b["invalid_pixels"] for b in bv)}
            for m in rec.calibration.eval_masks:
                es = [evals_ft.get((s.meta["run"], m)) for s in runs]
                if all(es):
                    t.sources += [e.outputs[0] for e in es]
                    row[f"eval_{m}"] = stat([_read(e.outputs[0])["per_image"]["rmse"] for e in es], seeds)
            t.rows.append(row)
        tabs.append(t)

    # ---- refiners (Tables 13–15)
    refs = _group(steps, "refine")
    if refs:
        starts = sorted({s.meta["input_set"] for s in refs})
        base_models = sorted({n for n in models if any(st == n or st.startswith(n + "_cal") for st in starts)})
        w, np_ = model_weights(base_models) if base_models else ("", False)
        dinos = sorted({d for d in map(_dino_used, refs) if d})
        if any(s.meta.get("source", "").startswith("ft:") for s in refs):
            init = rec.finetune.init
            w = "; ".join(x for x in (w, f"fine-tuned from {'tiny (random DA2)' if init == 'tiny' else init}") if x)
            np_ = np_ or init == "tiny"
        seeded = any("--split-seed" in s.argv for s in refs)
        notes = [f"input depth: {', '.join(starts)}; refiner seeds: " + (
                 "tree-split seeds (--split-seed) and initialisation (--seed)" if seeded else
                 "initialisation and order (--seed) on the dataset's own split"), "RMSE per view then averaged (the headline) and pooled, at the "
                 "working size against nearest-resized ground truth unless the config says full"]
        if "tiny" in dinos:
            notes.append(f"DINOv2: tiny random encoder — {NOT_PRETRAINED}")
            np_ = True
        if dinos:
            w = "; ".join(x for x in (w, "DINOv2: " + ", ".join(dinos)) if x)
        t = Table("refiners", "Multi-view refiners (validation)",
                  [("dataset", "dataset"), ("config", "config"), ("model", "model"), ("inputs", "inputs"),
                   ("depth source", "source"), ("pairs", "pairs"), ("fusion", "fusion"), ("seeds", "seeds"),
                   ("val RMSE/view", "rmse"),
                   ("val RMSE pooled", "rmse_pooled"), ("val AbsRel/view", "abs_rel"), ("best epoch", "best_epoch"),
                   ("val views", "frames"), ("val pixels", "pixels"), ("score at", "score_at")],
                  paper=["7", "8", "13", "14", "15", "16"], weights=w, not_pretrained=np_,
                  notes=notes + ["the whole grid; refiner_inputs, calib_fusion, stereo_pairs and best_refiners are"
                                 " its slices as the paper's tables cut it"])
        for d, c in sorted({(s.meta["dataset"], s.meta["config"]) for s in refs}):
            runs = [s for s in refs if (s.meta["dataset"], s.meta["config"]) == (d, c)]
            js = [_read(s.outputs[0]) for s in runs]
            t.sources += [s.outputs[0] for s in runs]
            seeds = [s.meta["seed"] for s in runs]
            bv = [j["best_val"] for j in js]
            m0 = runs[0].meta
            t.rows.append({"dataset": d, "config": c, "model": m0["model"], "inputs": m0["inputs"],
                           "source": m0.get("source", "calibrated"), "pairs": m0["pairs"], "fusion": "on" if m0["fusion"] else "off", "seeds": seeds,
                           "rmse": stat([b["val_rmse_per_view"] for b in bv], seeds),
                           "rmse_pooled": stat([b["val_rmse_pooled"] for b in bv], seeds),
                           "abs_rel": stat([b["val_abs_rel_per_view"] for b in bv], seeds),
                           "best_epoch": stat([j["best_epoch"] for j in js], seeds),
                           "frames": sorted({b["val_frames"] for b in bv}), "pixels": sorted({b["val_pixels"] for b in bv}),
                           "score_at": sorted({j.get("score_at", "working") for j in js})})
        tabs.append(t)
        tabs += refiner_slices(t)

    # ---- RMSE by stage and the best configuration per stage (Table 1)
    by = {t.name: t for t in tabs}
    stage_rows = []
    for d in rec.datasets:
        def best_of(name, label_key, metric="rmse"):
            rows = [r for r in (by[name].rows if name in by else []) if r["dataset"] == d and r[metric]["mean"] is not None]
            if not rows:
                return None
            r = min(rows, key=lambda r: r[metric]["mean"])
            return {"stage": label_key[0], "which": label_key[1](r), "rmse": r[metric]}
        cands = []
        if "calibration" in by:
            rows = [r for r in by["calibration"].rows if r["dataset"] == d]
            for key, stage in (("uncal", "uncalibrated"), ("cal", "calibrated"), ("best", "best preprocessing")):
                have = [r for r in rows if r[key]["mean"] is not None]
                if have:
                    r0 = min(have, key=lambda r: r[key]["mean"])
                    cands.append({"stage": stage, "which": r0["model"], "rmse": r0[key]})
        cands.append(best_of("anchors", ("box anchor", lambda r: f"{r['model']} {r['strategy']}")))
        cands.append(best_of("box_modes", ("fine-tuned", lambda r: f"box mode {r['variant']}")))
        cands.append(best_of("compositions", ("fine-tuned (composition)", lambda r: r["variant"])))
        cands.append(best_of("refiners", ("refined", lambda r: r["config"])))
        stage_rows += [{"dataset": d, **c} for c in cands if c and c["rmse"]["mean"] is not None]
    if stage_rows:
        anyp = any(t.not_pretrained for t in tabs)
        t = Table("stages", "RMSE by stage (the best of each stage, validation)",
                  [("dataset", "dataset"), ("stage", "stage"), ("configuration", "which"), ("RMSE", "rmse")],
                  paper=["1"], weights="; ".join(sorted({x.weights for x in tabs if x.weights})),
                  not_pretrained=anyp, notes=["stages differ in masks and scoring (calibration/anchors: the "
                                              "calibration mask; fine-tuning: the training target; refiners: "
                                              "their target at the working size)", seed_note])
        t.rows = stage_rows
        t.sources = sorted({s for x in tabs for s in x.sources})
        tabs.append(t)
    return tabs


def _cut(eval_doc: dict, key: str):
    """A key of an eval JSON's cut-point report (None: no pruning ground truth, or none visible)."""
    c = eval_doc.get("cut_point_depth_error")
    return None if not c else c.get(key)


def _dino_used(step) -> str | None:
    """The DINOv2 a refiner run used, from its own ``config.json`` (a config file may name one the recipe does
    not): None for a CNN or a depth-only DINO refiner."""
    try:
        c = _read(Path(step.meta["run"]) / "config.json")
    except (OSError, ValueError):
        c = {"model": step.meta["model"], "inputs": step.meta["inputs"], "dino": step.meta.get("dino")}
    if c.get("model") != "dino" or c.get("inputs") == "depth":
        return None
    return c.get("dino") or "tiny"


def _slice(grid: Table, name: str, title: str, paper: list[str], keys: list[tuple[str, str]], rows,
           note: str) -> Table:
    t = Table(name, title, [("dataset", "dataset")] + keys + [("seeds", "seeds"), ("val RMSE/view", "rmse"),
                                                            ("best epoch", "best_epoch"), ("config", "config")],
              paper=paper, weights=grid.weights, not_pretrained=grid.not_pretrained,
              notes=grid.notes[:-1] + [note])
    t.rows = [dict(r) for r in rows]
    t.sources = grid.sources
    return t


def _fewest_pairs(rows):
    """Per dataset, the rows of its smallest ``pairs`` (the paper's '1 stereo pair' tables)."""
    lo = {}
    for r in rows:
        lo[r["dataset"]] = min(lo.get(r["dataset"], r["pairs"]), r["pairs"])
    return [r for r in rows if r["pairs"] == lo[r["dataset"]]]


def refiner_slices(grid: Table) -> list[Table]:
    """The paper's refiner tables as slices of the study's refiner grid (one row per grid configuration, so
    each number is the grid's own mean ± std): encoder × inputs × depth source with fusion on (Tables 7, 13),
    encoder × calibration × fusion for RGB + D (8, 14), the stereo-pair sweep for RGB + D with fusion on (15),
    and the best configuration of each encoder (16). A slice with no rows is not made."""
    rows = grid.rows
    enc = ("encoder", "model")
    out = []
    r7 = [r for r in _fewest_pairs(rows) if r["fusion"] == "on"]
    out.append(_slice(grid, "refiner_inputs", "Refiners: encoder, inputs and depth source (fusion on, fewest pairs)",
                      ["7", "13"], [enc, ("inputs", "inputs"), ("depth source", "source")], r7,
                      "rows: the grid's configurations with fusion on at its smallest number of stereo pairs"))
    r8 = [r for r in _fewest_pairs(rows) if r["inputs"] == "rgbd"]
    out.append(_slice(grid, "calib_fusion", "Refiners: calibration × fusion (RGB + D, fewest pairs)",
                      ["8", "14"], [enc, ("depth source", "source"), ("fusion", "fusion")], r8,
                      "depth source: raw (the model's maps), calibrated (α, β applied), ft-* (a fine-tuned model)"))
    r15 = sorted(({**r, "views": 2 * r["pairs"]} for r in rows if r["inputs"] == "rgbd" and r["fusion"] == "on"),
                 key=lambda r: (r["dataset"], r["model"], r["source"], r["pairs"]))
    out.append(_slice(grid, "stereo_pairs", "Refiners: stereo-pair sweep (RGB + D, fusion on)", ["15"],
                      [enc, ("depth source", "source"), ("pairs", "pairs"), ("views", "views")], r15,
                      "views = 2 × pairs, refined together"))
    best = {}
    for r in rows:
        k = (r["dataset"], r["model"])
        if r["rmse"]["mean"] is not None and (k not in best or r["rmse"]["mean"] < best[k]["rmse"]["mean"]):
            best[k] = r
    out.append(_slice(grid, "best_refiners", "Refiners: the best configuration per encoder", ["16"],
                      [enc, ("inputs", "inputs"), ("depth source", "source"), ("pairs", "pairs"),
                       ("fusion", "fusion")], [best[k] for k in sorted(best)],
                      "the lowest mean validation RMSE of each encoder over the grid"))
    return [t for t in out if t.rows]


FIGURE_NOT_PRETRAINED = ("NOT PRETRAINED\na tiny random model or a test predictor: the numbers test the pipeline,"
                         " not the method")
#: The tables of the runs whose curves the loss figure draws (fine-tuning, refiners).
CURVE_TABLES = ("box_modes", "compositions", "refiners")


def _figures(out: Path, tabs, steps) -> dict[str, tuple[Path, bool]]:
    """name → (PNG path, whether it is drawn from a not-pretrained model's numbers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    fig_dir = out / "tables" / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    by = {t.name: t for t in tabs}

    def save(fig, name, not_pretrained: bool):
        """Write the figure; one drawn from a not-pretrained model's numbers says so across its top, as its
        tables do."""
        if not_pretrained:
            fig.subplots_adjust(top=0.76)
            fig.text(0.5, 0.985, FIGURE_NOT_PRETRAINED, ha="center", va="top", color="#b00000", fontsize=8,
                     fontweight="bold")
        p = fig_dir / f"{name}.png"
        with atomic.atomic_path(p) as tmp:
            fig.savefig(tmp, format="png", dpi=90, metadata={"Software": None})
        plt.close(fig)
        figs[name] = (p, not_pretrained)

    if "stages" in by:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        rows = by["stages"].rows
        labels = [f"{r['dataset']}: {r['stage']}" for r in rows]
        ax.barh(range(len(rows)), [r["rmse"]["mean"] for r in rows],
                xerr=[r["rmse"]["std"] or 0 for r in rows])
        ax.set_yticks(range(len(rows)), labels, fontsize=7)
        ax.set_xlabel("validation RMSE (m), mean ± std over seeds")
        ax.set_title("RMSE by stage")
        fig.tight_layout()
        save(fig, "rmse_by_stage", by["stages"].not_pretrained)
    if "anchors" in by:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for d, m in sorted({(r["dataset"], r["model"]) for r in by["anchors"].rows}):
            rows = [r for r in by["anchors"].rows if (r["dataset"], r["model"]) == (d, m)
                    and r["strategy"].startswith("lambda_") and r["rmse"]["mean"] is not None]
            lam = [float(r["strategy"][len("lambda_"):]) for r in rows]
            ax.plot(lam, [r["rmse"]["mean"] for r in rows], "o-", label=f"{d} {m}")
            for r in by["anchors"].rows:
                if (r["dataset"], r["model"]) == (d, m) and not r["strategy"].startswith("lambda_") and r["rmse"]["mean"]:
                    ax.axhline(r["rmse"]["mean"], lw=0.6, ls=":", color="grey")
        ax.set_xscale("symlog", linthresh=1e-5)
        ax.set_xlim(left=0)
        ax.set_xlabel("λ (box weight)")
        ax.set_ylabel("validation RMSE (m)")
        ax.set_title("Box strategies by λ (dotted: base, fix β, fix α, per-shot)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        save(fig, "anchor_lambda", by["anchors"].not_pretrained)
    curves = [s for s in steps if s.kind in ("train", "refine")]
    if curves:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for s in curves:
            h = _read(s.outputs[0]).get("history", [])
            lab = f"{s.meta.get('variant') or s.meta.get('config')} s{s.meta['seed']}"
            ax = axes[0] if s.kind == "train" else axes[1]
            key = "val_rmse_per_image" if s.kind == "train" else "val_rmse_per_view"
            ax.plot([e["epoch"] for e in h], [e.get(key) for e in h], "o-", label=lab)
        axes[0].set_title("fine-tuning: validation RMSE per epoch")
        axes[1].set_title("refiners: validation RMSE per epoch")
        for ax in axes:
            ax.set_xlabel("epoch")
            ax.set_ylabel("RMSE (m)")
            ax.legend(fontsize=6)
        fig.tight_layout()
        # the curves of the fine-tuning and refiner runs: the tables of those runs say whether they are
        save(fig, "loss_curves", any(t.not_pretrained for t in tabs if t.name in CURVE_TABLES))
    return figs


def _md_to_html(t: Table) -> str:
    h = [f"<h2>{html.escape(t.title)}</h2>", f"<p>Analogue of the paper's Table(s) {', '.join(t.paper)}.</p>"]
    for line in t.header():
        h.append("<p>" + html.escape(line).replace("**NOT PRETRAINED**", "<strong>NOT PRETRAINED</strong>") + "</p>")
    h.append("<table border=1 cellspacing=0 cellpadding=3><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c, _ in t.columns) + "</tr>")
    for r in t.rows:
        h.append("<tr>" + "".join(f"<td>{html.escape(_fmt(r.get(k)))}</td>" for _, k in t.columns) + "</tr>")
    return "\n".join(h + ["</table>"])


def write_all(out, rec, steps) -> None:
    out = Path(out)
    tabs = build_tables(out, rec, steps)
    tdir = out / "tables"
    tdir.mkdir(parents=True, exist_ok=True)
    for t in tabs:
        atomic.write_text(tdir / f"{t.name}.md", t.markdown())
        atomic.write_text(tdir / f"{t.name}.csv", t.csv())
        atomic.write_text(tdir / f"{t.name}.json", json.dumps(t.to_json(), indent=1) + "\n")
    figs = _figures(out, tabs, steps)
    made = {t.name for t in tabs}
    paper = {k: {"table": v[0] if v[0] in made else None, "what": v[1]} for k, v in PAPER_TABLES.items()}
    md = [f"# Study {rec.name}", "", "Tables: " + ", ".join(f"[{t.name}]({t.name}.md)" for t in tabs), ""]
    body = [f"<h1>Study {html.escape(rec.name)}</h1>"]
    body.append("<p>Paper tables and their analogues: " + html.escape("; ".join(
        f"{k}: {v['table'] or 'not made'}" for k, v in paper.items())) + "</p>")
    for t in tabs:
        body.append(_md_to_html(t))
        md += [t.markdown(), ""]
    for name, (p, np_) in figs.items():
        b64 = base64.b64encode(p.read_bytes()).decode()
        mark = " (<strong>NOT PRETRAINED</strong>)" if np_ else ""
        body.append(f"<h2>{name}{mark}</h2><img src='data:image/png;base64,{b64}'>")
        md.append(f"![{name}](figures/{p.name})" + (f" {NOT_PRETRAINED}" if np_ else ""))
    atomic.write_text(tdir / "report.md", "\n".join(md) + "\n")
    atomic.write_text(out / "report.html", "<!doctype html><meta charset=utf-8><title>study</title>\n"
                      + "\n".join(body) + "\n")
    atomic.write_text(tdir / "index.json", json.dumps(
        {"study": rec.name, "seeds": rec.seeds, "tables": sorted(made), "paper_tables": paper,
         "figures": sorted(figs), "figures_not_pretrained": sorted(k for k, (_, np_) in figs.items() if np_)},
        indent=1) + "\n")
