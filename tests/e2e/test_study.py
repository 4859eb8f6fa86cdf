"""orchardgen study run: a two-seed micro study on the tiny dataset, its tables checked against the per-run JSONs,
and a SIGKILLed study that reruns without redoing its verified steps."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import ROOT




def _recipe(tmp_path, ref, body, name="micro"):
    p = tmp_path / f"{name}.toml"
    p.write_text(f'''schema = "orchardgen.study/1"
name = "{name}"
seeds = [0, 1]

[datasets.TRUNK]
path = "{ref}"
[datasets.SPUR]
path = "{ref}"
''' + body)
    return p


MICRO = f'''
[[models]]
name = "rel"
predictor = "test-relative"

[calibration]
datasets = ["TRUNK"]
winsor = "0,100;2,98"
erosion = "0,1"
min_gt_std = "0"
eval_masks = ["trunk"]

[anchor]
datasets = ["TRUNK"]

[finetune]
config = "{ROOT / 'configs' / 'train_default.toml'}"
box_modes = ["anchor"]
epochs = 1
size = 28
batch_size = 2
max_steps_per_epoch = 1
input_size = 28
predict = "none"

[refine]
datasets = ["TRUNK"]
epochs = 1
size = "32x24"
'''

CHEAP = '''
[[models]]
name = "rel"
predictor = "test-relative"
[[models]]
name = "luma"
predictor = "test-luma"

[calibration]
winsor = "0,100;2,98"
erosion = "0,1"
min_gt_std = "0"
eval_masks = ["trunk", "tree"]

[finetune]
enabled = false
[refine]
enabled = false
'''


def _mean_std(v):
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


@pytest.mark.slow
def test_micro_study_tables_match_runs(ref, tmp_path, cli):
    recipe = _recipe(tmp_path, ref, MICRO)
    out = tmp_path / "study"
    dry = cli("study", "run", recipe, "--out", out, "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert "train:SPUR:mode_anchor:s1" in dry.output and "estimated" in dry.output
    assert not out.exists() or not (out / ".stamps").exists()
    sets_before = sorted(p.name for p in (ref / "predictions").iterdir()) if (ref / "predictions").is_dir() else []
    res = cli("study", "run", recipe, "--out", out)
    assert res.exit_code == 0, res.output
    tables = out / "tables"
    index = json.loads((tables / "index.json").read_text())
    assert {"calibration", "calibration_eval", "anchors", "box_modes", "refiners", "stages", "refiner_inputs",
            "calib_fusion", "stereo_pairs", "best_refiners"} <= set(index["tables"])
    assert (out / "report.html").stat().st_size > 1000
    for name in index["tables"]:
        for ext in ("md", "csv", "json"):
            assert (tables / f"{name}.{ext}").is_file()
        # every table here used a test predictor or the tiny random DA2
        assert "**NOT PRETRAINED**" in (tables / f"{name}.md").read_text(), name
        assert json.loads((tables / f"{name}.json").read_text())["not_pretrained"] is True
    # and so is every figure: marked across its top, in the report and in the index
    assert index["figures"] and index["figures_not_pretrained"] == index["figures"]
    html_text = (out / "report.html").read_text()
    for name in index["figures"]:
        assert f"<h2>{name} (<strong>NOT PRETRAINED</strong>)</h2>" in html_text
        assert f"![{name}](figures/{name}.png) **NOT PRETRAINED**" in (tables / "report.md").read_text()

    # fine-tuning: mean ± std over the two seeds of each run's best validation RMSE
    box = json.loads((tables / "box_modes.json").read_text())
    (row,) = box["rows"]
    runs = [json.loads((out / "finetune" / "SPUR" / "mode_anchor" / f"s{s}" / "summary.json").read_text())
            for s in (0, 1)]
    m, s = _mean_std([r["best_val"]["val_rmse_per_image"] for r in runs])
    assert row["seeds"] == [0, 1] and row["rmse"]["n"] == 2
    assert row["rmse"]["mean"] == pytest.approx(m, rel=1e-12) and row["rmse"]["std"] == pytest.approx(s, rel=1e-12)
    assert row["best_epochs"] == [r["best_epoch"] for r in runs]
    mp, _ = _mean_std([r["best_val"]["val_rmse_pooled"] for r in runs])
    assert row["rmse_pooled"]["mean"] == pytest.approx(mp, rel=1e-12)
    assert row["pixels"] == sorted({r["best_val"]["val_pixels"] for r in runs})
    # the splits were the seeds' own draws
    for sd in (0, 1):
        cfg = json.loads((out / "finetune" / "SPUR" / "mode_anchor" / f"s{sd}" / "run_config.json").read_text())
        assert json.dumps(cfg).count('"split_seed": %d' % sd) >= 1
    md = (tables / "box_modes.md").read_text()
    assert f"{m:.4f} ± {s:.4f}" in md
    csv_line = (tables / "box_modes.csv").read_text().splitlines()[1]
    assert repr(m) in csv_line and repr(s) in csv_line

    # calibration: each seed's sweep best.json (seed "manifest" where calibrate has no --split-seed)
    cal = json.loads((tables / "calibration.json").read_text())
    (crow,) = cal["rows"]
    tags = crow["seeds"]
    assert tags in (["s0", "s1"], ["manifest"])
    bests = [json.loads((out / "calib" / "TRUNK" / "rel" / t / "sweep" / "best.json").read_text()) for t in tags]
    vals = [b["best"]["val_rmse_per_image"] for b in bests]
    assert crow["best"]["values"] == vals and crow["best"]["mean"] == pytest.approx(sum(vals) / len(vals), rel=1e-12)
    if len(vals) == 2:
        assert crow["best"]["std"] == pytest.approx(_mean_std(vals)[1], rel=1e-12)
    assert crow["cal"]["values"] == [b["calibrated_val_rmse_per_image"] for b in bests]
    assert crow["frames"] == sorted({b["val_frames"] for b in bests})
    evs = [json.loads((out / "calib" / "TRUNK" / "rel" / t / "eval_val_trunk.json").read_text()) for t in tags]
    erow = json.loads((tables / "calibration_eval.json").read_text())["rows"][0]
    assert erow["rmse"]["values"] == [e["per_image"]["rmse"] for e in evs]
    assert erow["pixels"] == sorted({e["pixels"] for e in evs})
    cuts = [(e.get("cut_point_depth_error") or {}).get("rmse") for e in evs]  # the pruning robot's number
    assert erow["cut_rmse"]["values"] == cuts

    # anchors: every strategy of each seed's anchor JSON
    ancs = [json.loads((out / "calib" / "TRUNK" / "rel" / t / "anchor.json").read_text()) for t in tags]
    arows = {r["strategy"]: r for r in json.loads((tables / "anchors.json").read_text())["rows"]}
    assert set(arows) == set(ancs[0]["strategies"]) | {"best_lambda_merge"}
    for k in ancs[0]["strategies"]:
        assert arows[k]["rmse"]["values"] == [a["strategies"][k]["val_rmse_per_image"] for a in ancs]
    # the paper's λ-merge: each seed at its own best λ
    assert arows["best_lambda_merge"]["rmse"]["values"] == [
        a["strategies"][f"lambda_{a['best_lambda']:g}"]["val_rmse_per_image"] for a in ancs]

    # fine-tuned models' eval on each seed's validation trees, where eval takes --split-seed
    if "eval_trunk" in row:
        fe = [json.loads((out / "finetune" / "SPUR" / "mode_anchor" / f"s{s}" / "eval_val_trunk.json").read_text())
              for s in (0, 1)]
        assert row["eval_trunk"]["values"] == [e["per_image"]["rmse"] for e in fe]

    # refiners: mean ± std over seeds of each run's summary
    rf = json.loads((tables / "refiners.json").read_text())
    (rrow,) = rf["rows"]
    rr = [json.loads((out / "refine" / "TRUNK" / "calibrated_cnn_rgbd_p1_fusion" / f"s{s}" / "summary.json")
                     .read_text()) for s in (0, 1)]
    m, s = _mean_std([r["best_val"]["val_rmse_per_view"] for r in rr])
    assert rrow["rmse"]["mean"] == pytest.approx(m, rel=1e-12) and rrow["rmse"]["std"] == pytest.approx(s, rel=1e-12)
    assert rrow["source"] == "calibrated" and rrow["pairs"] == 1 and rrow["fusion"] == "on"
    # the paper's refiner tables are slices of that grid: the same numbers, their own paper numbers
    for name, paper in (("refiner_inputs", ["7", "13"]), ("calib_fusion", ["8", "14"]), ("stereo_pairs", ["15"]),
                        ("best_refiners", ["16"])):
        sl = json.loads((tables / f"{name}.json").read_text())
        assert sl["paper_tables"] == paper and sl["not_pretrained"] == rf["not_pretrained"]
        (srow,) = sl["rows"]
        assert srow["rmse"] == rrow["rmse"] and srow["config"] == rrow["config"]
    # made only where the analogue has the paper table's dataset: the refiners ran on TRUNK, Table 15 is SPUR's
    assert index["paper_tables"]["16"]["table"] == "best_refiners" and index["paper_tables"]["16"]["made"]
    assert index["paper_tables"]["15"]["table"] is None and not index["paper_tables"]["15"]["made"]
    assert index["paper_tables"]["15"]["reason"] == "no SPUR rows: the recipe's [refine] datasets are ['TRUNK']"
    sets_after = sorted(p.name for p in (ref / "predictions").iterdir()) if (ref / "predictions").is_dir() else []
    assert sets_after == sets_before  # the study's sets stay in the study (other tests may have made theirs)
    assert (out / "data" / "TRUNK" / "predictions" / "rf_calibrated_cnn_rgbd_p1_fusion_s0" / "predictions.json").is_file()

    # a rerun verifies everything and runs nothing
    again = cli("study", "run", recipe, "--out", out)
    assert again.exit_code == 0 and " 0 steps run" in again.output


def _tables(out: Path) -> dict:
    got = {}
    for p in sorted((out / "tables").glob("*.*")):
        got[p.name] = p.read_text().replace(str(out), "OUT")
    return got


@pytest.mark.slow
def test_sigkill_rerun_skips_verified_steps(ref, tmp_path, cli):
    recipe = _recipe(tmp_path, ref, CHEAP, name="cheap")
    whole = tmp_path / "whole"
    assert cli("study", "run", recipe, "--out", whole).exit_code == 0

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "orchardgen.cli", "study", "run", str(recipe), "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stamps = out / ".stamps"
    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:
        if stamps.is_dir() and len(list(stamps.glob("*.json"))) >= 6:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the study finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {p.name: p.stat().st_mtime_ns for p in stamps.glob("*.json")}
    assert 6 <= len(before) < 50
    assert not (out / "tables" / "index.json").exists()

    res = subprocess.run([sys.executable, "-m", "orchardgen.cli", "study", "run", str(recipe), "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    after = {p.name: p.stat().st_mtime_ns for p in stamps.glob("*.json")}
    assert all(after[k] == v for k, v in before.items())  # verified steps were not redone
    assert res.stderr.count("verified, skipped") == len(before)
    assert f"{len(before)} verified and skipped" in res.stdout
    assert _tables(out) == _tables(whole)
    left = [p for p in out.rglob("*") if p.name.endswith((".tmp", "~")) or p.name.startswith((".tmp-", ".old-"))]
    assert left == [], left  # the killed step's temp files, staging folders and checkpoints were cleaned


@pytest.mark.slow
def test_slurm_executor_runs_each_step_as_a_job(ref, tmp_path, cli):
    """--executor slurm's path (runner.submit): one submitit job per unverified step, each planning again and
    running its step's job; a debug executor runs them here, in order. Then a rerun verifies everything."""
    import submitit

    from orchardgen.study import recipe as recipes
    from orchardgen.study import runner
    from orchardgen.study.steps import plan

    recipe = _recipe(tmp_path, ref, CHEAP.replace("[[models]]\nname = \"luma\"\npredictor = \"test-luma\"\n", ""),
                     name="slurm")
    out = tmp_path / "out"
    rec = recipes.load(recipe)
    steps = plan(rec, out)
    ex = submitit.DebugExecutor(folder=str(tmp_path / "submitit"))
    jobs = runner.submit(out, steps, recipe, executor=ex)
    assert [sid for sid, _ in jobs] == [s.id for s in steps]
    assert all(runner.verified(out, s) for s in steps)
    assert json.loads((out / "tables" / "index.json").read_text())["tables"]
    again = cli("study", "run", recipe, "--out", out)
    assert again.exit_code == 0 and " 0 steps run" in again.output, again.output


#: The study's tables and the datasets the paper has their analogues for (TRUNK Tables 2-8, 16; SPUR 9-15).
PAPER_HALVES = {"calibration": {"TRUNK", "SPUR"}, "calibration_eval": {"TRUNK", "SPUR"},
                "anchors": {"TRUNK", "SPUR"}, "compositions": {"TRUNK", "SPUR"}, "box_modes": {"TRUNK", "SPUR"},
                "refiners": {"TRUNK", "SPUR"}, "refiner_inputs": {"TRUNK", "SPUR"},
                "calib_fusion": {"TRUNK", "SPUR"}, "stereo_pairs": {"SPUR"}, "best_refiners": {"TRUNK"}}


def check_halves(out: Path, seeds: int) -> dict:
    """Every table of PAPER_HALVES has rows for each dataset the paper has it for, each row's RMSE a mean ± std
    over the ``seeds`` seeds, and the refiner tables rows; the number of rows per table and dataset."""
    got = {}
    for name, want in PAPER_HALVES.items():
        rows = json.loads((out / "tables" / f"{name}.json").read_text())["rows"]
        assert rows, name
        by = {}
        for r in rows:
            by[r["dataset"]] = by.get(r["dataset"], 0) + 1
            key = next(k for k in ("rmse", "best") if k in r)
            assert r[key]["n"] == seeds and r[key]["mean"] is not None and r[key]["std"] is not None, (name, r)
        assert want <= set(by), (name, by)
        got[name] = by
    return got


HALVES = f'''
[select]
materials = ["bark_brown"]
views = ["l", "r"]

[[models]]
name = "rel"
predictor = "test-relative"

[calibration]
winsor = "0,100"
erosion = "0"
min_gt_std = "0"
eval_masks = ["trunk"]
[calibration.select]
camera_sets = ["box_stereo"]

[anchor]
[anchor.select]
camera_sets = ["box_stereo"]

[finetune]
datasets = ["TRUNK", "SPUR"]
config = "{ROOT / 'configs' / 'train_default.toml'}"
box_modes = ["anchor"]
no_mask = ["TRUNK"]
epochs = 1
size = 28
batch_size = 2
max_steps_per_epoch = 1
input_size = 28
predict = "none"
[[finetune.compositions]]
name = "boxes"
camera_sets = ["box_stereo"]

[refine]
datasets = ["TRUNK", "SPUR"]
epochs = 1
size = "32x24"
'''


def test_study_tables_have_both_halves(ref, tmp_path, cli):
    """TRUNK and SPUR rows in every table the paper has for both (the "No mask" runs among the compositions),
    mean ± std over the seeds, and the refiner tables made: what the scale model (make study) shows too."""
    recipe = _recipe(tmp_path, ref, HALVES, name="halves")
    spur = f'path = "{ref}"\n[datasets.SPUR]'
    recipe.write_text(recipe.read_text().replace(spur, spur + '\ntarget = "tree"'))
    out = tmp_path / "study"
    res = cli("study", "run", recipe, "--out", out)
    assert res.exit_code == 0, res.output
    got = check_halves(out, 2)
    comps = json.loads((out / "tables" / "compositions.json").read_text())["rows"]
    assert sorted((r["dataset"], r["variant"]) for r in comps) == [
        ("SPUR", "boxes"), ("TRUNK", "boxes"), ("TRUNK", "boxes_all")]
    assert got["box_modes"] == {"TRUNK": 1, "SPUR": 1}
    cfg = json.loads((out / "finetune" / "TRUNK" / "composition_boxes_all" / "s0" / "run_config.json").read_text())
    assert '"target": "all"' in json.dumps(cfg) and '"rig_views": ["l", "r"]' in json.dumps(cfg)


def test_a_changed_learner_step_starts_again(tmp_path):
    """A refiner or fine-tuning run left with latest/ is resumed only by the step that started it."""
    from orchardgen.study import runner
    from orchardgen.study.steps import Step

    run = tmp_path / "run"
    step = Step("refine:T:x:s0", "refine", None, [str(run / "summary.json")], resume=str(run), hash="a" * 64)
    (run / "latest").mkdir(parents=True)
    (run / runner.STARTED).write_text("a" * 64 + "\n")
    assert runner._clean(step) is True and (run / "latest").is_dir()
    (run / runner.STARTED).write_text("b" * 64 + "\n")  # started by the step before the recipe changed
    assert runner._clean(step) is False and not run.exists()
    (run / "latest").mkdir(parents=True)  # a run without the record: resumed, as before
    assert runner._clean(step) is True
