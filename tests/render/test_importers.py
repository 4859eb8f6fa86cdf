"""`predictions import` of what other depth models write: .npy, .npz (a named key), float TIFF, 16-bit PNG with a
scale, EXR; DA3 Metric's focal scaling; one-line refusals.

Here: the tests of it that render with Blender (themselves or through a rendering fixture); the rest is in tests/unit/test_importers.py.
"""

import numpy as np
import pytest
from tests.helpers.imports import _write


@pytest.mark.blender
def test_import_through_the_cli_each_format_and_da3_focal_scaling(ref, tmp_path, cli):
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet

    ds = dataset.open(ref)
    frames = list(ds)
    truth = {f["frame_id"]: np.where(f["depth"] > 0, f["depth"], 9.0).astype(np.float32) for f in frames}
    for kind in ("npy", "npz", "tiff", "png", "exr"):
        src = tmp_path / kind
        src.mkdir()
        for fid, a in truth.items():
            _write(src / f"{fid}.{kind}", a, kind)
        args = ["predictions", "import", ref, "--name", f"p_{kind}", "--from", src, "--pattern", f"{{frame_id}}.{kind}"]
        res = cli(*args, *(["--scale", "0.001"] if kind == "png" else []), *(["--key", "depth"] if kind == "npz" else []))
        assert res.exit_code == 0 and "imported 12 frames" in res.output, res.output
    # DA3 Metric writes depth * 300 / fx at its own resolution (here half the frame's): a constant depth per frame.
    src = tmp_path / "da3"
    src.mkdir()
    const = {f["frame_id"]: 1.5 + 0.25 * i for i, f in enumerate(frames)}
    for f in frames:
        raw = np.full((60, 80), const[f["frame_id"]] * 300.0 / (f["K"][0, 0] * 80 / 160), np.float32)
        np.savez(src / f"{f['frame_id']}.npz", depth=raw, conf=np.ones_like(raw))
    res = cli("predictions", "import", ref, "--name", "da3", "--from", src, "--pattern", "{frame_id}.npz",
              "--focal-divisor", "300")
    assert res.exit_code == 0, res.output
    for name, tol in (("p_npy", 0), ("p_npz", 0), ("p_tiff", 0), ("p_png", 0.0005 + 1e-6), ("p_exr", 0)):
        ps = PredictionSet(ref, name)
        got = {fid: a for e in ds.shards for fid, a in ps.iter_task(e["task_id"])}
        assert set(got) == set(truth)
        assert max(float(np.abs(got[k] - truth[k]).max()) for k in truth) <= tol, name
    ps = PredictionSet(ref, "da3")
    for e in ds.shards:
        for fid, a in ps.iter_task(e["task_id"]):
            assert a.shape == (120, 160) and np.allclose(a, const[fid], rtol=1e-6)
    res = cli("predictions", "import", ref, "--name", "x", "--from", tmp_path / "npz", "--pattern", "{frame_id}.npz",
              "--key", "nope")
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1 and "--key: no array 'nope'" in res.output
    assert not (ref / "predictions" / "x").exists()
