"""The paper study's frames per table and seed (App. B), counted by `orchardgen study run --dry-run` from PLANNED
datasets (datasets/paper_*.toml planned, nothing rendered), and the recipe's selection keys as the steps carry
them (meta selection / target: what the tables group by)."""

import re
from dataclasses import replace

import pytest

from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from tests.helpers import ROOT


@pytest.fixture(scope="module")
def paper_dry(tmp_path_factory):
    """studies/paper.toml over the paper's two datasets as planned (10 of the recipes' generated trees: the
    trees of one seed), its weights stand-in files: the dry run's output."""
    from click.testing import CliRunner

    from orchardgen.cli import cli

    tmp = tmp_path_factory.mktemp("paper_dry")
    for label in ("trunk", "spur"):
        r = drecipes.load(ROOT / "datasets" / f"paper_{label}.toml")
        r.generate = [replace(g, count=10) for g in r.generate]
        plan, trees = plans.resolve(r)
        plans.write_plan(plan, tmp / f"paper_{label}", trees)
    (tmp / "w" / "dinov2-large").mkdir(parents=True)
    (tmp / "w" / "depth_anything_v2_vitl.pth").write_bytes(b"")
    text = (ROOT / "studies" / "paper.toml").read_text()
    text = text.replace('"../data/', f'"{tmp}/').replace('"../weights/', f'"{tmp}/w/').replace('"../', f'"{ROOT}/')
    (tmp / "paper.toml").write_text(text)
    res = CliRunner().invoke(cli, ["study", "run", str(tmp / "paper.toml"), "--out", str(tmp / "out"), "--dry-run"],
                             prog_name="orchardgen")
    assert res.exit_code == 0, res.output
    assert not (tmp / "out").exists()
    return res.output


def _rows(output):
    """(paper tables, table, dataset, variant) → (train, val, the rest of the line)."""
    out = {}
    for line in output.splitlines():
        m = re.match(r"^  Table (\S+(?:, \S+)*)\s+(calibration|anchors|compositions|box modes|refiners)\s+(\S+)\s+"
                     r"(.+?)\s+(\d+) / (\d+)  \((.*)\)$", line)
        if m:
            out[(m[1], m[2], m[3], m[4])] = (int(m[5]), int(m[6]), m[7])
    return out


def test_paper_dry_run_counts_app_b(paper_dry):
    rows = _rows(paper_dry)
    # App. B: 432 training and 108 validation frames per composition and box mode (8 + 2 trees x 54 rigs, one
    # view each, l or r), bark_brown_02 only; both halves (TRUNK Tables 4-6, SPUR 11-12), TRUNK's compositions
    # with and without mask (Table 5), SPUR's on the tree only (Table 11)
    for label, comp, modes in (("TRUNK", "4, 5", "6"), ("SPUR", "11", "12")):
        ft = {k: v for k, v in rows.items() if k[2] == label and k[1] in ("compositions", "box modes")}
        comps = {"half_and_half", "box_only", "cam_only"}
        assert {k[3] for k in ft if k[1] == "compositions"} == (
            comps | {f"{c}_all" for c in comps} if label == "TRUNK" else comps)
        assert {k[3] for k in ft if k[1] == "box modes"} == {"none", "union", "weighted", "balanced", "anchor"}
        assert {k[0] for k in ft if k[1] == "compositions"} == {comp}
        assert {k[0] for k in ft if k[1] == "box modes"} == {modes}
        for (_, table, _, variant), (train, val, how) in ft.items():
            assert (train, val) == (432, 108), (label, variant)
            assert how.startswith("bark_brown_02 · ") and "views l,r · one view per rig" in how
            assert how.endswith("mask all" if variant.endswith("_all") else
                                "mask trunk" if label == "TRUNK" else "mask tree")
        # the box-loss runs read the box family only
        assert "box_cam, box_ref ·" in ft[(modes, "box modes", label, "anchor")][2]
        # calibration and anchors: box_cam l/r, bark_brown_02 (96 frames per tree: 768 + 192)
        for table in ("calibration", "anchors"):
            (key, (train, val, how)), = [(k, v) for k, v in rows.items() if k[1] == table and k[2] == label]
            assert (train, val) == (768, 192) and how.startswith("bark_brown_02 · box_cam · views l,r")
        # refiners: the tables' configurations (Tables 7-8 / 13-14 at 1 pair, SPUR's Table 15 at 2-4 pairs too)
        # on the box family's l/r views (108 per tree)
        (key, (train, val, how)), = [(k, v) for k, v in rows.items() if k[1] == "refiners" and k[2] == label]
        assert (train, val) == (864, 216) and key[3] == f"{14 if label == 'TRUNK' else 20} configurations"
    assert len(rows) == (2 + 6 + 5 + 1) + (2 + 3 + 5 + 1)


def test_paper_refiner_grids_are_the_paper_tables_cells():
    """Every refiner configuration studies/paper.toml runs is a cell of the paper's Tables 7-8 and 13-16, and
    every such cell has its configuration (the refiners' raw and α, β rows taken as Depth Pro's); an RGB-only
    refiner runs once, not once per depth source."""
    from orchardgen.study import recipe as recipes
    from orchardgen.study.specs import refiner_cells

    rec = recipes.load(ROOT / "studies" / "paper.toml")
    cuts = refiner_cells("depth_pro", rec.refine.all_sources())
    cells = [c for cs in cuts.values() for c in cs]
    for label in ("TRUNK", "SPUR"):
        runs = rec.refine.runs(label)
        assert len({r.name for r in runs}) == len(runs) == (14 if label == "TRUNK" else 20)
        keys = [{"model": r.model, "inputs": r.inputs, "pairs": r.pairs, "fusion": "on" if r.fusion else "off",
                 "source": r.source} for r in runs]
        mine = [c for c in cells if c.dataset == label]
        for c in mine:
            assert any(all(k[n] == v for n, v in c.keys) for k in keys), (label, c.table, c.row)
        for k in keys:
            assert any(all(k[n] == v for n, v in c.keys) for c in mine), (label, k)
        assert [(r.source, r.reads) for r in runs if r.inputs == "rgb"] == [("—", "raw")]


def test_counts_come_from_the_plan(tmp_path):
    """The same selection on the planned dataset, without the material: four barks, four times the frames."""
    from orchardgen.dataset import reader
    from orchardgen.splits import SplitDraw
    from orchardgen.study.counts import frames_read

    r = drecipes.load(ROOT / "datasets" / "paper_spur.toml")
    r.generate = [replace(g, count=10) for g in r.generate]
    ds = reader.planned(plans.resolve(r)[0])
    draw = SplitDraw(0, 10, 0.2, ("box_ref", "cam[0:8]"), ("bark_brown_02",), ("l", "r"))
    assert frames_read(ds, {"draw": draw, "views": "one-per-rig"}) == {"train": 432, "val": 108}
    assert frames_read(ds, {"draw": replace(draw, materials=None), "views": "one-per-rig"}) == \
        {"train": 4 * 432, "val": 4 * 108}
    assert frames_read(ds, {"draw": replace(draw, views=None), "views": "all"}) == {"train": 3 * 432, "val": 3 * 108}


def test_steps_carry_selection_and_target(tmp_path):
    """Every step that reads frames says its selection; every fine-tuning step its target (trunk, tree, all)."""
    from orchardgen.study import recipe as recipes
    from orchardgen.study.steps import plan

    rec = recipes.load(ROOT / "studies" / "small.toml")
    steps = plan(rec, tmp_path / "out")
    reading = [s for s in steps if s.kind in ("sweep", "fit", "eval", "anchor", "train", "refine")]
    assert reading and all(isinstance(s.meta["selection"], str) and s.meta["selection"] for s in reading)
    trains = [s for s in steps if s.kind == "train"]
    assert {(s.meta["dataset"], s.meta["target"]) for s in trains} == {
        ("TRUNK", "trunk"), ("TRUNK", "all"), ("SPUR", "tree")}  # "No mask": TRUNK's compositions only
    assert {s.job.config.lr for s in trains} == {1e-3}  # [finetune] lr over the config's 5e-6
    for s in trains:
        assert s.job.config.target == s.meta["target"]
        assert s.meta["target"] == "all" or s.job.config.box_mode != "none" or s.meta["group"] == "composition" \
            or s.meta["variant"] == "none"
    sweeps = [s for s in steps if s.kind == "sweep"]
    assert {(s.meta["dataset"], s.job.mask) for s in sweeps} == {("TRUNK", "trunk"), ("SPUR", "tree")}
    refs = [s for s in steps if s.kind == "refine"]
    assert {(s.meta["dataset"], s.job.config.target) for s in refs} == {("TRUNK", "trunk"), ("SPUR", "tree")}
    # the recipe's [calibration.select] reaches the sweep's reader; the others read [select]
    c = rec.selection("calibration")
    assert all(s.job.scoring.split.camera_sets == (tuple(c.camera_sets) or None) for s in sweeps)
    assert all(s.job.split.views == (tuple(rec.select.views) or None) for s in refs)


# ---------------------------------------------------------------------- the scale model against the paper's recipe

#: keys the scale model may set where the paper's recipe keeps its configuration files' values (sizes and
#: the schedule that goes with them: epochs, steps, the learning rate of a few steps of a tiny random model)
SIZES = {"finetune.epochs", "finetune.patience", "finetune.size", "finetune.batch_size",
         "finetune.max_steps_per_epoch", "finetune.lr", "finetune.input_size", "models[0].input_size", "refine.epochs", "refine.size",
         "refine.base", "refine.levels"}
#: keys whose values differ (paths, weights and the names given to them, the recipe's own name, tree counts)
PATHS = {"name", "split_trees", "datasets.TRUNK.path", "datasets.SPUR.path", "datasets.TRUNK.recipe",
         "datasets.SPUR.recipe", "datasets.TRUNK.jobs", "datasets.SPUR.jobs", "models[0].name",
         "models[0].weights", "models[0].checkpoint_kind", "finetune.init", "refine.input", "refine.dino"}
#: lists the scale model may shorten (fewer seeds, fewer stereo pairs): a non-empty part of the paper's
COUNTS = {"seeds", "refine.grids[stereo_pairs].pairs"}


def _flat(doc, prefix=""):
    out = {}
    for k, v in doc.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                out.update(_flat(x, f"{key}[{x['name'] if key.endswith(('compositions', 'grids')) else i}]."))
        else:
            out[key] = v
    return out


def test_small_study_is_the_paper_study_at_small_sizes():
    import tomllib

    paper, small = (_flat(tomllib.loads((ROOT / "studies" / f"{n}.toml").read_text())) for n in ("paper", "small"))
    only = (set(paper) ^ set(small)) - SIZES - PATHS
    assert not only, f"keys in one recipe only: {sorted(only)}"
    for k in sorted(set(paper) & set(small)):
        if k in PATHS or k in SIZES:
            continue
        if k in COUNTS:
            assert small[k] and set(small[k]) <= set(paper[k]), k
        else:
            assert small[k] == paper[k], (k, small[k], paper[k])
    assert small["models[0].weights"] == "tiny" and small["refine.dino"] == "tiny"
