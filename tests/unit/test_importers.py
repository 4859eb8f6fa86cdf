"""`predictions import` of what other depth models write: .npy, .npz (a named key), float TIFF, 16-bit PNG with a
scale, EXR; DA3 Metric's focal scaling; one-line refusals."""

import numpy as np
import pytest

from orchardgen.depth import importers
from orchardgen.errors import InputError
from tests.helpers.imports import _write


def _maps(shape=(12, 16)):
    rng = np.random.default_rng(0)
    return (rng.random(shape) * 4 + 0.5).astype(np.float32)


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


