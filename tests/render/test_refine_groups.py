"""Refiner view groups on the paper's three-view rigs (views c, l, r sharing a group id) and the refusal of
depth that is not metres, without Blender: the shards' cheap columns are made from the planned cameras
(scene.shots.expand) of blender_scenes/paper.toml, as the planner records them in dataset.json.

Here: the tests of it that render with Blender (themselves or through a rendering fixture); the rest is in tests/unit/test_refine_groups.py.
"""

import numpy as np
import pytest

from orchardgen.errors import InputError


@pytest.mark.blender
def test_refine_train_refuses_a_relative_set_in_one_line(ref, tmp_path, cli):
    import shutil

    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer
    from orchardgen.refine.data import view_groups

    name = "refine_rel"
    ds = dataset.open(ref)
    shutil.rmtree(ref / "predictions" / name, ignore_errors=True)
    w = Writer(ref, name, "relative", {"test": True})
    for e in ds.shards:  # relative depth: twice the metres
        w.write_task(e["task_id"], ((f["frame_id"], np.where(f["depth"] > 0, 2.0 * f["depth"], 10.0))
                                    for f in ds.frames(split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"],
                                                       material=e["material"])))
    w.finish([], [])
    try:
        out = tmp_path / "run"
        res = cli("refine", "train", ref, "--pred", name, "--out", out, "--epochs", "1", "--size", "80x56")
        assert res.exit_code == 2
        errors = [line for line in res.stderr.splitlines() if line.startswith("orchardgen: error:")]
        assert errors == [f"orchardgen: error: --pred: {name}: holds relative depth, not metres; the refiners take"
                          " metric depth: give --calib with a calibration fit on it, or a calibrated set"
                          " (orchardgen predictions calibrate)"]
        assert res.stderr.endswith(errors[0] + "\n")  # the last line (after the refiner's size line), no traceback
        assert not out.exists()  # nothing half-written
        with pytest.raises(InputError, match="holds relative depth"):
            next(view_groups(ref, "train", name, 1, (80, 56)))
        # converted through a calibration fit on relative maps (d = α·x + β): metres again
        g = next(view_groups(ref, "train", name, 1, (80, 56),
                             {"alpha": 0.5, "beta": 0.0, "space": "depth", "kind": "relative"}))
        valid = g["gt"] > 0
        ratio = np.median(g["depth_in"][:, 0][valid] / g["gt"][valid])  # bilinear input against nearest GT
        assert 0.97 < ratio < 1.03  # metres, not the set's twice-metres
    finally:
        shutil.rmtree(ref / "predictions" / name, ignore_errors=True)
