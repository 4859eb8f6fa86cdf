"""The shipped configuration files against their dataclasses, and the generic reader (orchardgen.config).

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_config_files.py.
"""

import json

import pytest

from tests.helpers import DATA, ROOT, run_process


# ---------------------------------------------------------------------- one-line errors for every key


# ---------------------------------------------------------------------- the generic reader


# ---------------------------------------------------------------------- the files' users


@pytest.mark.blender
def test_dataset_recipe_resolution_is_used(tmp_path):
    """``resolution = [W, H]`` in a dataset recipe (documented; a TypeError in every command before)."""
    recipe = tmp_path / "r.toml"
    recipe.write_text(f"""schema = "orchardgen.dataset/1"
scene = {json.dumps(str(DATA / "small_scene.toml"))}
camera_sets = ["front"]
resolution = [64, 48]
gt_only = true
[trees]
generate = [{{arch = "tiny", count = 1, seed = 5}}]
""")
    out = tmp_path / "data"
    res = run_process("dataset", "plan", recipe, "--out", out)
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "plan.json").read_text())["render"]["resolution"] == [64, 48]
    res = run_process("dataset", "build", recipe, "--out", out)
    assert res.returncode == 0, res.stderr
    from orchardgen import dataset

    sizes = {(f["width"], f["height"]) for f in dataset.open(out).frames(columns=["width", "height"], decode=False)}
    assert sizes == {(64, 48)}
    bad = tmp_path / "bad.toml"
    bad.write_text(recipe.read_text().replace("[64, 48]", "[64, 4]"))
    res = run_process("dataset", "plan", bad, "--out", tmp_path / "bad")
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert f"{bad}: resolution: must be [width, height], integers from 8 to 16384, got [64, 4]" in res.stderr


def test_refine_cli_reads_the_config_and_options_override_it(tmp_path, monkeypatch, cli):
    pytest.importorskip("torch")
    from orchardgen.dataset import manifest
    from orchardgen.depth import predictions
    from orchardgen.refine import sweep as sweep_mod
    from orchardgen.refine import train as train_mod
    from orchardgen.refine.config import RefineConfig

    seen = {}
    monkeypatch.setattr(manifest, "load", lambda data: None)
    monkeypatch.setattr(predictions, "PredictionSet", lambda data, name: None)

    def fake_train(data, cfg, out, resume=False, max_steps=None, **flags):
        seen["train"] = cfg
        from orchardgen.learn.run import RunSummary

        return RunSummary(stage="refine", stopped="epochs", step=0, epoch=0, select=cfg.select, best_epoch=None,
                          best_value=None, best_val=None, history=[], trainable_parameters=0, parameters=0,
                          record={"score_at": cfg.score_at, "frozen_parameters": 0}).to_json()

    def fake_sweep(data, out, base, *axes, **flags):
        seen["sweep"] = (base, axes)
        (tmp_path / "sw").mkdir(exist_ok=True)
        (tmp_path / "sw" / "table.md").write_text("")
        return []

    monkeypatch.setattr(train_mod, "train", fake_train)
    monkeypatch.setattr(sweep_mod, "sweep", fake_sweep)
    conf = tmp_path / "r.toml"
    conf.write_text((ROOT / "configs" / "refine_default.toml").read_text()
                    .replace("epochs = 5", "epochs = 7").replace("lr = 1e-3", "lr = 0.02"))
    res = cli("refine", "train", "d", "--pred", "p", "--out", tmp_path / "run", "--config", conf,
              "--lr", "0.5", "--size", "112x56", "--no-fusion")
    assert res.exit_code == 0, res.output
    assert seen["train"] == RefineConfig(pred="p", epochs=7, lr=0.5, width=112, height=56, fusion=False)
    res = cli("refine", "train", "d", "--pred", "p", "--out", tmp_path / "run")
    assert res.exit_code == 0 and seen["train"] == RefineConfig(pred="p")
    for args, message in [(["--lr", "nan"], "--lr: must be finite, got nan"),
                          (["--residual", "-1"], "--residual: must be >= 0, got -1.0"),
                          (["--pairs", "9"], "--pairs: must be an integer <= 8, got 9")]:
        res = run_process("refine", "train", "d", "--pred", "p", "--out", tmp_path / "x", *args)
        assert res.returncode == 2 and message in res.stderr and res.stderr.count("\n") == 1, res.stderr
    res = cli("refine", "sweep", "d", "--pred", "p", "--out", tmp_path / "sw", "--config", conf,
              "--inputs", "rgbd,depth", "--target", "trunk")
    assert res.exit_code == 0, res.output
    base, axes = seen["sweep"]
    assert base == RefineConfig(pred="p", epochs=7, lr=0.02, target="trunk")
    assert axes == (None, ("rgbd", "depth"), None, None, None)
    res = run_process("refine", "sweep", "d", "--pred", "p", "--out", tmp_path / "sw", "--models", "cnn,vit")
    assert res.returncode == 2 and "--models: must be one of cnn, dino, got 'vit'" in res.stderr
