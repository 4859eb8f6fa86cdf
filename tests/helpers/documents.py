"""Stage documents for the stage-document tests: a document written by its stage, edited, a sweep's best."""

import json

from orchardgen.documents.calibration import Calibration
from tests.helpers import calibration_json


def _written(tmp_path, **edits):
    p = tmp_path / "calib.json"
    Calibration.of({k: v for k, v in calibration_json(**edits).items() if k != "schema"}).write(p)
    return p


def _edit(p, fn):
    doc = json.loads(p.read_text())
    fn(doc)
    p.write_text(json.dumps(doc))


def _sweep_best(**edits) -> dict:
    row = {"winsor_lo": 0.0, "winsor_hi": 100.0, "erosion": 0, "min_gt_std": 0.0, "space": "depth", "alpha": 1.0,
           "beta": 0.0, "fit_pixels": 10, "fit_pixels_left_out": 0, "fit_frames": 1, "val_rmse_per_image": 0.1,
           "val_rmse_pooled": 0.1, "val_pixels": 10, "val_invalid_pixels": 0, "val_invalid_fraction": 0.0}
    doc = {"pred": "rel", "kind": "relative", "mask": "trunk", "configurations": 1, "depth_kind": "planar",
           "floor_m": 1e-3, "selected_by": "val_rmse_per_image", "averaging": "", "frames_with_prediction": 2,
           "frames_missing_prediction": 0, "train_frames": 1, "val_frames": 1,
           "uncalibrated_val_rmse_per_image": None, "uncalibrated_val_rmse_pooled": None,
           "uncalibrated_val_invalid_pixels": 0, "uncalibrated_val_invalid_fraction": 0.0,
           "calibrated_val_rmse_per_image": float("nan"), "calibrated_val_rmse_pooled": 0.1,
           "best_preprocessing_val_rmse_per_image": 0.1, "best_preprocessing_val_rmse_pooled": 0.1, "best": row,
           "split_draw": None, "provenance": {}}
    return {**doc, **edits}
