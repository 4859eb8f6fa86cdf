"""The study recipe (``orchardgen.study/1``): datasets, models, seeds and the grids of each table."""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, replace
from pathlib import Path

from orchardgen.config import Table, check_schema, fill, opt
from orchardgen.errors import InputError
from orchardgen.splits import SplitDraw, describe

SCHEMA = "orchardgen.study/1"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
BOX_MODES = ("none", "union", "weighted", "balanced", "anchor")
TARGETS = ("trunk", "tree")  # a dataset's mask: fitted, trained and selected on
REFINER_MODELS, REFINER_INPUTS = ("cnn", "dino"), ("rgbd", "rgb", "depth")


def _names(values, t: Table, key: str) -> None:
    for v in values:
        if not _NAME.match(v):
            t.fail(key, f"{v!r} is not a name (letters, digits, '_', '.', '-')")


@dataclass(frozen=True)
class Select:
    """A frame selection (``[select]``, ``[calibration.select]``, …): each list empty = every one."""

    materials: list[str] = opt([], doc="bark materials (App. B: bark_brown_02)")
    camera_sets: list[str] = opt([], doc="camera sets, with position ranges (cam[0:4])")
    views: list[str] = opt([], doc="rig members (l, r, c; App. B: l and r, no centre)")

    def config_check(self, t: Table):
        _names(self.materials, t, "materials")
        _names(self.views, t, "views")

    def draw(self, seed: int | None, split_trees: int | None, val_fraction: float | None) -> SplitDraw:
        """The trees of ``seed`` and this selection, as every reader takes them."""
        return SplitDraw(seed, split_trees, val_fraction, tuple(self.camera_sets) or None,
                         tuple(self.materials) or None, tuple(self.views) or None)

    def describe(self) -> str:
        return describe(self.materials, self.camera_sets, self.views)


@dataclass(frozen=True)
class DatasetSpec:
    path: str | None = opt(None, doc="a built dataset directory (its predictions go to the study, not into it)")
    recipe: str | None = opt(None, doc="a dataset recipe, built into OUT/data/<label> (a fresh process)")
    jobs: int = opt(1, lo=1, hi=256, doc="dataset build --jobs")
    masks: list[str] | None = opt(None, choices=("trunk", "tree", "spur", "branch", "box"),
                                  doc="masks eval scores on this dataset (default: calibration.eval_masks); "
                                      "a trunk-only dataset has no spur or branch pixels")
    target: str = opt("trunk", choices=TARGETS, doc="the mask the study fits, trains and selects on (TRUNK: trunk;"
                      " SPUR: tree, the paper's SPUR 'trunk mask' being the whole tree)")

    def config_check(self, t: Table):
        if (self.path is None) == (self.recipe is None):
            t.fail("path", "give exactly one of path and recipe")


@dataclass(frozen=True)
class ModelSpec:
    name: str = opt(doc="prediction set name")
    weights: str | None = opt(None, doc="tiny (a small random DA2, NOT PRETRAINED) or a local DA2 directory / .pth")
    predictor: str | None = opt(None, doc="a built-in predictor (test-relative, test-luma: NOT PRETRAINED)")
    imported: str | None = opt(None, key="import", doc="a folder of predictions made elsewhere (DA3, Depth Pro)")
    kind: str = opt("relative", choices=("metric", "relative", "disparity"), doc="kind of an imported set")
    pattern: str = opt("{frame_id}.npy", doc="file pattern of an imported set")
    scale: float | None = opt(None, lo=0, lo_open=True, doc="metres per unit of 16-bit PNG imports")
    input_size: int = opt(518, lo=14, hi=4096)
    checkpoint_kind: str | None = opt(None, choices=("auto", "metric", "relative"))

    def config_check(self, t: Table):
        _names([self.name], t, "name")
        given = [k for k in ("weights", "predictor", "imported") if getattr(self, k) is not None]
        if len(given) != 1:
            t.fail("name", f"model {self.name!r}: give exactly one of weights, predictor and import")

    @property
    def pretrained(self) -> bool:
        return self.imported is not None or (self.weights is not None and self.weights != "tiny")

    @property
    def source(self) -> str:
        if self.weights is not None:
            return "tiny (random DA2)" if self.weights == "tiny" else f"weights {self.weights}"
        if self.predictor is not None:
            return f"predictor {self.predictor}"
        return f"imported from {self.imported}"


@dataclass(frozen=True)
class Calibration:
    enabled: bool = opt(True)
    datasets: list[str] = opt(["TRUNK", "SPUR"])
    select: Select | None = opt(None, doc="the frames calibrated on (default: the recipe's [select])")
    winsor: str = opt("0,100;1,99;2,98;3,97;5,95;10,90")
    erosion: str = opt("0,1,2,3,5,10")
    min_gt_std: str = opt("0,0.02,0.05,0.10,0.25")
    spaces: str = opt("depth,inverse")
    eval_masks: list[str] = opt(["trunk", "tree", "spur"], choices=("trunk", "tree", "spur", "branch", "box"))


@dataclass(frozen=True)
class Anchor:
    enabled: bool = opt(True)
    datasets: list[str] = opt(["TRUNK", "SPUR"])
    lambdas: str = opt("0,1e-5,1e-4,0.005,0.05,0.1,0.25,1,2")
    box_depth: str = opt("gt", choices=("gt", "geometry"))
    select: Select | None = opt(None, doc="the frames the anchors are swept on (default: the recipe's [select])")


@dataclass(frozen=True)
class Composition:
    name: str = opt()
    camera_sets: list[str] = opt(min_len=1)
    box_mode: str = opt("none", choices=BOX_MODES)
    materials: list[str] | None = opt(None, doc="default: [finetune.select]'s, else [select]'s")
    views: list[str] | None = opt(None, doc="default: [finetune.select]'s, else [select]'s")
    target: str | None = opt(None, choices=(*TARGETS, "all"), doc="trained on (all: every pixel with GT, 'No"
                             " mask'); default: the dataset's target, and all too on a [finetune] no_mask"
                             " dataset")

    def config_check(self, t: Table):
        _names(self.materials or [], t, "materials")
        _names(self.views or [], t, "views")


@dataclass(frozen=True)
class Finetune:
    enabled: bool = opt(True)
    datasets: list[str] = opt(["SPUR"])
    config: str | None = opt(None, doc="base training configuration (relative to the recipe; default: the built-in"
                                       " values, those configs/train_default.toml documents)")
    init: str = opt("tiny", doc="tiny (random, NOT PRETRAINED) or a DA2 directory / .pth (make study WEIGHTS=)")
    box_modes: list[str] = opt(["none", "union", "weighted", "balanced", "anchor"], choices=BOX_MODES)
    compositions: tuple[Composition, ...] = opt(())
    select: Select | None = opt(None, doc="the box-mode runs' frames and the compositions' materials and views"
                                " (default: the recipe's [select])")
    no_mask: list[str] = opt([], doc="datasets whose compositions are also trained on every pixel with GT, as"
                             " variant <name>_all (Table 5's 'No mask' rows: the paper's TRUNK only)")
    epochs: int | None = opt(None, lo=1)
    patience: int | None = opt(None, lo=0)
    size: int | None = opt(None, lo=14)
    batch_size: int | None = opt(None, lo=1)
    max_steps_per_epoch: int | None = opt(None, lo=0)
    lr: float | None = opt(None, lo=0, lo_open=True, doc="encoder learning rate (default: the config's; a few"
                           " steps of a tiny random DA2 need more than the paper's 5e-6 to move at all)")
    input_size: int = opt(518, lo=14, hi=4096, doc="predict's input size for the fine-tuned models")
    predict: str = opt("all", choices=("all", "val", "none"), doc="frames the fine-tuned models predict (a variant"
                       " that [refine] sources name as ft:VARIANT always predicts all: the refiners train on it)")


@dataclass(frozen=True)
class RefineGrid:
    """One table's refiner configurations (``[[refine.grids]]``): the product of its axes, each defaulting to
    [refine]'s; the study runs the union of its grids' configurations, each once."""

    name: str = opt(doc="what the grid is for (e.g. the paper table it serves)")
    datasets: list[str] | None = opt(None, doc="default: [refine] datasets")
    models: list[str] | None = opt(None, choices=REFINER_MODELS)
    inputs: list[str] | None = opt(None, choices=REFINER_INPUTS)
    pairs: list[int] | None = opt(None, lo=1, hi=4)
    fusion: list[bool] | None = opt(None)
    sources: list[str] | None = opt(None)

    def config_check(self, t: Table):
        _names([self.name], t, "name")


@dataclass(frozen=True)
class RefinerRun:
    """One refiner configuration of a dataset: ``source`` is its depth source (``—`` for RGB only), ``reads``
    the source whose prediction set it reads (RGB only: its grid's first; the depth is not an input)."""

    source: str
    model: str
    inputs: str
    pairs: int
    fusion: bool
    reads: str

    @property
    def name(self) -> str:
        src = "" if self.inputs == "rgb" else self.source.replace(":", "-") + "_"
        return f"{src}{self.model}_{self.inputs}_p{self.pairs}_{'fusion' if self.fusion else 'nofusion'}"


@dataclass(frozen=True)
class Refine:
    enabled: bool = opt(True)
    datasets: list[str] = opt(["SPUR"])
    input: str = opt("", doc="prediction set the refiners start from (default: the first model, calibrated)")
    config: str | None = opt(None, doc="a refiner configuration (relative to the recipe)")
    models: list[str] = opt(["cnn"], choices=REFINER_MODELS)
    inputs: list[str] = opt(["rgbd"], choices=REFINER_INPUTS)
    pairs: list[int] = opt([1], lo=1, hi=4)
    fusion: list[bool] = opt([True])
    sources: list[str] = opt(["calibrated"], doc="depth the refiners start from (the paper's 'depth source' and"
                             " 'calib' axes): raw (the input model's own maps), calibrated (its α, β fit applied),"
                             " ft:VARIANT (a fine-tuned model: a box mode or composition of [finetune], <name>_all"
                             " for its no-mask run; it then predicts every frame)")
    grids: tuple[RefineGrid, ...] = opt((), doc="the tables' grids (default: one, the product of the axes above)")
    epochs: int | None = opt(None, lo=1)
    size: str | None = opt(None)
    base: int | None = opt(None, lo=1, hi=1024, doc="channels of the first U-Net level (default: the config's)")
    levels: int | None = opt(None, lo=1, hi=8, doc="U-Net levels (default: the config's)")
    dino: str | None = opt(None)
    target: str | None = opt(None, choices=("trunk", "tree", "spur"), doc="default: the dataset's target")
    select: Select | None = opt(None, doc="the frames the refiners train and score on (default: the recipe's"
                                " [select])")

    def variant_of(self, source: str) -> str | None:
        """The fine-tuning variant a ``ft:VARIANT`` source names, else None."""
        return source[3:] if source.startswith("ft:") else None

    def _grids(self) -> tuple[RefineGrid, ...]:
        return self.grids or (RefineGrid("grid"),)

    def all_sources(self) -> list[str]:
        """Every depth source a grid names, in order."""
        return list(dict.fromkeys(s for g in self._grids() for s in (g.sources or self.sources)))

    def runs(self, dataset: str) -> list[RefinerRun]:
        """The refiner configurations of ``dataset``: its grids' union, in order, each once (an RGB-only refiner
        once per model, pairs and fusion: it has no depth source)."""
        out: dict[str, RefinerRun] = {}
        for g in self._grids():
            if dataset not in (g.datasets or self.datasets):
                continue
            sources = g.sources or self.sources
            for model, inputs, pairs, fusion in itertools.product(g.models or self.models, g.inputs or self.inputs,
                                                                  g.pairs or self.pairs, g.fusion or self.fusion):
                for src in sources[:1] if inputs == "rgb" else sources:
                    run = RefinerRun("—" if inputs == "rgb" else src, model, inputs, pairs, fusion, src)
                    out.setdefault(run.name, run)
        return list(out.values())

    def ft_variants(self) -> set[str]:
        """The fine-tuning variants the refiners start from (they predict every frame)."""
        return {v for v in map(self.variant_of, self.all_sources()) if v} if self.enabled else set()


@dataclass(frozen=True)
class Variant:
    """One fine-tuning run per seed: ``group`` mode or composition, its ``name`` (also its prediction sets' and
    a refiner source's ``ft:NAME``), box mode, frames and training target (None: the dataset's)."""

    group: str
    name: str
    box_mode: str
    select: Select
    target: str | None


@dataclass(frozen=True)
class StudyRecipe:
    name: str = opt("study")
    seeds: list[int] = opt([0, 1, 2, 3, 4], lo=0, min_len=1)
    split_trees: int | None = opt(None, lo=2)
    val_fraction: float | None = opt(None, lo=0, hi=1, lo_open=True)
    datasets: dict[str, DatasetSpec] = opt({})
    select: Select = opt(Select(), doc="every step's frames unless the step has its own [STEP.select]")
    models: tuple[ModelSpec, ...] = opt(())
    calibration: Calibration = opt(Calibration())
    anchor: Anchor = opt(Anchor())
    finetune: Finetune = opt(Finetune())
    refine: Refine = opt(Refine())
    folder: str = opt("", toml=False)  # the recipe's folder: relative paths start there

    def config_check(self, t: Table):
        if not self.datasets:
            t.fail("datasets", "name at least one dataset ([datasets.TRUNK], [datasets.SPUR])")
        _names(list(self.datasets), t, "datasets")
        names = [m.name for m in self.models]
        if len(set(names)) != len(names):
            t.fail("models", f"model names repeat: {names}")
        if len(set(self.seeds)) != len(self.seeds):
            t.fail("seeds", f"seeds repeat: {self.seeds}")
        fixed = {}
        for sec in ("calibration", "anchor", "finetune", "refine"):
            part = getattr(self, sec)
            if "datasets" not in (t.data.get(sec) or {}):  # the default names both: keep those this recipe has
                part = replace(part, datasets=[d for d in part.datasets if d in self.datasets]
                               or [next(iter(self.datasets))])
                fixed[sec] = part
            for d in part.datasets:
                if part.enabled and d not in self.datasets:
                    t.fail(f"{sec}.datasets", f"{d!r} is not one of the datasets {sorted(self.datasets)}")
        if (self.calibration.enabled or self.anchor.enabled) and not self.models:
            t.fail("models", "calibration and anchors need at least one [[models]]")
        comps = [c.name for c in self.finetune.compositions]
        _names(comps, t, "finetune.compositions")
        if len(set(comps)) != len(comps):
            t.fail("finetune.compositions", f"names repeat: {comps}")
        ft = fixed.get("finetune", self.finetune)
        for d in ft.no_mask:
            if ft.enabled and d not in ft.datasets:
                t.fail("finetune.no_mask", f"{d!r} is not one of the [finetune] datasets {ft.datasets}")
        rf = fixed.get("refine", self.refine)
        grids = [g.name for g in rf.grids]
        if len(set(grids)) != len(grids):
            t.fail("refine.grids", f"names repeat: {grids}")
        for g in rf.grids:
            for d in g.datasets or []:
                if rf.enabled and d not in rf.datasets:
                    t.fail(f"refine.grids.{g.name}.datasets", f"{d!r} is not one of the [refine] datasets"
                           f" {rf.datasets}")
        if self.refine.enabled and self.refine.input and self.refine.input not in names:
            t.fail("refine.input", f"{self.refine.input!r} is not one of the models {names}")
        if self.refine.enabled and not self.refine.input and not self.models:
            t.fail("refine.input", "the refiners need a model to start from")
        if self.refine.enabled:
            self._check_sources(t, comps, fixed)
        return replace(self, **fixed) if fixed else None

    def _check_sources(self, t: Table, comps: list[str], fixed: dict) -> None:
        rf, ft, cal = (fixed.get(k, getattr(self, k)) for k in ("refine", "finetune", "calibration"))
        for key, srcs in [("refine.sources", rf.sources)] + [(f"refine.grids.{g.name}.sources", g.sources)
                                                            for g in rf.grids if g.sources is not None]:
            if not srcs or len(set(srcs)) != len(srcs):
                t.fail(key, f"name each source once, at least one: {srcs}")
        for src in rf.all_sources():
            v = rf.variant_of(src)
            if v is None:
                if src not in ("raw", "calibrated"):
                    t.fail("refine.sources", f"{src!r}: one of raw, calibrated, ft:VARIANT")
                missing = [d for d in rf.datasets if d not in cal.datasets]
                if src == "calibrated" and (not cal.enabled or missing):
                    t.fail("refine.sources", "'calibrated' needs [calibration] enabled on the refiners' datasets"
                           + (f" (not on {missing})" if cal.enabled else ""))
                continue
            if not ft.enabled:
                t.fail("refine.sources", f"{src!r} needs [finetune] enabled")
            users = [d for d in rf.datasets if any(r.reads == src for r in rf.runs(d))]
            missing = [d for d in users if d not in ft.datasets]
            if missing:
                t.fail("refine.sources", f"{src!r}: datasets {missing} are not fine-tuned ([finetune] datasets)")
            for d in users:
                names = [x.name for x in self.finetune_variants(d, ft)]
                if v not in names:
                    t.fail("refine.sources", f"{src!r}: {v!r} is not a fine-tuning variant of {d}: {names}")

    def finetune_variants(self, dataset: str, ft: Finetune | None = None) -> list[Variant]:
        """The fine-tuning runs of ``dataset`` per seed: each box mode, and each composition on the dataset's
        target and, on a ``no_mask`` dataset, on every pixel with GT (``<name>_all``); a composition's own
        ``target`` replaces both."""
        ft = ft or self.finetune
        sel = ft.select or self.select
        out = [Variant("mode", bm, bm, sel, None) for bm in ft.box_modes]
        for c in ft.compositions:
            comp = Select(sel.materials if c.materials is None else c.materials, list(c.camera_sets),
                          sel.views if c.views is None else c.views)
            targets = [c.target] if c.target else [None] + (["all"] if dataset in ft.no_mask else [])
            out += [Variant("composition", c.name + ("_all" if t == "all" else ""), c.box_mode, comp, t)
                    for t in targets]
        return out

    def selection(self, step: str) -> Select:
        """The frames ``step`` (calibration, anchor, finetune, refine) reads: its own [STEP.select], else [select]."""
        return getattr(self, step).select or self.select

    def path(self, p: str) -> str:
        """A recipe path: absolute, or relative to the recipe's folder."""
        q = Path(p).expanduser()
        return str(q if q.is_absolute() else (Path(self.folder) / q).resolve())


def load(path, *, weights: str | None = None, seeds: list[int] | None = None) -> StudyRecipe:
    """Read a study recipe; ``weights`` (``make study WEIGHTS=dir``) replaces ``finetune.init`` and every
    model whose weights are ``tiny``; ``seeds`` replaces the seeds."""
    t = Table.load(path)
    check_schema(t, SCHEMA)
    rec = fill(StudyRecipe, t)
    t.done()
    rec = replace(rec, folder=str(Path(path).resolve().parent))
    if weights:
        w = str(Path(weights).expanduser().resolve())
        if not Path(w).exists():
            raise InputError(f"--weights: {weights}: no such file or directory")
        rec = replace(rec, finetune=replace(rec.finetune, init=w),
                      models=tuple(replace(m, weights=w) if m.weights == "tiny" else m for m in rec.models))
    if seeds is not None:
        if not seeds or len(set(seeds)) != len(seeds) or any(int(x) < 0 for x in seeds):
            raise InputError(f"--seeds: must be distinct whole numbers >= 0, at least one, got {list(seeds)}")
        rec = replace(rec, seeds=list(seeds))
    return rec
