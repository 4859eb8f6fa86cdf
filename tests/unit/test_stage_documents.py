"""The stage documents (orchardgen.documents): every reader refuses a renamed, missing or schema-less file with
one line naming the file and the key — the CLI, the refiners' calibration input and the study's tables."""

import json
from types import SimpleNamespace

import pytest

from orchardgen.documents.calibration import Calibration
from orchardgen.documents.sweep import SweepBest
from orchardgen.errors import InputError
from tests.helpers.documents import _edit, _sweep_best, _written


def test_a_written_calibration_reads_back(tmp_path):
    p = _written(tmp_path)
    doc = Calibration.read(p)
    assert (doc.global_.alpha, doc.global_.beta) == (2.0, 0.5) and json.loads(p.read_text())["global"]["alpha"] == 2.0
    assert doc.refiner_input() == {"alpha": 2.0, "beta": 0.5, "space": "depth", "kind": "metric"}
    assert "uncalibrated" not in json.loads(p.read_text())  # an optional part is absent, not null


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d.update(globl=d.pop("global")), "calib.json: globl: unknown key"),
    (lambda d: d.pop("global"), "calib.json: global: missing"),
    (lambda d: d["global"].update(slope=d["global"].pop("alpha")), "calib.json: global.slope: unknown key"),
    (lambda d: d["per_shot"].pop("shots"), "calib.json: per_shot.shots: missing"),
    (lambda d: d.pop("schema"), "calib.json: schema: expected 'orchardgen.calib/2', got null"),
    (lambda d: d.update(schema="orchardgen.calib/1"), "written by an older release"),
])
def test_renamed_key_refused_by_every_reader(tmp_path, edit, needle):
    p = _written(tmp_path)
    _edit(p, edit)
    with pytest.raises(InputError) as e:
        Calibration.read(p)
    assert needle in str(e.value) and "\n" not in str(e.value)

    from orchardgen.refine.config import RefineConfig

    with pytest.raises(InputError) as e:  # the refiners' calibration input
        RefineConfig(pred="x", calib=str(p)).calibration()
    assert str(e.value).startswith("--calib: ") and needle in str(e.value) and "\n" not in str(e.value)


def test_study_tables_refuse_a_renamed_key_instead_of_a_gap(tmp_path):
    """The study's calibration table reads each sweep's best.json through its document: a renamed key stops
    the tables with the file and the key named, never an empty cell."""
    from orchardgen.study.specs import specs

    p = tmp_path / "best.json"
    SweepBest.of(_sweep_best()).write(p)
    assert json.loads(p.read_text())["calibrated_val_rmse_per_image"] is None  # NaN written as undefined
    rec = SimpleNamespace(seeds=[0], models=[SimpleNamespace(name="rel", source="test-relative", pretrained=False)],
                          calibration=SimpleNamespace(eval_masks=[]), finetune=SimpleNamespace(init="tiny"))
    step = SimpleNamespace(kind="sweep", id="sweep:T:rel:s0", outputs=[str(p)],
                           meta={"dataset": "T", "model": "rel", "seed": 0})
    (spec,) = specs(rec, [step])
    (row,) = spec.build().rows
    assert row["best"]["values"] == [0.1] and row["cal"]["values"] == [None]
    _edit(p, lambda d: d["best"].update(val_rmse=d["best"].pop("val_rmse_per_image")))
    with pytest.raises(InputError, match=r"best.json: best.val_rmse: unknown key"):
        spec.build()


def test_prediction_manifest_refuses_unknown_and_missing_keys(tmp_path):
    from orchardgen.documents.predictions import PredictionManifest

    good = {"name": "p", "kind": "metric", "source": {}, "resize_rule": "", "frames": 1,
            "files": [{"task_id": "t0", "path": "t0.parquet", "rows": 1}], "missing": [], "extra": [],
            "generation": "g"}
    p = tmp_path / "predictions.json"
    PredictionManifest.of(good).write(p)
    assert PredictionManifest.read(p).files[0].task_id == "t0"
    _edit(p, lambda d: d["files"][0].update(path="../t0.parquet"))
    with pytest.raises(InputError, match=r"predictions.json: files\[0\].path: must be 't0.parquet'"):
        PredictionManifest.read(p)
    _edit(p, lambda d: d.update(refine_scores={}))
    with pytest.raises(InputError, match=r"refine_scores: unknown key"):
        PredictionManifest.read(p)
