"""The study's tables beside the paper (orchardgen.study.paper, tables, specs): the paper's value and ours − paper
by each matched number, "—" where a row has none, the frame selection in every header, tables/index.json's made
and not-made paper tables with the reason, and a report that opens with Table 1's analogue. Fake runs: typed
documents written by hand, no rendering or training."""

import json
from types import SimpleNamespace

import pytest

from orchardgen.documents.sweep import SweepBest
from orchardgen.errors import InputError
from orchardgen.learn.run import RunSummary
from orchardgen.study import paper
from orchardgen.study.paper import Cell
from orchardgen.study.tables import Table, stat
from tests.helpers.documents import _sweep_best


# ---------------------------------------------------------------------------------------- the paper's values

@pytest.mark.parametrize("line, needle", [
    ("17,TRUNK,PRO,Base,0.1,", "line 3: table: '17' is not one of the paper's tables 1–16"),
    ("3,TRUNK,PRO,Median,0.1,", "line 3: column: 'Median' is not a column of table 3 (Base, Fix β, Fix α, λ -merge)"),
    ("3,SPUR,PRO,Base,0.1,", "line 3: dataset: table 3 is TRUNK, got 'SPUR'"),
    ("3,TRUNK,PRO,Base,n/a,", "line 3: mean: not a number: 'n/a'"),
    ("3,TRUNK,PRO,Base,0.1,x", "line 3: std: not a number: 'x'"),
    ("3,TRUNK,PRO,Fix α,0.3,0.1", "line 3: table 3, row 'PRO', column 'Fix α': given twice"),
    ("3,TRUNK,PRO,Base", "line 3: expected 6 fields, got 4"),
])
def test_paper_values_refuse_a_bad_line(tmp_path, line, needle):
    p = tmp_path / "values.csv"
    p.write_text("table,dataset,row,column,mean,std\n3,TRUNK,PRO,Fix α,0.271,0.146\n" + line + "\n")
    with pytest.raises(InputError) as e:
        paper.values(p)
    assert str(e.value) == f"{p}: {needle}"


def test_the_shipped_values_read_and_every_one_has_a_counterpart():
    from orchardgen.study import specs

    vals = paper.values()
    assert vals[("5", "Cam-only | No mask", "Best epoch")] == paper.Value("5", "Cam-only | No mask", "Best epoch",
                                                                          76.0, 2.0)
    assert vals[("1", "DA2-ft single-view | Full-tree depth", "RMSE")].std is None
    cells = (specs.calibration_cells() + specs.calibration_eval_cells() + specs.anchor_cells()
             + specs.box_mode_cells() + specs.composition_cells() + specs.STAGE_CELLS)
    cells += [c for v in specs.refiner_cells("depth_pro", ["raw", "calibrated", "ft:anchor"]).values() for c in v]
    used = {(c.table, c.row, c.column) for c in cells}
    assert used <= set(vals)  # every cell a mapping names is in the file
    # and every value of the paper stands beside one of ours, but Table 4's (Table 5's trunk-mask rows again)
    assert sorted(set(vals) - used) == [("4", x, "Val RMSE (m)") for x in ("Box-only", "Cam-only", "Half-and-half")]
    with pytest.raises(InputError, match=r"paper_values.csv: no value for table 3, row 'PRO', column 'Median' "
                                         r"\(the study table anchors compares with it\)"):
        paper.value(Cell("3", "PRO", "Median", "TRUNK", (), "rmse"), "the study table anchors")


# ---------------------------------------------------------------------------------------- one table

def _table():
    t = Table("anchors", "Box-anchor strategies", [("dataset", "dataset"), ("model", "model"),
                                                   ("strategy", "strategy"), ("RMSE/img", "rmse")],
              paper=["3", "10"], weights="w")
    t.rows = [{"dataset": "TRUNK", "model": "depth_pro", "strategy": "base", "rmse": stat([0.15, 0.17], [0, 1])},
              {"dataset": "TRUNK", "model": "tiny", "strategy": "base", "rmse": stat([0.5], [0])}]
    t.selections = ["TRUNK: bark_brown_02 · box_cam · l/r"]
    return t


def test_a_matched_row_shows_the_paper_and_the_difference_an_unmatched_one_a_dash():
    t = _table()
    t.compare([Cell("3", "PRO", "Base", "TRUNK", (("model", "depth_pro"), ("strategy", "base")), "rmse"),
               Cell("3", "PRO", "Fix β", "TRUNK", (("model", "depth_pro"), ("strategy", "base")), "rmse")])
    matched, other = t.rows
    assert matched["paper_rmse"] == {"mean": 0.143, "std": 0.016, "table": "3", "row": "PRO", "column": "Base"}
    assert matched["diff_rmse"] == pytest.approx(0.16 - 0.143)  # the first matching cell is the counterpart
    assert matched["paper_row"] == "Table 3: PRO" and other["paper_rmse"] is None and other["paper_row"] is None
    assert [c for c, _ in t.columns][-3:] == ["paper RMSE/img", "Δ RMSE/img", "paper row"]
    md = t.markdown().splitlines()
    assert "| TRUNK | depth_pro | base | 0.1600 ± 0.0141 | 0.1430 ± 0.0160 | +0.0170 | Table 3: PRO |" in md
    assert "| TRUNK | tiny | base | 0.5000 ± — | — | — | — |" in md
    assert "Frames: TRUNK: bark_brown_02 · box_cam · l/r  " in md
    assert any(line.startswith("Paper: the paper's value (mean ± std over its seeds) beside ours") for line in md)
    head, row1, row2 = t.csv().splitlines()
    assert head == ("dataset,model,strategy,rmse_mean,rmse_std,rmse_n,paper_rmse_mean,paper_rmse_std,diff_rmse,"
                    "paper_row")
    assert row1.endswith(f",0.143,0.016,{0.16 - 0.143!r},Table 3: PRO") and row2.endswith(",0.5,,1,,,,")
    doc = t.to_json()
    assert doc["compared"] == ["rmse"] and doc["selections"] == ["TRUNK: bark_brown_02 · box_cam · l/r"]


def test_a_table_without_counterparts_has_no_paper_columns():
    t = _table()
    t.compare([Cell("10", "PRO", "Base", "SPUR", (("model", "depth_pro"),), "rmse")])
    assert [k for _, k in t.columns] == ["dataset", "model", "strategy", "rmse"] and t.compared == []
    assert all("paper_row" not in r for r in t.rows) and "Paper:" not in t.markdown()


# ---------------------------------------------------------------------------------------- fake runs

def _run(tmp_path, name, rmse, best_epoch):
    d = tmp_path / "runs" / name
    d.mkdir(parents=True)
    val = {"val_rmse_per_image": rmse, "val_rmse_pooled": rmse, "val_abs_rel_per_image": 0.1, "val_frames": 4,
           "val_pixels": 100, "invalid_pixels": 0}
    RunSummary.of({"stage": "da2", "stopped": "finished", "step": 4, "epoch": 2, "select": "rmse",
                   "best_epoch": best_epoch, "best_value": rmse, "best_val": val,
                   "history": [{"epoch": 0, "val_rmse_per_image": rmse}], "trainable_parameters": 1,
                   "parameters": 1}).write(d / "summary.json")
    return str(d)


def _train(tmp_path, dataset, group, variant, seed, rmse, best_epoch, **meta):
    run = _run(tmp_path, f"{dataset}_{group}_{variant}_{meta.get('target', '')}_s{seed}", rmse, best_epoch)
    return SimpleNamespace(kind="train", id=f"train:{dataset}:{group}_{variant}:{meta.get('target')}:s{seed}",
                           job=None, outputs=[run + "/summary.json"],
                           meta={"dataset": dataset, "group": group, "variant": variant, "box_mode": "none",
                                 "camera_sets": None, "seed": seed, "init": "tiny", "run": run, **meta})


def _sweep(tmp_path, dataset, model, seed, uncal, cal, best):
    p = tmp_path / "calib" / dataset / model / f"s{seed}" / "best.json"
    p.parent.mkdir(parents=True)
    doc = _sweep_best(uncalibrated_val_rmse_per_image=uncal, calibrated_val_rmse_per_image=cal)
    doc["best"]["val_rmse_per_image"] = best
    SweepBest.of(doc).write(p)
    return SimpleNamespace(kind="sweep", id=f"sweep:{dataset}:{model}:s{seed}", job=None, outputs=[str(p)],
                           meta={"dataset": dataset, "model": model, "seed": seed,
                                 "selection": "bark_brown_02 · box_cam · l/r"})


def _recipe(**parts):
    models = [SimpleNamespace(name="depth_pro", source="imported from x", pretrained=True)]
    base = dict(name="fake", seeds=[0, 1], datasets=["TRUNK", "SPUR"], models=models,
                calibration=SimpleNamespace(enabled=True, datasets=["SPUR"], eval_masks=[]),
                anchor=SimpleNamespace(enabled=False, datasets=["TRUNK", "SPUR"]),
                finetune=SimpleNamespace(enabled=True, datasets=["SPUR"], init="tiny", compositions=(),
                                         box_modes=["anchor"]),
                refine=SimpleNamespace(enabled=False, datasets=["SPUR"], input=""))
    return SimpleNamespace(**{**base, **parts})


def test_compositions_by_masking_beside_table_5_with_their_selection(tmp_path):
    from orchardgen.study.specs import specs

    steps = [_train(tmp_path, "TRUNK", "composition", "box_only", s, r, e, target=t,
                    selection="bark_brown_02 · box_cam, box_ref · l/r")
             for s, (t, r, e) in enumerate([("trunk", 0.16, 50), ("trunk", 0.18, 60), ("all", 0.44, 70)])]
    steps.append(_train(tmp_path, "SPUR", "composition", "box_only", 0, 0.1, 3))  # no target, no selection
    rec = _recipe(finetune=SimpleNamespace(enabled=True, datasets=["TRUNK", "SPUR"], init="tiny",
                                           compositions=(1,), box_modes=[]))
    (spec,) = specs(rec, steps)
    t = spec.build()
    rows = {(r["dataset"], r["masking"]): r for r in t.rows}
    assert list(rows) == [("SPUR", "Tree mask"), ("TRUNK", "No mask"), ("TRUNK", "Trunk mask")]
    trunk, nomask, spur = rows["TRUNK", "Trunk mask"], rows["TRUNK", "No mask"], rows["SPUR", "Tree mask"]
    assert trunk["seeds"] == [0, 1] and trunk["rmse"]["mean"] == pytest.approx(0.17)
    assert trunk["paper_rmse"]["mean"] == 0.166 and trunk["diff_rmse"] == pytest.approx(0.17 - 0.166)
    assert trunk["paper_best_epoch"]["mean"] == 54.0 and trunk["diff_best_epoch"] == pytest.approx(1.0)
    assert trunk["paper_row"] == "Table 5: Box-only | Trunk mask"
    assert "| Table 5: Box-only \\| Trunk mask |" in t.markdown()  # a label's | does not split the cell
    assert nomask["paper_rmse"]["mean"] == 0.449 and nomask["paper_row"] == "Table 5: Box-only | No mask"
    # no target in the step or its job: the dataset's own (SPUR: the tree), compared with Table 11
    assert spur["paper_rmse"]["mean"] == 0.0972 and spur["paper_best_epoch"] is None
    md = t.markdown()
    assert "| dataset | variant | Masking | box mode |" in md
    assert "| TRUNK | box_only | No mask | none | all | 2 | 0.4400 ± — | 0.4490 ± 0.0040 | -0.0090 |" in md
    assert "| SPUR | box_only | Tree mask |" in md and "| — | — |" in md  # no paper best epoch in Table 11
    frames = "Frames: SPUR: all frames; TRUNK: bark_brown_02 · box_cam, box_ref · l/r"
    assert frames + "  " in md and t.to_json()["selections"] == frames[len("Frames: "):].split("; ")


def test_a_runs_own_target_when_the_step_names_none(tmp_path):
    from orchardgen.study.specs import step_meta

    s = _train(tmp_path, "SPUR", "mode", "anchor", 0, 0.1, 1)
    s.job = SimpleNamespace(config=SimpleNamespace(target="trunk"))  # today's small study: SPUR on the trunk
    m = step_meta(s)
    assert (m["target"], m["masking"], m["selection"]) == ("trunk", "Trunk mask", "all frames")
    s.meta["target"] = "all"
    assert step_meta(s)["masking"] == "No mask"


def test_index_report_and_headers_of_a_fake_study(tmp_path):
    from orchardgen.study.tables import write_all

    steps = [_sweep(tmp_path, "SPUR", "depth_pro", s, u, c, b)
             for s, (u, c, b) in enumerate([(1.8, 0.42, 0.2), (1.9, 0.44, 0.22)])]
    steps += [_train(tmp_path, "SPUR", "mode", "anchor", s, r, 5, target="tree") for s, r in ((0, 0.11), (1, 0.13))]
    # a lower box mode: Table 1's fine-tuned row is still the anchor loss
    steps += [_train(tmp_path, "SPUR", "mode", "balanced", s, r, 5, target="tree") for s, r in ((0, 0.05), (1, 0.06))]
    out = tmp_path / "study"
    write_all(out, _recipe(), steps)
    index = json.loads((out / "tables" / "index.json").read_text())["paper_tables"]
    assert index["9"] == {"table": "calibration", "analogue": "calibration", "dataset": "SPUR",
                          "what": "SPUR: RMSE by model and stage", "made": True, "reason": None, "compared_rows": 1}
    assert index["2"]["made"] is False and index["2"]["table"] is None
    assert index["2"]["reason"] == "no TRUNK rows: the recipe's [calibration] datasets are ['SPUR']"
    assert index["6"]["reason"] == "no TRUNK rows: the recipe's [finetune] datasets are ['SPUR']"
    assert index["12"]["made"] is True and index["12"]["compared_rows"] == 2
    assert index["10"]["reason"] == "no SPUR rows: the recipe's [anchor] is disabled"
    assert index["11"]["reason"] == "no SPUR rows: the recipe's [finetune] has no compositions"
    assert index["15"]["reason"] == "no SPUR rows: the recipe's [refine] is disabled"
    assert index["1"]["made"] is True and index["1"]["compared_rows"] == 1

    cal = json.loads((out / "tables" / "calibration.json").read_text())
    assert cal["selections"] == ["SPUR: bark_brown_02 · box_cam · l/r"]
    (row,) = cal["rows"]
    assert row["paper_cal"]["mean"] == 0.421 and row["diff_cal"] == pytest.approx(0.43 - 0.421)
    assert row["paper_uncal"] == {"mean": 1.801, "std": 0.13, "table": "9", "row": "PRO",
                                  "column": "Uncal. RMSE (m)"}
    assert "Frames: SPUR: bark_brown_02 · box_cam · l/r" in (out / "tables" / "calibration.md").read_text()
    assert "Frames: SPUR: all frames" in (out / "tables" / "box_modes.md").read_text()

    stages = {r["stage"]: r for r in json.loads((out / "tables" / "stages.json").read_text())["rows"]}
    assert stages["fine-tuned"]["paper_rmse"]["mean"] == 0.1136
    assert stages["fine-tuned"]["which"] == "box mode anchor" and stages["fine-tuned"]["rmse"]["mean"] == 0.12
    assert stages["fine-tuned"]["paper_row"] == "Table 1: SPUR anchor loss | Box as scale anchor"
    assert stages["calibrated"]["paper_row"] is None
    # the report opens with the stages table, the paper's Table 1 beside it
    html = (out / "report.html").read_text()
    first = html.index("<table")
    assert html.rindex("<h2>", 0, first) == html.index("<h2>RMSE by stage")
    assert html.index("<h3>The paper's Table 1 (004)</h3>") < html.index("<h2>", first)
    assert "<td>DINO RGB+D refinement | DA2-ft depth, 3 pairs</td><td>0.0445 ± 0.0057</td>" in html
    assert "<td>SPUR</td><td>calibrated</td><td>depth_pro</td><td>0.4300 ± 0.0141</td><td>—</td><td>—</td>" in html
    md = (out / "tables" / "report.md").read_text()
    assert md.index("# RMSE by stage") < md.index("The paper's Table 1 (004)") < md.index("# Calibration by model")


def _refine(tmp_path, dataset, model, inputs, source, pairs, fusion, seed, rmse, best_epoch):
    from orchardgen.learn.run import RunConfig

    cname = f"{source.replace(':', '-')}_{model}_{inputs}_p{pairs}_{'fusion' if fusion else 'nofusion'}"
    d = tmp_path / "refine" / dataset / cname / f"s{seed}"
    d.mkdir(parents=True)
    val = {"val_rmse_per_view": rmse, "val_rmse_pooled": rmse, "val_abs_rel_per_view": 0.1, "val_frames": 4,
           "val_pixels": 100}
    RunSummary.of({"stage": "refine", "stopped": "finished", "step": 4, "epoch": 2, "select": "rmse",
                   "best_epoch": best_epoch, "best_value": rmse, "best_val": val, "history": [],
                   "trainable_parameters": 1, "parameters": 1, "record": {"score_at": "working"}}).write(d / "summary.json")
    RunConfig("refine", {"model": model, "inputs": inputs, "dino": "/w/dinov2-large"}, "data").write(d / "run_config.json")
    return SimpleNamespace(kind="refine", id=f"refine:{dataset}:{cname}:s{seed}", job=None,
                           outputs=[str(d / "summary.json")],
                           meta={"dataset": dataset, "config": cname, "model": model, "inputs": inputs,
                                 "pairs": pairs, "fusion": fusion, "seed": seed, "source": source,
                                 "input_set": "depth_pro" if source == "raw" else "ft_mode_anchor_s0",
                                 "run": str(d), "dino": "/w/dinov2-large", "selection": "box_cam · l/r"})


def test_refiner_grid_and_slices_each_beside_their_own_paper_table(tmp_path):
    from orchardgen.study.specs import build_tables

    steps = [_refine(tmp_path, *a, seed=s, rmse=r, best_epoch=e) for a, runs in (
        (("SPUR", "cnn", "rgbd", "raw", 1, True), [(0.10, 50), (0.11, 52)]),
        (("SPUR", "dino", "rgbd", "ft:anchor", 3, True), [(0.05, 20), (0.04, 24)]),
        (("SPUR", "cnn", "rgbd", "ft:anchor", 4, True), [(0.06, 30), (0.06, 30)]),
        (("SPUR", "dino", "rgb", "—", 1, True), [(0.01, 5), (0.01, 5)]),  # lower, but not Table 1's kind
        (("TRUNK", "dino", "rgbd", "ft:anchor", 1, True), [(0.04, 19), (0.05, 21)])) for s, (r, e) in enumerate(runs)]
    models = [SimpleNamespace(name="depth_pro", source="imported from x", pretrained=True)]
    rec = _recipe(models=models, finetune=SimpleNamespace(init="/w/da2"),
                  refine=SimpleNamespace(enabled=True, datasets=["SPUR", "TRUNK"], input="depth_pro"))
    tabs = {t.name: t for t in build_tables(tmp_path, rec, steps)}

    def row(name, **keys):
        (r,) = [r for r in tabs[name].rows if all(r[k] == v for k, v in keys.items())]
        return r

    raw = dict(dataset="SPUR", model="cnn", source="raw")
    grid = row("refiners", **raw)  # the grid: Table 14 first (it has best epochs)
    assert grid["paper_row"] == "Table 14: CNN | raw PRO | on | pro"
    assert grid["paper_rmse"]["mean"] == 0.105 and grid["diff_rmse"] == pytest.approx(0.105 - 0.105)
    assert grid["paper_best_epoch"]["mean"] == 51.2 and grid["diff_best_epoch"] == pytest.approx(51 - 51.2)
    assert row("refiner_inputs", **raw)["paper_row"] == "Table 13: CNN (scratch) | RGB + D | Raw PRO"
    assert row("calib_fusion", **raw)["paper_row"] == "Table 14: CNN | raw PRO | on | pro"
    sp = row("stereo_pairs", dataset="SPUR", model="dino", pairs=3)
    assert sp["paper_row"] == "Table 15: 3 | 6" and sp["paper_rmse"]["column"] == "DINO RMSE (m)"
    assert sp["paper_rmse"]["mean"] == 0.0445 and sp["paper_best_epoch"]["mean"] == 22.8
    assert row("stereo_pairs", **raw)["paper_row"] is None  # Table 15 is DA2-ft depth only
    best = row("best_refiners", dataset="TRUNK", model="dino")
    assert best["paper_row"] == "Table 16: DINOv2 (frozen) | DA2-ft | on" and best["paper_rmse"]["mean"] == 0.0399
    assert row("best_refiners", dataset="SPUR", model="dino")["paper_row"] is None  # Table 16 is TRUNK's
    assert tabs["refiners"].selections == ["SPUR: box_cam · l/r", "TRUNK: box_cam · l/r"]
    stages = {(r["dataset"], r["stage"]): r for r in tabs["stages"].rows}
    assert stages["SPUR", "refined (dino)"]["paper_rmse"]["mean"] == 0.0445
    # Table 1's refined rows are RGB + D from fine-tuned depth with fusion: not the lower RGB-only run
    assert stages["SPUR", "refined (dino)"]["which"] == "ft-anchor_dino_rgbd_p3_fusion"
    assert stages["SPUR", "refined (cnn)"]["paper_row"] == "Table 1: CNN RGB+D refinement | DA2-ft depth, 4 pairs"
    assert stages["SPUR", "refined (cnn)"]["which"] == "ft-anchor_cnn_rgbd_p4_fusion"
    assert stages["TRUNK", "refined (dino)"]["paper_row"] is None

    # refiners that start from another model than Depth Pro: their raw rows have no paper counterpart
    rec = _recipe(models=[SimpleNamespace(name="da2_vitl", source="weights x", pretrained=True)],
                  finetune=SimpleNamespace(init="/w/da2"),
                  refine=SimpleNamespace(enabled=True, datasets=["SPUR", "TRUNK"], input="da2_vitl"))
    tabs = {t.name: t for t in build_tables(tmp_path, rec, steps)}
    assert row("refiners", **raw)["paper_row"] is None and row("refiner_inputs", **raw)["paper_row"] is None
    assert "raw and calibrated depth: no paper counterpart (the paper's refiners start from Depth Pro, [[models]]" \
           " depth_pro; these from da2_vitl)" in tabs["refiner_inputs"].markdown()
    assert row("refiners", dataset="SPUR", model="dino", inputs="rgbd")["paper_row"] == "Table 15: 3 | 6"
