"""Official Depth Anything V2 checkpoints through orchardgen reproduce the official model.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_official_da2.py.
"""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from tests.helpers.da2 import SMALL, _save, official_state  # noqa: E402


# --- an official-layout state dict ------------------------------------------------------------------------


# --- the official forward pass, from the official source ----------------------------------------------------


# --- helpers --------------------------------------------------------------------------------------------------


# --- tests ------------------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.blender
def test_predict_and_train_options_on_a_dataset(ref, tmp_path):
    from tests.helpers import run_process

    rel = _save(official_state(SMALL, seed=8), tmp_path / "depth_anything_v2_vits.pth")
    res = run_process("predictions", "infer", ref, "--weights", rel, "--name", "o_rel", "--split", "val", "--input-size", "56")
    assert res.returncode == 2 and "--checkpoint-kind" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = run_process("predictions", "infer", ref, "--weights", rel, "--name", "o_rel", "--split", "val", "--input-size", "56",
                      "--checkpoint-kind", "relative")
    assert res.returncode == 0, res.stderr
    doc = json.loads((ref / "predictions" / "o_rel" / "predictions.json").read_text())
    assert doc["kind"] == "disparity" and doc["source"]["model"]["pos_embed_interpolation"] == "official"
    __import__("shutil").rmtree(ref / "predictions" / "o_rel")
    res = run_process("predictions", "tile", ref, "--predictor", "test-luma", "--name", "o_x", "--checkpoint-kind", "metric")
    assert res.returncode == 2 and "only for an official Depth Anything V2 .pth" in res.stderr
    res = run_process("da2", "train", ref, "--out", tmp_path / "run", "--init", "tiny", "--checkpoint-kind", "metric")
    assert res.returncode == 2 and "--checkpoint-kind: only with --weights" in res.stderr
