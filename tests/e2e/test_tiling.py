"""Tiled inference: reconstruction, partition of unity, seams, batch equivalence, odd sizes.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_tiling.py.
"""

import numpy as np
import pytest

from orchardgen.depth import tiling


@pytest.mark.blender
def test_edge_mask_coverage_on_rendered_frames(ref, tmp_path):
    """Rendered frames: the signed mask hands the fine grid far fewer pixels than the absolute one."""
    import json

    from orchardgen import dataset
    from tests.helpers import run_process

    ds = dataset.open(ref)
    signed, absolute = [], []
    for i, f in enumerate(ds.frames(columns=["frame_id", "rgb_png"])):
        signed.append(float((tiling.edge_mask(f["rgb"]) > 0.5).mean()))
        absolute.append(float((tiling.edge_mask(f["rgb"], "abs") > 0.5).mean()))
        if i == 3:
            break
    print(f"edge mask > 0.5: signed {np.mean(signed):.4f}, abs {np.mean(absolute):.4f} of the pixels")
    assert np.mean(signed) < np.mean(absolute)
    res = run_process("predictions", "tile", ref, "--predictor", "test-luma", "--name", "t_abs", "--grids", "2", "--edge-mask", "abs",
                      "--split", "val")
    assert res.returncode == 0, res.stderr
    doc = json.loads((ref / "predictions" / "t_abs" / "predictions.json").read_text())
    assert doc["source"]["tiling"]["edge_mask"] == "abs"
    __import__("shutil").rmtree(ref / "predictions" / "t_abs")
    res = run_process("predictions", "tile", ref, "--predictor", "test-luma", "--name", "t_x", "--edge-mask", "sobel")
    assert res.returncode == 2
