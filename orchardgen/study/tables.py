"""The study's tables (Markdown, CSV, JSON: mean ± std over seeds) and its one-page report.

Every number comes from a typed document a step wrote (``best.json`` of a calibration sweep, the anchor
JSON, ``predictions eval`` reports: :mod:`orchardgen.documents`; a training run's or refiner's ``summary.json``:
:mod:`orchardgen.study.learners`), as the table specs of :mod:`orchardgen.study.specs` say; each table's JSON
names those files (``sources``). std is the sample standard deviation (n − 1) over seeds; one run gives "—".

Beside each of our numbers that has a paper counterpart (the spec's mapping, :meth:`Table.compare`) stand the
paper's value and ours − paper; each header names the frame selections its numbers were computed on;
``index.json`` lists a paper table as made only where its analogue has rows of that table's dataset.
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
from orchardgen.study import learners, paper
from orchardgen.study.paper import PAPER_TABLES, TABLE_DATASET

NOT_PRETRAINED = "**NOT PRETRAINED**"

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


#: A frame selection's name where a step says none (today's steps read every frame of their dataset).
ALL_FRAMES = "all frames"


class Table:
    def __init__(self, name, title, columns, *, paper, notes=(), not_pretrained=False, weights=""):
        self.name, self.title, self.columns = name, title, columns
        self.rows: list[dict] = []
        self.paper = paper
        self.notes = list(notes)
        self.not_pretrained = not_pretrained
        self.weights = weights
        self.sources: list[str] = []
        self.selections: list[str] = []  # the frame selections its numbers were computed on
        self.compared: list[str] = []  # our columns that have a paper counterpart in some row

    def header(self) -> list[str]:
        lines = [f"Weights: {self.weights}" + (f" — {NOT_PRETRAINED} (a tiny random model or a test "
                                                  "predictor: the numbers test the pipeline, not the method)" if self.not_pretrained else "")]
        lines.append("Frames: " + ("; ".join(self.selections) or ALL_FRAMES))
        if self.compared:
            lines.append("Paper: the paper's value (mean ± std over its seeds) beside ours and Δ = ours − paper;"
                         " — where a row has no paper counterpart")
        return lines + self.notes

    def compare(self, cells) -> None:
        """Put the paper's value and ours − paper beside each of our numbers that a cell of ``cells`` (this
        table's mapping, :class:`~orchardgen.study.paper.Cell`) names: the first cell that matches a row's
        column is its counterpart. Each compared column gets a paper and a Δ column, and the table a
        ``paper row`` column; a row without a counterpart shows — there."""
        for r in self.rows:
            refs = []
            for c in cells:
                if f"paper_{c.ours}" in r or not c.matches(r):
                    continue
                v = paper.value(c, f"the study table {self.name}")
                ours = r.get(c.ours)
                mean = ours.get("mean") if isinstance(ours, dict) else ours
                r[f"paper_{c.ours}"] = v.to_json()
                r[f"diff_{c.ours}"] = None if mean is None else float(mean) - v.mean
                if (c.table, c.row) not in refs:
                    refs.append((c.table, c.row))
            r["paper_row"] = "; ".join(f"Table {t}: {label}" for t, label in refs) or None
        self.compared = [k for _, k in self.columns if any(f"paper_{k}" in r for r in self.rows)]
        if not self.compared:
            for r in self.rows:
                del r["paper_row"]
            return
        for r in self.rows:  # a row without a counterpart: null in the JSON, empty in the CSV, — in the tables
            for k in self.compared:
                r.setdefault(f"paper_{k}", None)
                r.setdefault(f"diff_{k}", None)
        cols = []
        for title, k in self.columns:
            cols.append((title, k))
            if k in self.compared:
                cols += [(f"paper {title}", f"paper_{k}"), (f"Δ {title}", f"diff_{k}")]
        self.columns = cols + [("paper row", "paper_row")]

    def _paper_key(self, k: str) -> bool:
        return k == "paper_row" or (k.startswith(("paper_", "diff_")) and k.split("_", 1)[1] in self.compared)

    def cell(self, r: dict, k: str) -> str:
        """A cell as the Markdown and HTML tables show it."""
        v = r.get(k)
        if not self._paper_key(k):
            return _fmt(v)
        if v is None:
            return "—"
        if k.startswith("diff_"):
            return f"{v:+.4f}"
        if isinstance(v, dict):
            return f"{v['mean']:.4f}" + (f" ± {v['std']:.4f}" if v["std"] is not None else "")
        return str(v)

    def markdown(self) -> str:
        out = [f"# {self.title}", "", f"Analogue of the paper's Table(s) {', '.join(self.paper)}.", ""]
        out += [line + "  " for line in self.header()] + [""]
        out.append("| " + " | ".join(c for c, _ in self.columns) + " |")
        out.append("|" + "---|" * len(self.columns))
        for r in self.rows:
            out.append("| " + " | ".join(self.cell(r, k).replace("|", "\\|") for _, k in self.columns) + " |")
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        parts = {}  # column key -> the fields of its dict values (mean, std and, for ours, n)
        for _, k in self.columns:
            ds = [r[k] for r in self.rows if isinstance(r.get(k), dict)]
            if ds:
                parts[k] = ["mean", "std"] + (["n"] if any("n" in d for d in ds) else [])
        head = []
        for _, k in self.columns:
            head += [f"{k}_{p}" for p in parts[k]] if k in parts else [k]
        w.writerow(head)
        for r in self.rows:
            row = []
            for _, k in self.columns:
                v = r.get(k)
                if k in parts:
                    v = v or {}
                    row += [v.get(p, "") if p == "n" else _num(v.get(p)) for p in parts[k]]
                else:
                    row.append(_num(v) if isinstance(v, float) else _fmt(v))
            w.writerow(row)
        return buf.getvalue()

    def to_json(self) -> dict:
        return {"name": self.name, "title": self.title, "paper_tables": self.paper, "weights": self.weights,
                "not_pretrained": self.not_pretrained, "selections": self.selections, "notes": self.notes,
                "columns": [{"title": c, "key": k} for c, k in self.columns], "rows": self.rows,
                "compared": self.compared,
                "paper_values": {"file": str(paper.VALUES), "paper": "004", "difference": "ours - paper (mean)"},
                "sources": self.sources, "std": "sample standard deviation (n - 1) over seeds"}


def selections_of(rows) -> list[str]:
    """The distinct frame selections of a table's rows, each with its dataset."""
    out = []
    for r in rows:
        for sel in r.get("selection") or [ALL_FRAMES]:
            s = f"{r['dataset']}: {sel}" if r.get("dataset") else sel
            if s not in out:
                out.append(s)
    return out


def _num(v):
    return "" if v is None else repr(float(v))


def _slice(grid: Table, name: str, title: str, paper: list[str], keys: list[tuple[str, str]], rows,
           note: str) -> Table:
    t = Table(name, title, [("dataset", "dataset")] + keys + [("seeds", "seeds"), ("val RMSE/view", "rmse"),
                                                            ("best epoch", "best_epoch"), ("config", "config")],
              paper=paper, weights=grid.weights, not_pretrained=grid.not_pretrained,
              notes=grid.notes[:-1] + [note])
    t.rows = [_plain(r) for r in rows]
    t.sources = grid.sources
    t.selections = selections_of(t.rows)
    return t


def _plain(row: dict) -> dict:
    """A copy of a row without its paper comparison (a slice compares with its own paper table)."""
    return {k: v for k, v in row.items() if k != "paper_row" and not k.startswith(("paper_", "diff_"))}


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
        h.append("<tr>" + "".join(f"<td>{html.escape(t.cell(r, k))}</td>" for _, k in t.columns) + "</tr>")
    return "\n".join(h + ["</table>"])


def paper_table(k: str) -> tuple[list[str], list[list[str]]]:
    """The paper's Table ``k`` as a header and rows of text (its row label, then each column's mean ± std)."""
    vals = [v for v in paper.values().values() if v.table == k]
    labels = list(dict.fromkeys(v.row for v in vals))
    cols = [c for c in paper.COLUMNS[k] if any(v.column == c for v in vals)]
    cell = {(v.row, v.column): v for v in vals}

    def fmt(v):
        return "—" if v is None else f"{v.mean:.4f}" + (f" ± {v.std:.4f}" if v.std is not None else "")
    return ["row"] + cols, [[label] + [fmt(cell.get((label, c))) for c in cols] for label in labels]


def _paper_table_md(k: str) -> str:
    head, rows = paper_table(k)
    out = [f"The paper's Table {k} (004): {PAPER_TABLES[k][1]}", "", "| " + " | ".join(head) + " |",
           "|" + "---|" * len(head)]
    return "\n".join(out + ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]) + "\n"


def _paper_table_html(k: str) -> str:
    head, rows = paper_table(k)
    h = [f"<h3>The paper's Table {k} (004)</h3><p>{html.escape(PAPER_TABLES[k][1])}</p>",
         "<table border=1 cellspacing=0 cellpadding=3><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head)
         + "</tr>"]
    h += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows]
    return "\n".join(h + ["</table>"])


#: The recipe section whose steps make each analogue's rows.
SECTIONS = {"calibration": "calibration", "anchors": "anchor", "compositions": "finetune", "box_modes": "finetune",
            "refiner_inputs": "refine", "calib_fusion": "refine", "stereo_pairs": "refine", "best_refiners": "refine"}
#: The refiner grid's rows each slice keeps (refiner_slices).
SLICE_ROWS = {"refiner_inputs": "fusion on at its fewest pairs", "calib_fusion": "RGB + D at its fewest pairs",
              "stereo_pairs": "RGB + D with fusion on", "best_refiners": "a validated RMSE"}


def _not_made(rec, name: str, dataset: str | None, made: dict) -> str:
    """Why a paper table's analogue has no rows for its dataset."""
    rows = f"no {dataset} rows" if dataset else "no rows"
    sec = SECTIONS.get(name)
    part = getattr(rec, sec, None) if sec else None
    if part is not None:
        if not getattr(part, "enabled", True):
            return f"{rows}: the recipe's [{sec}] is disabled"
        ds = getattr(part, "datasets", None)
        if dataset and ds is not None and dataset not in ds:
            return f"{rows}: the recipe's [{sec}] datasets are {list(ds)}"
        if name == "compositions" and not getattr(part, "compositions", True):
            return f"{rows}: the recipe's [finetune] has no compositions"
        if name == "box_modes" and not getattr(part, "box_modes", True):
            return f"{rows}: the recipe's [finetune] has no box_modes"
    if name in SLICE_ROWS and "refiners" in made:
        return f"{rows}: the refiner grid has none with {SLICE_ROWS[name]}"
    if name not in made:
        return f"{rows}: the study has no {name} table (no step of it wrote a run)"
    return f"{rows} in the {name} table"


def paper_index(rec, tabs: list[Table]) -> dict:
    """Each paper table: its analogue, made only where the analogue has rows of the paper table's dataset
    (else the reason), and how many of its rows are compared with that paper table's values."""
    by = {t.name: t for t in tabs}
    out = {}
    for k, (name, what) in PAPER_TABLES.items():
        d = TABLE_DATASET[k]
        t = by.get(name)
        made = t is not None and any(d is None or r.get("dataset") == d for r in t.rows)
        compared = 0 if t is None else sum(
            any(isinstance(v, dict) and v.get("table") == k for c, v in r.items() if c.startswith("paper_"))
            for r in t.rows)
        out[k] = {"table": name if made else None, "analogue": name, "dataset": d, "what": what, "made": made,
                  "reason": None if made else _not_made(rec, name, d, by), "compared_rows": compared}
    return out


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
    index = paper_index(rec, tabs)
    # the report opens with Table 1's analogue (the stages table) and the paper's Table 1 beside it
    first = [t for t in tabs if t.name == "stages"]
    rest = [t for t in tabs if t.name != "stages"]
    md = [f"# Study {rec.name}", ""]
    body = [f"<h1>Study {html.escape(rec.name)}</h1>"]
    if first:
        md += [first[0].markdown(), _paper_table_md("1")]
        body.append("<div style='display:flex;gap:2em;align-items:flex-start'><div>" + _md_to_html(first[0])
                    + "</div><div>" + _paper_table_html("1") + "</div></div>")
    else:
        md += [f"Table 1's analogue: not made ({index['1']['reason']})", "", _paper_table_md("1")]
        body.append(f"<p>Table 1's analogue: not made ({html.escape(index['1']['reason'])})</p>"
                    + _paper_table_html("1"))
    md += ["Tables: " + ", ".join(f"[{t.name}]({t.name}.md)" for t in tabs), ""]
    body.append("<p>Paper tables and their analogues: " + html.escape("; ".join(
        f"{k}: {v['table'] or 'not made (' + v['reason'] + ')'}" for k, v in index.items())) + "</p>")
    for t in rest:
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
        {"study": rec.name, "seeds": rec.seeds, "tables": sorted(made), "paper_tables": index,
         "figures": sorted(figs), "figures_not_pretrained": sorted(k for k, (_, np_) in figs.items() if np_)},
        indent=1) + "\n")
