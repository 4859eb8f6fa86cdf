"""The study's tables (Markdown, CSV, JSON: mean ± std over seeds) and its one-page report.

Every number comes from a typed document a step wrote (``best.json`` of a calibration sweep, the anchor
JSON, ``predictions eval`` reports: :mod:`orchardgen.documents`; a training run's or refiner's ``summary.json``:
:mod:`orchardgen.study.learners`), as the table specs of :mod:`orchardgen.study.specs` say; each table's JSON
names those files (``sources``). std is the sample standard deviation (n − 1) over seeds; one run gives "—".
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
from orchardgen.study import learners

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
            res = (learners.finetune_result if s.kind == "train" else learners.refiner_result)(s.meta["run"])
            lab = f"{s.meta.get('variant') or s.meta.get('config')} s{s.meta['seed']}"
            ax = axes[0] if s.kind == "train" else axes[1]
            ax.plot([e for e, _ in res.curve], [v for _, v in res.curve], "o-", label=lab)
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
    from orchardgen.study.specs import build_tables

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
