"""The calibration stages as library calls: one typed job per command (``calibrate sweep``, ``calibrate fit``,
``predictions calibrate``, ``calibrate anchors``, ``predictions eval``), run by the CLI and by the study alike.

Each job is a dataclass of typed settings (the options' grammar parsed by :func:`pairs` and :func:`numbers`);
its ``run()`` checks what it reads, does the work and writes its outputs through their documents
(:mod:`orchardgen.documents`), returning the document written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from orchardgen.documents.anchors import AnchorSweep
from orchardgen.documents.calibration import Calibration
from orchardgen.documents.evaluation import EvalReport
from orchardgen.documents.parts import MAX_EROSION, SPACES, Preprocessing
from orchardgen.documents.sweep import SweepBest
from orchardgen.errors import InputError
from orchardgen.splits import SplitDraw

PAPER_WINSOR = ((0.0, 100.0), (1.0, 99.0), (2.0, 98.0), (3.0, 97.0), (5.0, 95.0), (10.0, 90.0))


def pairs(text: str, what: str) -> tuple[tuple[float, float], ...]:
    """'0,100;1,99' → ((0, 100), (1, 99)): winsorisation pairs LO,HI with 0 <= LO < HI <= 100."""
    try:
        out = tuple(tuple(float(v) for v in part.split(",")) for part in text.split(";") if part.strip())
    except ValueError:
        raise InputError(f"{what}: must look like '0,100;1,99', got {text!r}") from None
    if not out or any(len(p) != 2 or not (0 <= p[0] < p[1] <= 100) for p in out):
        raise InputError(f"{what}: each pair must be LO,HI with 0 <= LO < HI <= 100, got {text!r}")
    return out


def numbers(text: str, what: str, cast=float, hi=None) -> tuple:
    """'0,1e-5,2' → (0.0, 1e-05, 2.0): finite numbers >= 0 (and <= ``hi``), at least one."""
    try:
        out = tuple(cast(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InputError(f"{what}: must be a comma-separated list of numbers, got {text!r}") from None
    if not out:
        raise InputError(f"{what}: must list at least one number, got {text!r}")
    for v in out:
        if not (math.isfinite(v) and v >= 0 and (hi is None or v <= hi)):
            raise InputError(f"{what}: every value must be a finite number >= 0"
                             + (f" and <= {hi}" if hi is not None else "") + f", got {v!r}")
    return out


def spaces(text: str, what: str = "--spaces") -> tuple[str, ...]:
    sp = tuple(s.strip() for s in text.split(",") if s.strip())
    if not sp or any(s not in SPACES for s in sp):
        raise InputError(f"{what}: must be depth and/or inverse, got {text!r}")
    return sp


@dataclass(frozen=True)
class Scoring:
    """Where the frames come from and how invalid depths are scored."""

    floor: float = 1e-3
    depth_kind: str | None = None
    train_split: str = "train"
    val_split: str = "val"
    jobs: int = 1
    split: SplitDraw = field(default_factory=SplitDraw)


def _spec(mask: str, space: str, pre: Preprocessing, s: Scoring):
    from orchardgen.calib.data import Preprocess
    from orchardgen.calib.fit import FitSpec

    return FitSpec(mask=mask, space=space, pre=Preprocess(tuple(pre.winsor), pre.erosion, pre.min_gt_std),
                   train_split=s.train_split, floor=s.floor, depth_kind=s.depth_kind)


def preprocessing(winsor: str, erosion: int, min_gt_std: float, what: str = "--winsor") -> Preprocessing:
    """The preprocessing of the options (``--winsor LO,HI``, ``--erosion``, ``--min-gt-std``), checked."""
    return Preprocessing(list(pairs(winsor, what)[0]), erosion, min_gt_std)


def from_best(best: SweepBest) -> tuple[str, Preprocessing]:
    """The space and preprocessing a sweep found best."""
    b = best.best
    return b.space, Preprocessing([b.winsor_lo, b.winsor_hi], b.erosion, b.min_gt_std)


# ---------------------------------------------------------------------------------------- calibrate sweep

@dataclass(frozen=True)
class SweepJob:
    data: str
    pred: str
    out: str  # folder: sweep.csv, best.json, summary.txt
    mask: str = "trunk"
    winsor: tuple[tuple[float, float], ...] = PAPER_WINSOR
    erosion: tuple[int, ...] = (0, 1, 2, 3, 5, 10)
    min_gt_std: tuple[float, ...] = (0.0, 0.02, 0.05, 0.10, 0.25)
    spaces: tuple[str, ...] = SPACES
    scoring: Scoring = field(default_factory=Scoring)

    def run(self) -> tuple[SweepBest, str, int]:
        """The best document, its Table-2 text and the number of configurations scored."""
        from orchardgen import atomic
        from orchardgen.calib import sweep as sw

        for e in self.erosion:
            if not 0 <= e <= MAX_EROSION:
                raise InputError(f"--erosion: every value must be in 0..{MAX_EROSION}, got {e}")
        s = self.scoring
        grid = sw.Grid(winsor=self.winsor, erosion=self.erosion, min_gt_std=self.min_gt_std, spaces=self.spaces)
        res = sw.sweep(self.data, self.pred, self.mask, grid, s.jobs, s.train_split, s.val_split, s.floor,
                       s.depth_kind, split_draw=s.split.to_dict())
        o = Path(self.out)
        best = SweepBest.of(res["summary"], str(o / "best.json"))
        text = sw.table2(best.to_json())
        atomic.write_text(o / "sweep.csv", sw.to_csv(res["rows"]))
        best.write(o / "best.json")
        atomic.write_text(o / "summary.txt", text)
        return best, text, len(res["rows"])


# ---------------------------------------------------------------------------------------- calibrate fit

@dataclass(frozen=True)
class FitJob:
    data: str
    pred: str
    out: str  # calib.json
    mask: str = "trunk"
    space: str = "depth"
    pre: Preprocessing = field(default_factory=lambda: Preprocessing([0.0, 100.0], 0, 0.0))
    best: str | None = None  # a sweep's best.json: its space and preprocessing replace space and pre
    scoring: Scoring = field(default_factory=Scoring)

    def run(self) -> Calibration:
        from orchardgen.calib.fit import fit

        space, pre = self.space, self.pre
        if self.best is not None:
            space, pre = from_best(SweepBest.read(self.best, "--best"))
        s = self.scoring
        doc = fit(self.data, self.pred, _spec(self.mask, space, pre, s), s.jobs, s.val_split,
                  split_draw=s.split.to_dict())
        cal = Calibration.of(doc, self.out)
        cal.write(self.out)
        return cal


# ---------------------------------------------------------------------------------- predictions calibrate

@dataclass(frozen=True)
class ApplyJob:
    data: str
    calib: str  # calib.json
    pred: str
    name: str
    granularity: str = "global"
    force: bool = False

    def run(self) -> dict:
        """The new prediction set's manifest."""
        from orchardgen.calib.fit import apply

        cal = Calibration.read(self.calib, "--calib")
        return apply(self.data, cal, self.pred, self.name, self.granularity, force=self.force,
                     where=f"--calib: {self.calib}")


# ------------------------------------------------------------------------------------ calibrate anchors

PAPER_LAMBDAS = (0.0, 1e-5, 1e-4, 0.005, 0.05, 0.1, 0.25, 1.0, 2.0)


@dataclass(frozen=True)
class AnchorJob:
    data: str
    pred: str
    out: str  # the JSON; its Table-3 text goes beside it (.txt)
    mask: str | None = None  # default: the --best sweep's, else trunk
    space: str = "depth"
    pre: Preprocessing = field(default_factory=lambda: Preprocessing([0.0, 100.0], 0, 0.0))
    best: str | None = None  # a sweep's best.json: its space, preprocessing and mask
    force: bool = False
    box_depth: str = "gt"
    lambdas: tuple[float, ...] = PAPER_LAMBDAS
    camera_sets: tuple[str, ...] = ()
    scoring: Scoring = field(default_factory=Scoring)

    def run(self) -> tuple[AnchorSweep, str]:
        from orchardgen import atomic
        from orchardgen.calib.anchor import anchor_sweep, table3
        from orchardgen.depth.provenance import check_provenance

        out = Path(self.out)
        if out.suffix.lower() == ".txt":
            raise InputError(f"--out: {out}: the summary goes beside it as .txt; name the JSON output *.json")
        if self.best and Path(self.best).exists() and out.exists() and Path(self.best).samefile(out):
            raise InputError(f"--out: {out} is the --best file it reads; choose another --out")
        mask, space, pre = self.mask, self.space, self.pre
        if self.best:
            best = SweepBest.read(self.best, "--best")
            check_provenance(best, self.data, self.pred, self.force, where=f"--best: {self.best}")
            mask = mask or best.mask
            space, pre = from_best(best)
        s = self.scoring
        doc = anchor_sweep(self.data, self.pred, _spec(mask or "trunk", space, pre, s), self.box_depth,
                           self.lambdas, set(self.camera_sets) or None, s.jobs, s.val_split,
                           split_draw=s.split.to_dict())
        if self.best:
            doc["best_from"] = str(self.best)
        res = AnchorSweep.of(doc, str(out))
        text = table3(res.to_json())
        res.write(out)
        atomic.write_text(out.with_suffix(".txt"), text)
        return res, text


# ---------------------------------------------------------------------------------------- eval

@dataclass(frozen=True)
class EvalJob:
    data: str
    pred: str
    out: str | None = None  # default DATA/predictions/PRED/eval_<split>[_s<SEED>]_<mask>[_vs_<AGAINST>].json
    against: str | None = None
    mask: str = "trunk"
    depth_range: tuple[float, float] = (0.01, 20.0)
    split: str = "val"
    plots: bool = True
    by: tuple[str, ...] = ()
    scoring: Scoring = field(default_factory=Scoring)

    def path(self) -> Path:
        from orchardgen import ids
        from orchardgen.depth.predictions import set_dir

        if self.out:
            return Path(self.out)
        # The default output is named after --split: a split name (a-z 0-9 _) cannot leave the set's folder.
        seed = self.scoring.split.split_seed
        stem = f"eval_{ids.check('split', self.split, '--split')}" + ("" if seed is None else f"_s{seed}")
        stem += f"_{self.mask}"
        if self.against:
            stem += f"_vs_{ids.check('set', self.against, '--against')}"
        return set_dir(self.data, self.pred, "--pred") / f"{stem}.json"

    def run(self) -> tuple[EvalReport, str, Path]:
        """The report, its text (the metrics table, and by part with ``by``) and where it was written."""
        from orchardgen.depth.evaluate import evaluate, table, write_plots

        path = self.path()
        s = self.scoring
        draw = s.split.to_dict()
        doc, pl = evaluate(self.data, self.pred, self.mask, tuple(self.depth_range), self.split, s.jobs, s.floor,
                           s.depth_kind, self.against, split_draw=draw)
        text = table(doc)
        if self.by:
            from orchardgen.dataset.select import seeded, split_entries
            from orchardgen.depth import by_part

            entries = split_entries(self.data, (self.split,), draw)[0][self.split] if seeded(draw) else None
            doc["pruning"] = by_part.score(self.data, self.pred, self.split, self.by, tuple(self.depth_range),
                                           s.floor, s.depth_kind, entries)
            text += by_part.table(doc["pruning"])
        if self.plots:
            doc["plots"] = write_plots(pl, str(path.with_suffix("")))
        rep = EvalReport.of(doc, str(path))
        rep.write(path)
        return rep, text, path
