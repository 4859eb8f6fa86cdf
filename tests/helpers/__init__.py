"""What the tests share that is not a fixture: the repository paths, the CLI in a fresh process, a hand-written
calibration document. Rendering helpers are in tests/helpers/render.py, synthetic datasets in
tests/helpers/shards.py, the SLURM helpers in tests/helpers/slurm.py. Fixtures live in the conftest.py files;
no test file imports another (tests/unit/test_test_layout.py)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
TINY = ROOT / "trees" / "tiny_s0_000.json"
LAB_TREES = ROOT.parent / "shared" / "lab-trees"


def run_process(*args, **kw):
    """Run ``python -m orchardgen.cli ...`` in a fresh process."""
    env = dict(os.environ, **kw.pop("env", {}))
    return subprocess.run([sys.executable, "-m", "orchardgen.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=kw.pop("cwd", ROOT), **kw)


def calibration_json(alpha=2.0, beta=0.5, **edits) -> dict:
    """A whole calib.json (orchardgen.documents.calibration) of one global line and no shots, ``edits`` replacing
    top-level keys: for tests that write a calibration by hand."""
    from orchardgen.documents.calibration import Calibration

    scores = {f"{p}_{k}": v for p in ("train", "val") for k, v in (
        ("rmse_per_image", None), ("rmse_pooled", None), ("pixels", 0), ("frames", 0), ("invalid_pixels", 0),
        ("invalid_fraction", 0.0))}
    doc = {"orchardgen_version": "0.1.0", "pred": "a", "kind": "metric", "space": "depth", "mask": "trunk",
           "config": {"winsor": [0, 100], "erosion": 0, "min_gt_std": 0.0}, "depth_kind": "planar",
           "floor_m": 1e-3, "averaging": "per image", "splits": {"train": "train", "validation": "val"},
           "split_draw": None, "frames": {k: 0 for k in ("with_prediction", "missing_prediction", "fit_frames",
                                                        "left_out_min_gt_std", "without_valid_pixels",
                                                        "depth_converted")},
           "fit_pixels": {}, "global": {"alpha": alpha, "beta": beta, "n": 1.0, **scores},
           "per_shot": {**scores, "note": "", "shots": {}}, "per_tree": {}, "cut_point_depth_error": {},
           "provenance": {}}
    Calibration.of(doc)  # a valid document
    return {"schema": Calibration.SCHEMA, **doc, **edits}
