"""The paper's refiner settings and architectures (#17): arch = "paper" (the seed's stereo U-Net and DINOv2
RGB-D refiner: channel ladder, BatchNorm, bilinear up, fusion V·C → C, tapped blocks, depth side branch),
parameter counts, weight decay / optimizer / warm-up in epochs / batches of view groups, the size rules,
configs/paper/refine.toml, and `refine sweep` forwarding its options to every run.

Here: the tests of it that render with Blender or need a rendered dataset (some through the CLI in a
process); the rest is in tests/unit/test_refine_paper.py.
"""

import json
import logging

import pytest

torch = pytest.importorskip("torch")

from orchardgen.refine.config import RefineConfig  # noqa: E402
from orchardgen.refine.models import PaperStereoUNet, parameter_counts, tiny_dino
from tests.helpers.stereo import noisy_metric_set


# ---------------------------------------------------------------------- the paper CNN


# ---------------------------------------------------------------------- the paper DINOv2 refiner


# ---------------------------------------------------------------------- settings


# ---------------------------------------------------------------------- runs on the tiny dataset


@pytest.fixture(scope="module")
def inputs(ref):
    """A noisy, biased metric input set for every frame of the tiny dataset."""
    import shutil

    name = noisy_metric_set(ref, "refine_paper_in")
    yield name
    for p in (ref / "predictions").glob(f"{name}*"):
        shutil.rmtree(p, ignore_errors=True)


def _train_state(run):
    return json.loads((run / "latest" / "train_state.json").read_text())


@pytest.mark.blender
def test_paper_run_trains_batches_records_counts_and_resumes(ref, inputs, tmp_path, caplog):
    from safetensors.torch import load_file

    from orchardgen.refine.data import GroupPlan
    from orchardgen.refine.train import build, lr_at, train

    cfg = RefineConfig(pred=inputs, arch="paper", base=4, levels=4, width=80, height=64, epochs=2, patience=2,
                       batch_size=2, lr=3e-3, weight_decay=1e-4, warmup_epochs=1, warmup_steps=0)
    n_groups = len(GroupPlan(ref, "train", inputs, 1, (80, 64)))
    spe = -(-n_groups // 2)
    assert n_groups >= 3  # at least one full batch and a smaller last one, or two full ones
    with caplog.at_level(logging.INFO, logger="orchardgen.refine"):
        s = train(ref, cfg, tmp_path / "a")
    counts = parameter_counts(build(cfg))
    assert any(f"{counts['trainable']:,} trainable parameters, 0 frozen" in r.getMessage() for r in caplog.records)
    doc = json.loads((tmp_path / "a" / "run_config.json").read_text())
    assert doc["record"]["parameters"] == counts and doc["config"]["arch"] == "paper" and doc["config"]["batch_size"] == 2
    assert (s["trainable_parameters"], s["record"]["frozen_parameters"], s["record"]["arch"]) == (
        counts["trainable"], 0, "paper")
    assert s["step"] == 2 * spe and [h["steps"] for h in s["history"]] == [spe, 2 * spe]
    st = _train_state(tmp_path / "a")
    g = st["optimizer"]["param_groups"][0]
    assert g["weight_decay"] == 1e-4 and g["lr"] == pytest.approx(lr_at(cfg, 2 * spe - 1, spe)) == 3e-3
    # Interrupted after one step (mid-epoch: a resume leaves out step_in_epoch × batch_size groups), then resumed.
    train(ref, cfg, tmp_path / "b", max_steps=1)
    st = _train_state(tmp_path / "b")
    assert (st["step"], st["step_in_epoch"]) == (1, 1)
    assert st["optimizer"]["param_groups"][0]["lr"] == pytest.approx(lr_at(cfg, 0, spe)) == pytest.approx(3e-3 / spe)
    train(ref, cfg, tmp_path / "b", resume=True)
    a = load_file(str(tmp_path / "a" / "latest" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert a.keys() == b.keys() and any("running_mean" in k for k in a)  # BatchNorm statistics saved too
    assert all(torch.equal(a[k], b[k]) for k in a)
    # The run's run_config.json (with its parameter counts) loads back for predict.
    from orchardgen.refine.train import load_run

    model, back = load_run(tmp_path / "a")
    assert back == cfg and type(model) is PaperStereoUNet


@pytest.mark.blender
def test_paper_dino_run_says_not_pretrained_and_counts_frozen(ref, inputs, tmp_path, caplog):
    from orchardgen.refine.train import train

    cfg = RefineConfig(pred=inputs, model="dino", arch="paper", base=4, levels=4, width=112, height=112, epochs=1,
                       batch_size=2)
    with caplog.at_level(logging.INFO, logger="orchardgen.refine"):
        s = train(ref, cfg, tmp_path / "d", max_steps=1)
    frozen = sum(p.numel() for p in tiny_dino().parameters())
    assert s["record"]["frozen_parameters"] == frozen and s["trainable_parameters"] > 0
    msgs = [r.getMessage() for r in caplog.records]
    assert any("NOT PRETRAINED" in m for m in msgs) and any(f"{frozen:,} frozen" in m for m in msgs)
    assert json.loads((tmp_path / "d" / "run_config.json").read_text())["record"]["parameters"]["frozen"] == frozen


@pytest.mark.slow
@pytest.mark.blender
def test_sweep_forwards_its_options_to_every_run(ref, inputs, tmp_path):
    from tests.helpers import calibration_json, run_process

    calib = tmp_path / "c.json"
    calib.write_text(json.dumps(calibration_json(alpha=0.8, beta=0.0, pred=inputs)))
    out = tmp_path / "sw"
    res = run_process("refine", "sweep", ref, "--pred", inputs, "--out", out, "--models", "cnn,dino",
                      "--arch", "paper", "--lr", "0.002", "--epochs", "1", "--patience", "1", "--size", "112x112",
                      "--dino", "tiny", "--calib", calib, "--seeds", "3")
    assert res.returncode == 0, res.stderr
    for model in ("cnn", "dino"):
        run_doc = json.loads((out / "runs" / f"{model}_rgbd_p1_fusion_s3" / "run_config.json").read_text())
        doc = {**run_doc["config"], "parameters": run_doc["record"]["parameters"]}
        assert (doc["model"], doc["arch"], doc["lr"], doc["epochs"], doc["patience"], doc["width"], doc["height"],
                doc["dino"], doc["calib"], doc["seed"]) == (model, "paper", 0.002, 1, 1, 112, 112, "tiny", str(calib), 3)
        assert doc["parameters"]["trainable"] > 0
    table = (out / "table.md").read_text()
    assert table.startswith("DINOv2: tiny") and "**NOT PRETRAINED**" in table
    assert "| dino (NOT PRETRAINED) |" in table and "| cnn |" in table
    rows = json.loads((out / "sweep.json").read_text())
    assert [(r["model"], r["arch"], r["pretrained"]) for r in rows] == [("cnn", "paper", True), ("dino", "paper", False)]
    # A size the grid's (compact) dino cannot take is refused before any run starts.
    res = run_process("refine", "sweep", ref, "--pred", inputs, "--out", tmp_path / "sw2", "--models",
                      "cnn,dino", "--arch", "compact", "--size", "96x64")
    assert res.returncode == 2 and "--size: width and height must be multiples of 8 and of 14" in res.stderr
    assert not (tmp_path / "sw2" / "runs").exists()


