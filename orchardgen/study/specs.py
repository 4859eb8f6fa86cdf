"""The study's tables as specs: which steps feed a table, the keys that group their runs into rows, and each
column as a getter on the runs' typed documents (:mod:`orchardgen.documents`, :mod:`orchardgen.study.learners`).

A row holds its grouping keys, ``seeds`` and one value per column: :meth:`Runs.stat` is mean ± std over the
row's seeds. Reading a document checks every key it has, so a renamed key stops the tables with a one-line
error naming the file and the key instead of leaving a gap.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from orchardgen.documents.anchors import AnchorSweep
from orchardgen.documents.evaluation import EvalReport
from orchardgen.documents.sweep import SweepBest
from orchardgen.study import learners
from orchardgen.study.paper import Cell
from orchardgen.study.tables import (ALL_FRAMES, CALIBRATION_EVAL_PAPER, NOT_PRETRAINED, Table, refiner_slices,
                                     selections_of, stat)


def _tag(seed):
    return "manifest" if seed is None else f"s{seed}"


#: A fine-tuning run's training target as the paper's "Masking" column names it (Table 5).
MASKING = {"trunk": "Trunk mask", "tree": "Tree mask", "spur": "Spur mask", "all": "No mask"}
#: Each dataset's own target, where neither a step nor its job says (the paper's SPUR mask is the whole tree).
DATASET_TARGET = {"TRUNK": "trunk", "SPUR": "tree"}


def step_meta(step) -> dict:
    """A step's meta with what the tables read of every step: ``selection`` (the frames it read, "all frames"
    where it names none) and, for a fine-tuning run, ``target`` (the step's, else its job's configuration's,
    else the dataset's) and ``masking`` (that target as the paper's Masking column names it)."""
    m = dict(step.meta)
    m["selection"] = m.get("selection") or ALL_FRAMES
    if step.kind == "train":
        t = (m.get("target") or getattr(getattr(step.job, "config", None), "target", None)
             or DATASET_TARGET.get(m.get("dataset"), "trunk"))
        m["target"], m["masking"] = t, MASKING.get(t, t)
    return m


@dataclass
class Runs:
    """The runs of one row: their steps, documents and seeds."""

    steps: list
    docs: list
    seeds: list
    parent: "Runs | None" = None  # the group a split row was cut from

    @property
    def meta(self) -> dict:
        return step_meta(self.steps[0])

    def stat(self, get: Callable) -> dict:
        """mean ± std over the seeds of ``get(doc)``."""
        return stat([get(d) for d in self.docs], self.seeds)

    def each(self, get: Callable) -> list:
        return sorted({get(d) for d in self.docs})


@dataclass
class Spec:
    name: str
    title: str
    paper: list[str]
    steps: list  # the steps whose outputs make the table
    read: Callable  # step -> its document
    keys: list[tuple[str, str]]  # (title, meta key): the grouping, one row per distinct value
    columns: list[tuple[str, str, Callable]]  # (title, key, getter: Runs -> value)
    seed: Callable = _tag  # a step's seed as the table shows it
    weights: str = ""
    not_pretrained: bool = False
    notes: list[str] = field(default_factory=list)
    #: Runs -> [(row fields, Runs)]: a group's rows (several: one per anchor strategy) and their descriptive
    #: fields (titled by ``fields``)
    split: Callable | None = None
    fields: list[tuple[str, str]] = field(default_factory=list)
    #: Runs -> (row values, the files they came from): columns a row has only where every run has them
    #: (titled by ``extra_columns``)
    extra: Callable | None = None
    extra_columns: list[tuple[str, str]] = field(default_factory=list)
    #: the table's mapping to the paper: the cells whose values stand beside ours (Table.compare)
    cells: list[Cell] = field(default_factory=list)

    def build(self) -> Table:
        t = Table(self.name, self.title, self.keys + self.fields + [("seeds", "seeds")]
                  + [(c, k) for c, k, _ in self.columns] + self.extra_columns, paper=self.paper,
                  weights=self.weights, not_pretrained=self.not_pretrained, notes=self.notes)
        metas = {s.id: step_meta(s) for s in self.steps}
        key_of = lambda s: tuple(metas[s.id][k] for _, k in self.keys)  # noqa: E731
        eval_sel = []
        for key in sorted({key_of(s) for s in self.steps}):
            steps = [s for s in self.steps if key_of(s) == key]
            runs = Runs(steps, [self.read(s) for s in steps], [self.seed(s.meta["seed"]) for s in steps])
            t.sources += [s.outputs[0] for s in steps]
            base = dict(zip((k for _, k in self.keys), key))
            sel = list(dict.fromkeys(metas[s.id]["selection"] for s in steps))
            for extra, part in (self.split(runs) if self.split else [({}, runs)]):
                row = {**base, **extra, "seeds": part.seeds, **{k: get(part) for _, k, get in self.columns},
                       "selection": sel}
                if self.extra:
                    more, files, evals = self.extra(part)
                    row.update(more)
                    t.sources += files
                    for e in evals:
                        where = f"{row.get('dataset')}: " if row.get("dataset") else ""
                        eval_sel.append(f"{where}{step_meta(e)['selection']} (eval columns)")
                t.rows.append(row)
        t.selections = list(dict.fromkeys(selections_of(t.rows) + eval_sel))
        t.compare(self.cells)
        return t


def seed_note(rec) -> str:
    return ("seeds: " + ", ".join(map(str, rec.seeds)) + " (tree-split seeds where a command takes --split-seed;"
            " the others run on the dataset's own split: seed 'manifest')")


def _sets(steps, kind):
    return [s for s in steps if s.kind == kind]


def _eval_columns():
    return [("RMSE/img", "rmse", lambda r: r.stat(lambda d: d.per_image.rmse)),
            ("RMSE pooled", "rmse_pooled", lambda r: r.stat(lambda d: d.pooled.rmse)),
            ("AbsRel/img", "abs_rel", lambda r: r.stat(lambda d: d.per_image.abs_rel)),
            ("δ1/img", "delta1", lambda r: r.stat(lambda d: d.per_image.delta1)),
            ("cut-point RMSE", "cut_rmse", lambda r: r.stat(lambda d: d.cut_point("rmse"))),
            ("cut points", "cut_points", lambda r: sorted({d.cut_point("count") for d in r.docs} - {None})),
            ("frames", "frames", lambda r: r.each(lambda d: d.frames)),
            ("pixels", "pixels", lambda r: r.each(lambda d: d.pixels)),
            ("invalid", "invalid", lambda r: sum(d.invalid_pixels for d in r.docs))]


def _learner_columns(per: str) -> list:
    return [(f"val RMSE/{per}", "rmse", lambda r: r.stat(lambda d: d.rmse)),
            ("val RMSE pooled", "rmse_pooled", lambda r: r.stat(lambda d: d.rmse_pooled)),
            (f"val AbsRel/{per}", "abs_rel", lambda r: r.stat(lambda d: d.abs_rel)),
            ("best epoch", "best_epoch", lambda r: r.stat(lambda d: d.best_epoch))]


def _init_weights(init: str) -> str:
    return f"fine-tuned from {'tiny (random DA2)' if init == 'tiny' else init}"


# ---------------------------------------------------------------------------------------- the paper's cells
# Each table's mapping: which of the paper's cells (paper_values.csv: table, row label, column) is the
# counterpart of which of our numbers (dataset, row keys, column). The paper's models, strategies, box modes and
# compositions by the names the study gives them:

#: [[models]] names of the paper's models (Tables 2, 3, 9, 10; the refiners' "Raw PRO" starts from depth_pro)
PAPER_MODELS = {"da3_metric": "DA3 Metric", "da3": "DA3 Relative", "depth_pro": "PRO"}
#: anchor strategies (best_lambda_merge: the λ-merge at each seed's best λ, as the paper's "λ -merge")
STRATEGIES = {"base": "Base", "fix_beta": "Fix β", "fix_alpha": "Fix α", "best_lambda_merge": "λ -merge"}
BOX_MODES = {"union": "A union", "weighted": "B weighted", "balanced": "C balanced", "anchor": "D anchor"}
COMPOSITIONS = {"half_and_half": "Half-and-half", "box_only": "Box-only", "cam_only": "Cam-only"}
ENCODERS = {"dino": ("DINOv2 (frozen)", "DINO"), "cnn": ("CNN (scratch)", "CNN")}


def _cells(table, dataset, rows, columns) -> list[Cell]:
    """Cells of one paper table: ``rows`` [(paper row label, our keys {key: value})] × ``columns``
    [(paper column, our column)]."""
    return [Cell(table, label, col, dataset, tuple(keys.items()), ours) for label, keys in rows
            for col, ours in columns]


def calibration_cells() -> list[Cell]:
    cols = [("Uncal. RMSE (m)", "uncal"), ("Calib. RMSE (m)", "cal"), ("Best preproc. (m)", "best")]
    return [c for d, t in (("TRUNK", "2"), ("SPUR", "9"))
            for c in _cells(t, d, [(label, {"model": m}) for m, label in PAPER_MODELS.items()], cols)]


def calibration_eval_cells() -> list[Cell]:
    """The calibrated column of Tables 2 and 9 on each dataset's own mask (SPUR's is the whole tree)."""
    return [c for d, t, mask in (("TRUNK", "2", "trunk"), ("SPUR", "9", "tree"))
            for c in _cells(t, d, [(label, {"model": m, "mask": mask}) for m, label in PAPER_MODELS.items()],
                            [("Calib. RMSE (m)", "rmse")])]


def anchor_cells() -> list[Cell]:
    return [Cell(t, label, col, d, (("model", m), ("strategy", k)), "rmse")
            for d, t in (("TRUNK", "3"), ("SPUR", "10")) for m, label in PAPER_MODELS.items()
            for k, col in STRATEGIES.items()]


def box_mode_cells() -> list[Cell]:
    """Tables 6 and 12: on each dataset's own target."""
    return [c for d, t in (("TRUNK", "6"), ("SPUR", "12"))
            for c in _cells(t, d, [(label, {"variant": v, "masking": MASKING[DATASET_TARGET[d]]})
                                   for v, label in BOX_MODES.items()], [("RMSE (m)", "rmse")])]


def composition_cells() -> list[Cell]:
    """Table 5 (TRUNK, trunk mask and no mask; its trunk-mask rows are Table 4's) and Table 11 (SPUR, the tree)."""
    trunk = _cells("5", "TRUNK", [(f"{label} | {mk}", {"variant": v, "masking": mk}) for mk in ("Trunk mask", "No mask")
                                  for v, label in COMPOSITIONS.items()],
                   [("Val RMSE (m)", "rmse"), ("Best epoch", "best_epoch")])
    return trunk + _cells("11", "SPUR", [(label, {"variant": v, "masking": "Tree mask"})
                                         for v, label in COMPOSITIONS.items()], [("Val RMSE (m)", "rmse")])


def refiner_cells(start: str | None, sources) -> dict[str, list[Cell]]:
    """Each refiner slice's cells. The paper's "Raw PRO" and "α, β" rows are counterparts of the raw and
    calibrated rows only where the refiners start from Depth Pro (``start``, a PAPER_MODELS name); "DA2-ft" of
    every ``ft:`` source."""
    pro = PAPER_MODELS.get(start or "") == "PRO"
    src = {"raw": ["raw"] if pro else [], "calibrated": ["calibrated"] if pro else [],
           "ft": [s for s in sources if s.startswith("ft:")]}
    rf = [("Val RMSE (m)", "rmse"), ("Best epoch", "best_epoch")]
    on = {"pairs": 1, "fusion": "on"}
    r7 = [("dino", "rgb", None, "RGB only | —"), ("dino", "rgbd", "raw", "RGB + D sidebr. | Raw PRO"),
          ("dino", "rgbd", "ft", "RGB + D sidebr. | DA2-ft"), ("cnn", "depth", "raw", "D only | Raw PRO"),
          ("cnn", "rgbd", "raw", "RGB + D | Raw PRO"), ("cnn", "rgbd", "ft", "RGB + D | DA2-ft")]
    inputs = [(f"{ENCODERS[m][0]} | {label}", {"model": m, "inputs": i, **on, **({"source": x} if k else {})})
              for m, i, k, label in r7 for x in (src[k] if k else [None])]
    r8 = [(k, calib, f, "pro") for k, calib in (("raw", "raw PRO"), ("calibrated", "α, β")) for f in ("on", "off")]
    r8.append(("ft", "—", "off", "DA2-ft"))
    fusion = [(f"{ENCODERS[m][1]} | {c} | {f} | {dep}", {"model": m, "inputs": "rgbd", "pairs": 1, "fusion": f,
                                                          "source": x})
              for m in ENCODERS for k, c, f, dep in r8 for x in src[k]]
    pairs = [Cell("15", f"{p} | {2 * p}", f"{ENCODERS[m][1]} {col}", "SPUR",
                  (("model", m), ("inputs", "rgbd"), ("fusion", "on"), ("pairs", p), ("source", x)), ours)
             for p in (1, 2, 3, 4) for m in ENCODERS for x in src["ft"]
             for col, ours in (("RMSE (m)", "rmse"), ("Best ep.", "best_epoch"))]
    best = [("DINOv2 (frozen) | DA2-ft | on", {"model": "dino"}), ("CNN (scratch) | DA2-ft | off", {"model": "cnn"})]
    return {"refiner_inputs": [c for d, t in (("TRUNK", "7"), ("SPUR", "13"))
                               for c in _cells(t, d, inputs, [("Val RMSE (m)", "rmse")])],
            "calib_fusion": [c for d, t in (("TRUNK", "8"), ("SPUR", "14")) for c in _cells(t, d, fusion, rf)],
            "stereo_pairs": pairs,
            "best_refiners": _cells("16", "TRUNK", best, rf)}


def _grid_cells(cuts: dict) -> list[Cell]:
    """The refiner grid's: its slices' cells, the calibration × fusion table's first (it has best epochs)."""
    return cuts["calib_fusion"] + cuts["refiner_inputs"] + cuts["stereo_pairs"]


#: Table 1's rows are SPUR's (Table 12's mode D, Table 15's refiners): the stages they summarise.
STAGE_CELLS = [Cell("1", row, "RMSE", "SPUR", (("stage", stage),), "rmse") for stage, row in (
    ("fine-tuned (composition)", "DA2-ft single-view | Full-tree depth"),
    ("refined (cnn)", "CNN RGB+D refinement | DA2-ft depth, 4 pairs"),
    ("refined (dino)", "DINO RGB+D refinement | DA2-ft depth, 3 pairs"),
    ("fine-tuned", "SPUR anchor loss | Box as scale anchor"))]


def _models_note() -> str:
    return "paper rows by model name: " + ", ".join(f"{m} = {label}" for m, label in PAPER_MODELS.items())


def _refine_start(rec) -> str | None:
    rf = getattr(rec, "refine", None)
    return (getattr(rf, "input", "") or (rec.models[0].name if rec.models else None)) if rf else None


def specs(rec, steps) -> list[Spec]:
    """The spec of every study table the steps have runs for (the refiner slices and the stages table are
    made from the tables these give: :func:`build_tables`)."""
    models = {m.name: m for m in rec.models}
    note = seed_note(rec)

    def model_weights(names):
        return "; ".join(f"{n}: {models[n].source}" for n in names), any(not models[n].pretrained for n in names)

    out = []
    sweeps = _sets(steps, "sweep")
    if sweeps:
        w, np_ = model_weights(sorted({s.meta["model"] for s in sweeps}))
        out.append(Spec(
            "calibration", "Calibration by model and stage (validation RMSE over the mask, m)", ["2", "9"], sweeps,
            lambda s: SweepBest.read(s.outputs[0]), [("dataset", "dataset"), ("model", "model")],
            [("uncalibrated RMSE/img", "uncal", lambda r: r.stat(lambda d: d.uncalibrated_val_rmse_per_image)),
             ("calibrated RMSE/img", "cal", lambda r: r.stat(lambda d: d.calibrated_val_rmse_per_image)),
             ("best preprocessing RMSE/img", "best", lambda r: r.stat(lambda d: d.best.val_rmse_per_image)),
             ("best (pooled)", "best_pooled", lambda r: r.stat(lambda d: d.best.val_rmse_pooled)),
             ("space", "space", lambda r: r.each(lambda d: d.best.space)),
             ("val frames", "frames", lambda r: r.each(lambda d: d.val_frames)),
             ("val pixels", "pixels", lambda r: r.each(lambda d: d.best.val_pixels)),
             ("invalid px", "invalid", lambda r: sum(d.best.val_invalid_pixels for d in r.docs))],
            weights=w, not_pretrained=np_,
            notes=[note, "RMSE per image then averaged (the headline); pooled in its own column; "
                   "invalid pixels scored at the 1 mm floor",
                   "uncalibrated RMSE only for metric sets: a relative or disparity set has no metres before its"
                   " α, β fit, so its uncalibrated cell is empty (the paper gives Uncal. values for DA3 Relative"
                   " and PRO without saying how their unitless output was put in metres)", _models_note()],
            cells=calibration_cells()))

    evs = [s for s in _sets(steps, "eval") if s.meta.get("set", "").endswith("_cal") or "_cal_s" in s.meta.get("set", "")]
    if evs:
        w, np_ = model_weights(sorted({s.meta["model"] for s in evs}))
        out.append(Spec(
            "calibration_eval", "Calibrated models by mask (eval, validation split)", CALIBRATION_EVAL_PAPER, evs,
            lambda s: EvalReport.read(s.outputs[0]), [("dataset", "dataset"), ("model", "model"), ("mask", "mask")],
            _eval_columns(), weights=w, not_pretrained=np_,
            notes=[note, "cut-point RMSE: the depth error at the pixel of each visible spur cut point of"
                   " the seed's validation frames (what a pruning cutter is placed by; — without pruning"
                   " ground truth)", _models_note() + "; compared on TRUNK's trunk and SPUR's tree mask"],
            cells=calibration_eval_cells()))

    anchors = _sets(steps, "anchor")
    if anchors:
        w, np_ = model_weights(sorted({s.meta["model"] for s in anchors}))

        def strategies(r: Runs):
            """One row per strategy (of the first seed's sweep; a strategy another seed lacks is None there),
            then the λ-merge at each seed's own best λ (the paper's "λ -merge") where every seed has one."""
            out = [({"strategy": k}, Runs(r.steps, [d.strategies.get(k) for d in r.docs], r.seeds, r))
                   for k in r.docs[0].strategies]
            if all(d.best_lambda is not None for d in r.docs):
                out.append(({"strategy": "best_lambda_merge"}, Runs(
                    r.steps, [d.strategies.get(f"lambda_{d.best_lambda:g}") for d in r.docs], r.seeds, r)))
            return out

        def per_strategy(get):
            return lambda r: r.stat(lambda g: None if g is None else get(g))

        out.append(Spec(
            "anchors", "Box-anchor strategies (validation RMSE over the mask, m)", ["3", "10"], anchors,
            lambda s: AnchorSweep.read(s.outputs[0]), [("dataset", "dataset"), ("model", "model")],
            [("RMSE/img", "rmse", per_strategy(lambda g: g.val_rmse_per_image)),
             ("RMSE pooled", "rmse_pooled", per_strategy(lambda g: g.val_rmse_pooled)),
             ("val pixels", "pixels", lambda r: sorted({g.val_pixels for g in r.docs if g})),
             ("best λ", "best_lambda", lambda r: sorted({str(d.best_lambda) for d in r.parent.docs}))],
            weights=w, not_pretrained=np_, split=strategies, fields=[("strategy", "strategy")],
            notes=[note, "best_lambda_merge: the λ-merge at each seed's best λ (its best λ column), the paper's"
                   " λ -merge", _models_note()], cells=anchor_cells()))

    trains = _sets(steps, "train")
    evals_ft = {(s.meta["run"], s.meta["mask"]): s for s in _sets(steps, "eval") if "run" in s.meta}
    for group, name, title, paper in (("mode", "box_modes", "Box-loss modes (fine-tuned DA2, validation)",
                                       ["6", "12"]),
                                      ("composition", "compositions", "Data compositions (fine-tuned DA2, validation)",
                                       ["4", "5", "11"])):
        runs_g = [s for s in trains if s.meta["group"] == group]
        if not runs_g:
            continue
        masks = [m for m in rec.calibration.eval_masks if any((s.meta["run"], m) in evals_ft for s in runs_g)]

        def evals(r: Runs, masks=masks):
            row, files, used = {}, [], []
            for m in masks:
                es = [evals_ft.get((s.meta["run"], m)) for s in r.steps]
                if all(es):
                    files += [e.outputs[0] for e in es]
                    used += es
                    row[f"eval_{m}"] = stat([EvalReport.read(e.outputs[0]).per_image.rmse for e in es], r.seeds)
            return row, files, used

        spec = Spec(name, title, paper, runs_g, lambda s: learners.finetune_result(s.meta["run"]),
                    [("dataset", "dataset"), ("variant", "variant"), ("Masking", "masking")],
                    _learner_columns("img") + [
                        ("best epochs", "best_epochs", lambda r: [d.best_epoch for d in r.docs]),
                        ("val frames", "frames", lambda r: r.each(lambda d: d.frames)),
                        ("val pixels", "pixels", lambda r: r.each(lambda d: d.pixels)),
                        ("invalid", "invalid", lambda r: sum(d.invalid for d in r.docs))],
                    seed=lambda seed: seed, weights=_init_weights(rec.finetune.init),
                    not_pretrained=rec.finetune.init == "tiny",
                    notes=["seeds: tree-split seeds (train --split-seed S): validation on each seed's own trees; "
                           "best epoch = the epoch selected by validation RMSE (0-based)",
                           "Masking: the training target (trunk, tree or all pixels: the paper's No mask); the"
                           " paper's tables are on TRUNK's trunk and SPUR's tree"
                           + ("; Table 4 = Table 5's trunk-mask rows" if group == "composition" else "")],
                    split=lambda r: [({"box_mode": r.meta["box_mode"], "camera_sets": r.meta["camera_sets"] or ["all"]},
                                      r)], fields=[("box mode", "box_mode"), ("camera sets", "camera_sets")],
                    extra=evals, extra_columns=[(f"{m} RMSE/img (eval)", f"eval_{m}") for m in masks],
                    cells=box_mode_cells() if group == "mode" else composition_cells())
        out.append(spec)

    refs = _sets(steps, "refine")
    if refs:
        starts = sorted({s.meta["input_set"] for s in refs})
        base_models = sorted({n for n in models if any(st == n or st.startswith(n + "_cal") for st in starts)})
        w, np_ = model_weights(base_models) if base_models else ("", False)
        dinos = sorted({d for d in (learners.refiner_encoder(s.meta["run"]) for s in refs) if d})
        if any(s.meta.get("source", "").startswith("ft:") for s in refs):
            w = "; ".join(x for x in (w, _init_weights(rec.finetune.init)) if x)
            np_ = np_ or rec.finetune.init == "tiny"
        notes = [f"input depth: {', '.join(starts)}; refiner seeds: tree-split seeds (--split-seed) and"
                 " initialisation (--seed)", "RMSE per view then averaged (the headline) and pooled, at the "
                 "working size against nearest-resized ground truth unless the config says full"]
        if "tiny" in dinos:
            notes.append(f"DINOv2: tiny random encoder — {NOT_PRETRAINED}")
            np_ = True
        if dinos:
            w = "; ".join(x for x in (w, "DINOv2: " + ", ".join(dinos)) if x)
        start = _refine_start(rec)
        if PAPER_MODELS.get(start or "") != "PRO":
            notes.append(f"raw and calibrated depth: no paper counterpart (the paper's refiners start from Depth Pro,"
                         f" [[models]] depth_pro; these from {start})")
        cells = _grid_cells(refiner_cells(start, sorted({s.meta.get("source", "calibrated") for s in refs})))
        spec = Spec("refiners", "Multi-view refiners (validation)", ["7", "8", "13", "14", "15", "16"], refs,
                    lambda s: learners.refiner_result(s.meta["run"]), [("dataset", "dataset"), ("config", "config")],
                    _learner_columns("view") + [
                        ("val views", "frames", lambda r: r.each(lambda d: d.frames)),
                        ("val pixels", "pixels", lambda r: r.each(lambda d: d.pixels)),
                        ("score at", "score_at", lambda r: r.each(lambda d: d.score_at))],
                    seed=lambda seed: seed, weights=w, not_pretrained=np_,
                    notes=notes + ["the whole grid; refiner_inputs, calib_fusion, stereo_pairs and best_refiners"
                                   " are its slices as the paper's tables cut it"],
                    split=lambda r: [({"model": r.meta["model"], "inputs": r.meta["inputs"],
                                       "source": r.meta.get("source", "calibrated"), "pairs": r.meta["pairs"],
                                       "fusion": "on" if r.meta["fusion"] else "off"}, r)],
                    fields=[("model", "model"), ("inputs", "inputs"), ("depth source", "source"), ("pairs", "pairs"),
                            ("fusion", "fusion")], cells=cells)
        out.append(spec)
    return out


def _table15(row) -> bool:
    """A refiner row of Table 15's population: RGB + D from a fine-tuned model's depth, fusion on."""
    return row["inputs"] == "rgbd" and str(row["source"]).startswith("ft:") and row["fusion"] == "on"


def _stages(rec, tabs: list[Table]) -> Table | None:
    """Table 1: the best of each stage, per dataset."""
    by = {t.name: t for t in tabs}
    rows = []
    for d in rec.datasets:
        def best_of(name, stage, which, metric="rmse", keep=lambda r: True):
            have = [r for r in (by[name].rows if name in by else [])
                    if r["dataset"] == d and r[metric]["mean"] is not None and keep(r)]
            if not have:
                return None
            r = min(have, key=lambda r: r[metric]["mean"])
            return {"stage": stage, "which": which(r), "rmse": r[metric], "selection": r.get("selection")}
        cands = []
        if "calibration" in by:
            for key, stage in (("uncal", "uncalibrated"), ("cal", "calibrated"), ("best", "best preprocessing")):
                cands.append(best_of("calibration", stage, lambda r: r["model"], key))
        cands.append(best_of("anchors", "box anchor", lambda r: f"{r['model']} {r['strategy']}"))
        # the paper's rows: its anchor loss (mode D, where it ran), DA2-ft, and each encoder's best RGB + D
        # refinement of the fine-tuned depth with fusion (Table 15's population, where the grid has it)
        modes = by["box_modes"].rows if "box_modes" in by else []
        anchor = any(r["variant"] == "anchor" and r["dataset"] == d for r in modes)
        cands.append(best_of("box_modes", "fine-tuned", lambda r: f"box mode {r['variant']}",
                             keep=lambda r: not anchor or r["variant"] == "anchor"))
        cands.append(best_of("compositions", "fine-tuned (composition)", lambda r: r["variant"]))
        refs = [r for r in (by["refiners"].rows if "refiners" in by else []) if r["dataset"] == d]
        for enc in sorted({r["model"] for r in refs}):
            t15 = [r for r in refs if r["model"] == enc and _table15(r)]
            cands.append(best_of("refiners", f"refined ({enc})", lambda r: r["config"],
                                 keep=lambda r, e=enc, t=bool(t15): r["model"] == e and (not t or _table15(r))))
        rows += [{"dataset": d, **c} for c in cands if c]
    if not rows:
        return None
    t = Table("stages", "RMSE by stage (the best of each stage, validation)",
              [("dataset", "dataset"), ("stage", "stage"), ("configuration", "which"), ("RMSE", "rmse")],
              paper=["1"], weights="; ".join(sorted({x.weights for x in tabs if x.weights})),
              not_pretrained=any(t.not_pretrained for t in tabs),
              notes=["stages differ in masks and scoring (calibration/anchors: the calibration mask; fine-tuning: the"
                     " training target; refiners: their target at the working size)", "as the paper's Table 1"
                     " (its rows are SPUR's): fine-tuned = the anchor loss (box mode anchor, Table 12's mode D),"
                     " fine-tuned (composition) = DA2-ft single-view (the best composition), refined = each"
                     " encoder's best RGB + D refinement of fine-tuned depth with fusion (Table 15's)",
                     seed_note(rec)])
    t.rows = rows
    t.sources = sorted({s for x in tabs for s in x.sources})
    t.selections = selections_of(rows)
    t.compare(STAGE_CELLS)
    return t


def build_tables(out, rec, steps) -> list[Table]:
    tabs = []
    for spec in specs(rec, steps):
        t = spec.build()
        tabs.append(t)
        if t.name == "refiners":
            cuts = refiner_cells(_refine_start(rec), sorted({r["source"] for r in t.rows}))
            for sl in refiner_slices(t):
                sl.compare(cuts[sl.name])
                tabs.append(sl)
    stages = _stages(rec, tabs)
    return tabs + ([stages] if stages else [])
