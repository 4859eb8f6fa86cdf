"""The study's steps: library calls with typed configurations, their outputs, dependencies and a cost estimate.

A step's ``job`` is the typed job its command runs too (:mod:`orchardgen.calib.run`,
:class:`orchardgen.depth.infer.PredictJob`, :mod:`orchardgen.study.learners`, :mod:`orchardgen.study.jobs`):
``job.run()`` (``job.run(resume=True)`` for a learner with a ``latest/`` checkpoint). Every step that reads
the trees draws them with the seed (``SplitDraw``); the fit and the anchor sweep take their preprocessing
from the sweep's ``best.json`` when they run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path

from orchardgen.calib import run as calib
from orchardgen.depth.infer import PredictJob
from orchardgen.splits import SplitDraw
from orchardgen.study import jobs, learners
from orchardgen.study.recipe import StudyRecipe


@dataclass
class Step:
    id: str
    kind: str  # stage | build | predict | import | sweep | fit | apply | eval | anchor | train | ft_predict | refine | rf_predict | tables
    job: object | None  # what runs: a typed job with run(); None for stage and tables (the runner's own)
    outputs: list[str]
    deps: list[str] = field(default_factory=list)
    cost_s: float = 1.0
    fresh: bool = False  # run in a fresh process (rendering)
    resume: str | None = None  # directory whose latest/ means "run(resume=True)"
    meta: dict = field(default_factory=dict)
    hash: str = ""

    def describe(self) -> str:
        if self.job is None:
            return f"({self.kind})"
        args = ", ".join(f"{k}={v!r}" for k, v in _fields(self.job).items() if k in ("recipe", "data", "pred", "name", "out")
                         and v is not None)
        return f"{type(self.job).__name__}({args})"


def _fields(job) -> dict:
    return {f.name: getattr(job, f.name) for f in dataclasses.fields(job)}


def _frames(data_dir: Path) -> int | None:
    try:
        return int(json.loads((data_dir / "dataset.json").read_text())["totals"]["frames"])
    except Exception:
        return None


def cover(sels) -> SplitDraw:
    """The frames that every selection of ``sels`` keeps (their materials, camera sets and views together;
    any selection of all frames: all): what a prediction set must hold for the steps that read it."""
    sels = list(sels)
    if not sels:
        return SplitDraw()

    def together(key):
        lists = [getattr(x, key) for x in sels]
        return None if any(not v for v in lists) else tuple(dict.fromkeys(v for vs in lists for v in vs))

    return SplitDraw(camera_sets=together("camera_sets"), materials=together("materials"), views=together("views"))


def plan(rec: StudyRecipe, out: str | Path) -> list[Step]:
    """Every step of the study, dependencies first."""
    out = Path(out).resolve()
    steps: list[Step] = []
    add = steps.append

    def draw(seed, sel) -> SplitDraw:
        return sel.draw(seed, rec.split_trees, rec.val_fraction)

    def scoring(seed, sel) -> calib.Scoring:
        return calib.Scoring(split=draw(seed, sel))

    def reads(seed, sel, views="all", **more) -> dict:
        """What a step that reads frames puts in its meta: the draw it reads (``reads``: the dry run counts its
        frames) and its selection as a line (the tables group by it)."""
        return {"reads": {"draw": draw(seed, sel), "views": views}, "selection": sel.describe(), **more}

    def tag(seed):
        return f"s{seed}"

    data: dict[str, Path] = {}
    for label, spec in rec.datasets.items():
        d = out / "data" / label
        data[label] = d
        if spec.recipe is not None:
            add(Step(f"build:{label}", "build", jobs.BuildJob(rec.path(spec.recipe), str(d), spec.jobs),
                     [str(d / "dataset.json")], fresh=True, cost_s=600, meta={"dataset": label}))
        else:
            add(Step(f"stage:{label}", "stage", None, [str(d / "dataset.json")], cost_s=0.1,
                     meta={"dataset": label, "source": rec.path(spec.path)}))
    first = {label: steps[i].id for i, label in enumerate(rec.datasets)}

    def masks_of(label):
        given = rec.datasets[label].masks
        return [m for m in rec.calibration.eval_masks if given is None or m in given]

    def fcount(label):
        spec = rec.datasets[label]
        n = _frames(Path(rec.path(spec.path))) if spec.path else None
        return n or 100

    # ---- predictions and calibration, per dataset and model
    c, a = rec.calibration, rec.anchor
    sel_c, sel_a = rec.selection("calibration"), rec.selection("anchor")
    grid = dict(winsor=calib.pairs(c.winsor, "calibration.winsor"),
                erosion=calib.numbers(c.erosion, "calibration.erosion", int, calib.MAX_EROSION),
                min_gt_std=calib.numbers(c.min_gt_std, "calibration.min_gt_std"),
                spaces=calib.spaces(c.spaces, "calibration.spaces"))
    lambdas = calib.numbers(a.lambdas, "anchor.lambdas")
    cal_sets: dict[tuple, tuple[str, str]] = {}  # (dataset, model, seed) -> (set name, apply step id)
    need_pred = set()
    if c.enabled:
        need_pred |= set(c.datasets)
    if a.enabled:
        need_pred |= set(a.datasets)
    if rec.refine.enabled:
        need_pred |= set(rec.refine.datasets)
    rf_model_sources = rec.refine.enabled and any(src in ("raw", "calibrated") for src in rec.refine.all_sources())
    for label in rec.datasets:
        if label not in need_pred:
            continue
        d, ds = data[label], str(data[label])
        n = fcount(label)
        # the model predicts the frames its readers select: calibration, anchors, refiners from its maps
        readers = [sel for sel, on in ((sel_c, c.enabled and label in c.datasets),
                                       (sel_a, a.enabled and label in a.datasets),
                                       (rec.selection("refine"), rf_model_sources and label in rec.refine.datasets))
                   if on]
        pdraw = cover(readers)
        for m in rec.models:
            pid = f"predict:{label}:{m.name}"
            pset = str(d / "predictions" / m.name / "predictions.json")
            meta = {"dataset": label, "model": m.name}
            pmeta = {**meta, "selection": pdraw.selection()}  # what it predicts (the steps below: their own)
            if m.imported is not None:
                add(Step(pid, "import", jobs.ImportJob(ds, m.name, rec.path(m.imported), m.pattern, m.kind, m.scale),
                         [pset], [first[label]], cost_s=0.05 * n, meta={**meta, "selection": "all frames"}))
            else:
                if m.predictor is not None:
                    job = PredictJob(ds, m.name, predictor=m.predictor, split_draw=pdraw)
                elif m.weights == "tiny":
                    job = PredictJob(ds, m.name, predictor="da2-tiny", input_size=m.input_size, split_draw=pdraw)
                else:
                    job = PredictJob(ds, m.name, weights=rec.path(m.weights), input_size=m.input_size,
                                     checkpoint_kind=m.checkpoint_kind, split_draw=pdraw)
                per = 0.01 if m.predictor else 0.5 * (m.input_size / 518) ** 2 + 0.2
                add(Step(pid, "predict", job, [pset], [first[label]], cost_s=per * n, meta=pmeta))
            calibrated = c.enabled and label in c.datasets
            anchored = a.enabled and label in a.datasets
            if not (calibrated or anchored):
                continue
            target = rec.datasets[label].target  # fitted on (eval scores each of masks_of)
            for seed in rec.seeds:
                base = out / "calib" / label / m.name / tag(seed)
                sm = {**meta, "seed": seed, **reads(seed, sel_c, target=target)}
                sid = f"sweep:{label}:{m.name}:{tag(seed)}"
                best = str(base / "sweep" / "best.json")
                add(Step(sid, "sweep", calib.SweepJob(ds, m.name, str(base / "sweep"), target, **grid,
                                                      scoring=scoring(seed, sel_c)),
                         [best, str(base / "sweep" / "sweep.csv")], [pid], cost_s=0.2 * n, meta=sm))
                if calibrated:
                    fid = f"fit:{label}:{m.name}:{tag(seed)}"
                    cpath = str(base / "calib.json")
                    add(Step(fid, "fit", calib.FitJob(ds, m.name, cpath, target, best=best,
                                                      scoring=scoring(seed, sel_c)),
                             [cpath], [sid], cost_s=0.1 * n, meta=sm))
                    cal = f"{m.name}_cal_s{seed}"
                    aid = f"apply:{label}:{m.name}:{tag(seed)}"
                    add(Step(aid, "apply", calib.ApplyJob(ds, cpath, m.name, cal),
                             [str(d / "predictions" / cal / "predictions.json")], [fid], cost_s=0.05 * n, meta=sm))
                    cal_sets[(label, m.name, seed)] = (cal, aid)
                    for mask in masks_of(label):
                        ep = str(base / f"eval_val_{mask}.json")
                        add(Step(f"eval:{label}:{cal}:{mask}", "eval",
                                 calib.EvalJob(ds, cal, ep, mask=mask, plots=False, scoring=scoring(seed, sel_c)),
                                 [ep], [aid], cost_s=0.05 * n, meta={**sm, "mask": mask, "set": cal}))
                if anchored:
                    apath = str(base / "anchor.json")
                    add(Step(f"anchor:{label}:{m.name}:{tag(seed)}", "anchor",
                             calib.AnchorJob(ds, m.name, apath, best=best, box_depth=a.box_depth, lambdas=lambdas,
                                             scoring=scoring(seed, sel_a)),
                             [apath], [sid], cost_s=0.2 * n, meta={**sm, **reads(seed, sel_a, target=target)}))

    # ---- fine-tuning per box-loss mode and composition, per seed
    ft = rec.finetune
    if ft.enabled:
        tiny = ft.init == "tiny"
        sizes = {"epochs": ft.epochs, "patience": ft.patience, "size": ft.size, "batch_size": ft.batch_size,
                 "max_steps_per_epoch": ft.max_steps_per_epoch, "lr": ft.lr}
        for label in ft.datasets:
            d, ds = data[label], str(data[label])
            n = fcount(label)
            for v, seed in itertools.product(rec.finetune_variants(label), rec.seeds):
                group, vname, bm, sel, target = v.group, v.name, v.box_mode, v.select, v.target
                run = out / "finetune" / label / f"{group}_{vname}" / f"s{seed}"
                target = target or rec.datasets[label].target
                tid = f"train:{label}:{group}_{vname}:s{seed}"
                cfg = learners.finetune_config(ft.config and rec.path(ft.config), seed=seed, box_mode=bm, select=sel,
                                               target=target, init_tiny=tiny, split=draw(seed, sel), overrides=sizes)
                meta = {"dataset": label, "group": group, "variant": vname, "box_mode": bm,
                        "camera_sets": list(sel.camera_sets) or None, "seed": seed, "init": ft.init, "run": str(run),
                        "masking": "none" if target == "all" else "target",
                        **reads(seed, sel, cfg.views, target=target)}
                add(Step(tid, "train", learners.FineTuneJob(ds, str(run), cfg, None if tiny else rec.path(ft.init)),
                         [str(run / "summary.json"), str(run / "best")], [first[label]],
                         cost_s=(20 if tiny else 600) + 0.05 * n * (ft.epochs or 3), resume=str(run), meta=meta))
                name = f"ft_{group}_{vname}_s{seed}"
                predict = "all" if vname in rec.refine.ft_variants() else ft.predict
                if predict == "none":
                    continue
                # predict="all": every frame of the run's selection and, for a refiners' source, theirs (the
                # seed's validation trees are not the manifest's); eval scores the seed's validation frames
                job = PredictJob(ds, name, run_dir=str(run), input_size=ft.input_size,
                                 **({"split": "val", "split_draw": draw(seed, sel)} if predict == "val" else
                                    {"split_draw": cover([sel] + ([rec.selection("refine")]
                                                                  if vname in rec.refine.ft_variants() else []))}))
                pid = f"ft_predict:{label}:{group}_{vname}:s{seed}"
                add(Step(pid, "ft_predict", job, [str(d / "predictions" / name / "predictions.json")], [tid],
                         cost_s=0.3 * n, meta={**meta, "set": name}))
                for mask in masks_of(label):
                    jp = str(run / f"eval_val_{mask}.json")
                    add(Step(f"eval:{label}:{name}:{mask}", "eval",
                             calib.EvalJob(ds, name, jp, mask=mask, plots=False, scoring=scoring(seed, sel)),
                             [jp], [pid], cost_s=0.05 * n, meta={**meta, "mask": mask, "set": name}))

    # ---- refiner grid, per seed
    rf = rec.refine

    def refine_input(label, start, source, seed):
        """The prediction set a refiner of ``source`` starts from, and the step that makes it."""
        v = rf.variant_of(source)
        if v is not None:
            group = "mode" if v in ft.box_modes else "composition"
            return f"ft_{group}_{v}_s{seed}", f"ft_predict:{label}:{group}_{v}:s{seed}"
        if source == "calibrated":
            return cal_sets[(label, start, seed)]
        return start, f"predict:{label}:{start}"

    if rf.enabled:
        sel_r = rec.selection("refine")
        start = rf.input or rec.models[0].name
        config = rf.config and rec.path(rf.config)
        dino = rf.dino if rf.dino in (None, "tiny") else rec.path(rf.dino)
        for label in rf.datasets:
            d, ds = data[label], str(data[label])
            n = fcount(label)
            for r in rf.runs(label):
                cname = r.name
                for seed in rec.seeds:
                    src, dep = refine_input(label, start, r.reads, seed)
                    run = out / "refine" / label / cname / f"s{seed}"
                    cfg = learners.refiner_config(config, src, {
                        "model": r.model, "inputs": r.inputs, "pairs": r.pairs, "fusion": r.fusion, "seed": seed,
                        "epochs": rf.epochs, "size": rf.size, "base": rf.base, "levels": rf.levels, "dino": dino,
                        "target": rf.target or rec.datasets[label].target})
                    meta = {"dataset": label, "config": cname, "model": r.model, "inputs": r.inputs,
                            "pairs": r.pairs, "fusion": r.fusion, "seed": seed, "source": r.source, "input_set": src,
                            "run": str(run), "dino": rf.dino or ("tiny" if r.model == "dino" else None),
                            **reads(seed, sel_r, target=cfg.target)}
                    rid = f"refine:{label}:{cname}:s{seed}"
                    add(Step(rid, "refine", learners.RefineJob(ds, str(run), cfg, draw(seed, sel_r)),
                             [str(run / "summary.json"), str(run / "best")],
                             [dep], cost_s=15 + 0.1 * n * (rf.epochs or 5), resume=str(run), meta=meta))
                    name = f"rf_{cname}_s{seed}"
                    add(Step(f"rf_predict:{label}:{cname}:s{seed}", "rf_predict",
                             learners.RefinePredictJob(str(run), ds, name, "val", draw(seed, sel_r)),
                             [str(d / "predictions" / name / "predictions.json")], [rid], cost_s=5 + 0.05 * n,
                             meta={**meta, "set": name}))

    add(Step("tables", "tables", None, [str(out / "tables" / "index.json"), str(out / "report.html")],
             [s.id for s in steps], cost_s=5))
    _hash(steps)
    return steps


def _hash(steps: list[Step]) -> None:
    """Each step's hash: its job (type and settings), outputs and its dependencies' hashes."""
    by_id = {}
    for s in steps:
        job = None if s.job is None else {"type": type(s.job).__name__, **dataclasses.asdict(s.job)}
        body = json.dumps({"id": s.id, "job": job, "outputs": s.outputs, "source": s.meta.get("source"),
                           "deps": [by_id[d].hash for d in s.deps]}, sort_keys=True, default=str)
        s.hash = hashlib.sha256(body.encode()).hexdigest()
        by_id[s.id] = s
