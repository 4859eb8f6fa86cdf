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
from orchardgen.study.tables import CALIBRATION_EVAL_PAPER, NOT_PRETRAINED, Table, refiner_slices, stat


def _tag(seed):
    return "manifest" if seed is None else f"s{seed}"


@dataclass
class Runs:
    """The runs of one row: their steps, documents and seeds."""

    steps: list
    docs: list
    seeds: list
    parent: "Runs | None" = None  # the group a split row was cut from

    @property
    def meta(self) -> dict:
        return self.steps[0].meta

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

    def build(self) -> Table:
        t = Table(self.name, self.title, self.keys + self.fields + [("seeds", "seeds")]
                  + [(c, k) for c, k, _ in self.columns] + self.extra_columns, paper=self.paper,
                  weights=self.weights, not_pretrained=self.not_pretrained, notes=self.notes)
        for key in sorted({tuple(s.meta[k] for _, k in self.keys) for s in self.steps}):
            steps = [s for s in self.steps if tuple(s.meta[k] for _, k in self.keys) == key]
            runs = Runs(steps, [self.read(s) for s in steps], [self.seed(s.meta["seed"]) for s in steps])
            t.sources += [s.outputs[0] for s in steps]
            base = dict(zip((k for _, k in self.keys), key))
            for extra, part in (self.split(runs) if self.split else [({}, runs)]):
                row = {**base, **extra, "seeds": part.seeds, **{k: get(part) for _, k, get in self.columns}}
                if self.extra:
                    more, files = self.extra(part)
                    row.update(more)
                    t.sources += files
                t.rows.append(row)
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
                   "invalid pixels scored at the 1 mm floor"]))

    evs = [s for s in _sets(steps, "eval") if s.meta.get("set", "").endswith("_cal") or "_cal_s" in s.meta.get("set", "")]
    if evs:
        w, np_ = model_weights(sorted({s.meta["model"] for s in evs}))
        out.append(Spec(
            "calibration_eval", "Calibrated models by mask (eval, validation split)", CALIBRATION_EVAL_PAPER, evs,
            lambda s: EvalReport.read(s.outputs[0]), [("dataset", "dataset"), ("model", "model"), ("mask", "mask")],
            _eval_columns(), weights=w, not_pretrained=np_,
            notes=[note, "cut-point RMSE: the depth error at the pixel of each visible spur cut point of"
                   " the seed's validation frames (what a pruning cutter is placed by; — without pruning"
                   " ground truth)"]))

    anchors = _sets(steps, "anchor")
    if anchors:
        w, np_ = model_weights(sorted({s.meta["model"] for s in anchors}))

        def strategies(r: Runs):
            """One row per strategy (of the first seed's sweep; a strategy another seed lacks is None there)."""
            return [({"strategy": k}, Runs(r.steps, [d.strategies.get(k) for d in r.docs], r.seeds, r))
                    for k in r.docs[0].strategies]

        def per_strategy(get):
            return lambda r: r.stat(lambda g: None if g is None else get(g))

        out.append(Spec(
            "anchors", "Box-anchor strategies (validation RMSE over the mask, m)", ["3", "10"], anchors,
            lambda s: AnchorSweep.read(s.outputs[0]), [("dataset", "dataset"), ("model", "model")],
            [("RMSE/img", "rmse", per_strategy(lambda g: g.val_rmse_per_image)),
             ("RMSE pooled", "rmse_pooled", per_strategy(lambda g: g.val_rmse_pooled)),
             ("val pixels", "pixels", lambda r: sorted({g.val_pixels for g in r.docs if g})),
             ("best λ", "best_lambda", lambda r: sorted({str(d.best_lambda) for d in r.parent.docs}))],
            weights=w, not_pretrained=np_, notes=[note], split=strategies, fields=[("strategy", "strategy")]))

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
            row, files = {}, []
            for m in masks:
                es = [evals_ft.get((s.meta["run"], m)) for s in r.steps]
                if all(es):
                    files += [e.outputs[0] for e in es]
                    row[f"eval_{m}"] = stat([EvalReport.read(e.outputs[0]).per_image.rmse for e in es], r.seeds)
            return row, files

        spec = Spec(name, title, paper, runs_g, lambda s: learners.finetune_result(s.meta["run"]),
                    [("dataset", "dataset"), ("variant", "variant")],
                    _learner_columns("img") + [
                        ("best epochs", "best_epochs", lambda r: [d.best_epoch for d in r.docs]),
                        ("val frames", "frames", lambda r: r.each(lambda d: d.frames)),
                        ("val pixels", "pixels", lambda r: r.each(lambda d: d.pixels)),
                        ("invalid", "invalid", lambda r: sum(d.invalid for d in r.docs))],
                    seed=lambda seed: seed, weights=_init_weights(rec.finetune.init),
                    not_pretrained=rec.finetune.init == "tiny",
                    notes=["seeds: tree-split seeds (train --split-seed S): validation on each seed's own trees; "
                           "best epoch = the epoch selected by validation RMSE (0-based)"],
                    split=lambda r: [({"box_mode": r.meta["box_mode"], "camera_sets": r.meta["camera_sets"] or ["all"]},
                                      r)], fields=[("box mode", "box_mode"), ("camera sets", "camera_sets")],
                    extra=evals, extra_columns=[(f"{m} RMSE/img (eval)", f"eval_{m}") for m in masks])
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
                            ("fusion", "fusion")])
        out.append(spec)
    return out


def _stages(rec, tabs: list[Table]) -> Table | None:
    """Table 1: the best of each stage, per dataset."""
    by = {t.name: t for t in tabs}
    rows = []
    for d in rec.datasets:
        def best_of(name, stage, which, metric="rmse"):
            have = [r for r in (by[name].rows if name in by else []) if r["dataset"] == d and r[metric]["mean"] is not None]
            if not have:
                return None
            r = min(have, key=lambda r: r[metric]["mean"])
            return {"stage": stage, "which": which(r), "rmse": r[metric]}
        cands = []
        if "calibration" in by:
            for key, stage in (("uncal", "uncalibrated"), ("cal", "calibrated"), ("best", "best preprocessing")):
                cands.append(best_of("calibration", stage, lambda r: r["model"], key))
        cands.append(best_of("anchors", "box anchor", lambda r: f"{r['model']} {r['strategy']}"))
        cands.append(best_of("box_modes", "fine-tuned", lambda r: f"box mode {r['variant']}"))
        cands.append(best_of("compositions", "fine-tuned (composition)", lambda r: r["variant"]))
        cands.append(best_of("refiners", "refined", lambda r: r["config"]))
        rows += [{"dataset": d, **c} for c in cands if c]
    if not rows:
        return None
    t = Table("stages", "RMSE by stage (the best of each stage, validation)",
              [("dataset", "dataset"), ("stage", "stage"), ("configuration", "which"), ("RMSE", "rmse")],
              paper=["1"], weights="; ".join(sorted({x.weights for x in tabs if x.weights})),
              not_pretrained=any(t.not_pretrained for t in tabs),
              notes=["stages differ in masks and scoring (calibration/anchors: the calibration mask; fine-tuning: the"
                     " training target; refiners: their target at the working size)", seed_note(rec)])
    t.rows = rows
    t.sources = sorted({s for x in tabs for s in x.sources})
    return t


def build_tables(out, rec, steps) -> list[Table]:
    tabs = []
    for spec in specs(rec, steps):
        t = spec.build()
        tabs.append(t)
        if t.name == "refiners":
            tabs += refiner_slices(t)
    stages = _stages(rec, tabs)
    return tabs + ([stages] if stages else [])
