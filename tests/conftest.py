import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from tests import slurm_cluster as _slurm

ROOT = Path(__file__).resolve().parents[1]
# the session fixtures of the `slurm` tests
slurm_cluster, slurm_ref, long_ref = _slurm.slurm_cluster, _slurm.slurm_ref, _slurm.long_ref
LAB_TREES = ROOT.parent / "shared" / "lab-trees"


@pytest.fixture
def cli():
    """Run the CLI in-process; returns the click Result (stdout and stderr kept apart)."""
    from orchardgen.cli import cli as group

    import logging

    runner = CliRunner()
    log = logging.getLogger("orchardgen")
    saved = (log.propagate, log.level, list(log.handlers))

    def run(*args):
        return runner.invoke(group, [str(a) for a in args], catch_exceptions=False, prog_name="orchardgen")

    yield run
    # The CLI sets up the "orchardgen" logger for a terminal; give later tests (caplog) the logger back.
    log.propagate, log.level, log.handlers[:] = saved[0], saved[1], saved[2]


def run_process(*args, **kw):
    """Run ``python -m orchardgen.cli ...`` in a fresh process."""
    env = dict(os.environ, **kw.pop("env", {}))
    return subprocess.run([sys.executable, "-m", "orchardgen.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=kw.pop("cwd", ROOT), **kw)


@pytest.fixture(scope="session")
def tiny_tree():
    from orchardgen.trees.procedural import generate

    return generate("tiny", 0, 0)


DATA = ROOT / "tests" / "data"
TINY = ROOT / "trees" / "tiny_s0_000.json"


def render_jobs(out_dir, recipe_path, *, seed=0, gt_only=True, sets=None, edit=None, samples=None):
    """Build the jobs of a recipe for the tiny tree, optionally edit them, merge them into one job
    (one Blender process) and render it. Returns the output directory.

    ``edit`` gets each job as its JSON dict (``RenderJob.to_dict()``) and returns it edited; scene objects it
    puts in may also be written the short way, ``{"name", "class_id", "material", "to_world"?}`` plus one
    geometry key (``"sphere": {"center", "radius", ...}``, ``"box": [sx, sy, sz]``, ``"plane": size``,
    ``"cylinders": {"start", "end", "radius"}``), and are turned into typed objects here."""
    from dataclasses import replace

    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as recipes
    from orchardgen.scene.objects import RenderJob
    from orchardgen.scene.run import run_job
    from orchardgen.trees import model

    rec = recipes.load(recipe_path)
    tree = model.load(TINY)
    built = [jobs.build(rec, tree, TINY, cs, out_dir=out_dir, seed=seed, samples=samples or rec.render.samples,
                        gt_only=gt_only) for cs in recipes.pick_sets(rec, sets)]
    if edit is not None:
        built = [RenderJob.from_dict(_typed_objects(edit(j.to_dict()))) for j in built]
    merged = replace(built[0], frames=[f for j in built for f in j.frames],
                     box=next((j.box for j in built if j.box), built[0].box))
    run_job(merged, Path(out_dir) / ".job.json")
    return Path(out_dir)


def _typed_objects(job: dict) -> dict:
    """Give the short-form scene objects of an edited job dict their JSON form (a "type" tag, flat fields)."""
    out = []
    for o in job["objects"]:
        if "type" not in o:
            o = dict(o)
            kind = next(k for k in ("sphere", "box", "plane", "cylinders") if k in o)
            geo = o.pop(kind)
            o.update(geo if isinstance(geo, dict) else {"size": geo})
            o["type"] = kind
        out.append(o)
    return {**job, "objects": out}


@pytest.fixture(scope="session")
def ref(tmp_path_factory):
    """The tiny test dataset (tests/data/tiny_dataset.toml), built once per session through the CLI."""
    out = tmp_path_factory.mktemp("ref") / "data"
    res = run_process("dataset", "build", DATA / "tiny_dataset.toml", "--out", out)
    assert res.returncode == 0, res.stderr
    return out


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
