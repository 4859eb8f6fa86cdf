"""`predictions import` of what other depth models write: .npy, .npz (a named key), float TIFF, 16-bit PNG with a
scale, EXR; DA3 Metric's focal scaling; one-line refusals."""

import numpy as np
import pytest

from orchardgen.depth import importers
from orchardgen.errors import InputError


def _maps(shape=(12, 16)):
    rng = np.random.default_rng(0)
    return (rng.random(shape) * 4 + 0.5).astype(np.float32)


def _write(path, a, kind):
    import cv2
    import OpenEXR
    import tifffile

    if kind == "npy":
        np.save(path, a)
    elif kind == "npz":
        np.savez_compressed(path, depth=a, conf=np.ones_like(a))
    elif kind == "tiff":
        tifffile.imwrite(path, a)
    elif kind == "png":
        cv2.imwrite(str(path), np.rint(a * 1000).astype(np.uint16))
    elif kind == "exr":
        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Z": a}) as f:
            f.write(str(path))


@pytest.mark.parametrize("kind,suffix,scale", [("npy", ".npy", None), ("npz", ".npz", None), ("tiff", ".tiff", None),
                                               ("png", ".png", 0.001), ("exr", ".exr", None)])
def test_read_map_each_format(tmp_path, kind, suffix, scale):
    a = _maps()
    p = tmp_path / f"x{suffix}"
    _write(p, a, kind)
    got = importers.read_map(p, scale)
    assert got.dtype == np.float32 and got.shape == a.shape
    tol = 0.0005 + 1e-6 if kind == "png" else 0
    assert np.abs(got - a).max() <= tol


def test_npz_keys_and_exr_channels(tmp_path):
    import OpenEXR

    a = _maps()
    np.savez(tmp_path / "one.npz", pred=a)
    assert np.array_equal(importers.read_map(tmp_path / "one.npz"), a)  # the only array
    np.savez(tmp_path / "two.npz", depth=a, conf=a * 0 + 1)
    assert np.array_equal(importers.read_map(tmp_path / "two.npz"), a)  # "depth" by default
    assert np.array_equal(importers.read_map(tmp_path / "two.npz", key="conf"), np.ones_like(a))
    np.savez(tmp_path / "odd.npz", a=a, b=a)
    with pytest.raises(InputError, match=r"--key: no array 'depth' \(it holds a, b\)"):
        importers.read_map(tmp_path / "odd.npz")
    with OpenEXR.File({"type": OpenEXR.scanlineimage}, {"R": a, "G": 2 * a, "B": 3 * a}) as f:
        f.write(str(tmp_path / "rgb.exr"))
    assert np.array_equal(importers.read_map(tmp_path / "rgb.exr"), a)
    assert np.array_equal(importers.read_map(tmp_path / "rgb.exr", key="B"), 3 * a)
    with pytest.raises(InputError, match="no channel 'Q'"):
        importers.read_map(tmp_path / "rgb.exr", key="Q")


def test_bad_files_and_options_are_one_line(tmp_path):
    import tifffile

    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable .npz"):
        importers.read_map(tmp_path / "x.npz")
    (tmp_path / "x.tiff").write_bytes(b"II*\0garbage")
    with pytest.raises(InputError, match="not a readable TIFF"):
        importers.read_map(tmp_path / "x.tiff")
    tifffile.imwrite(tmp_path / "rgb.tiff", np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(InputError, match="2-D depth map"):
        importers.read_map(tmp_path / "rgb.tiff")
    with pytest.raises(InputError, match="--scale: required"):
        importers.read_map(tmp_path / "a.png")
    with pytest.raises(InputError, match="--key: only for .npz"):
        importers.check_options("{frame_id}.npy", None, "depth", None)
    with pytest.raises(InputError, match="unsupported file type '.jpg'"):
        importers.check_options("{frame_id}.jpg", None, None, None)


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
