"""Sensor previews (orchardgen.preview.sensor_sheet, dataset.gallery.write_sensor_gallery): one colour scale for
the perfect and the sensor depth, holes in their own colour, the signed error; written atomically (no Blender:
synthetic maps; the CLI's previews of a rendered rig are in tests/render/test_sensor_wall.py)."""

import numpy as np

from orchardgen import frames, preview
from orchardgen.dataset.gallery import write_sensor_gallery

H, W = 60, 80


def _maps():
    rng = np.random.default_rng(0)
    depth = np.tile(np.linspace(1.0, 3.0, W, dtype=np.float32), (H, 1))
    depth[:10] = 0.0  # sky
    sensor = depth + rng.normal(0, 0.01, depth.shape).astype(np.float32)
    sensor[:10] = np.nan  # nothing to measure
    sensor[30:40, 20:30] = np.nan  # holes on the surface
    sensor[:10, 60:] = 5.0  # a far measurement where the render has no surface
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    return rgb, depth, sensor


def _panels(img, bar):
    """The sheet's RGB, perfect, sensor and error panels (4 px separators; the scale bar after the sensor's)."""
    x = [0, W + 4, 2 * (W + 4), 3 * (W + 4) + bar]
    return [img[:, a:a + W] for a in x]


def test_sensor_sheet_shares_the_depth_scale_and_marks_holes():
    rgb, depth, sensor = _maps()
    img, info = preview.sensor_sheet(rgb, depth, sensor)
    bar = max(48, W // 8)
    assert img.shape == (H, 4 * W + 3 * 4 + bar, 3) and img.dtype == np.uint8
    p_rgb, p_depth, p_sensor, p_err = _panels(img, bar)
    assert np.array_equal(p_rgb, rgb)
    want, lo, hi = preview.depth_colour(depth)
    assert np.array_equal(p_depth, want) and (info["lo"], info["hi"]) == (lo, hi)
    # The sensor panel on the perfect depth's scale: the same colour where the sensor reads the same depth.
    same, _, _ = preview.depth_colour(np.where(np.isfinite(sensor), sensor, 0).astype(np.float32), lo, hi)
    hole = np.isnan(sensor) & (depth > 0)
    assert np.array_equal(p_sensor[~hole], same[~hole])
    exact, _ = preview.sensor_sheet(rgb, depth, depth.copy())
    assert np.array_equal(_panels(exact, bar)[2], p_depth)
    # Holes (no measurement on a surface) in the hole colour, and only they; no surface and no measurement: black.
    is_hole = np.all(p_sensor == preview.HOLE_COLOUR, axis=2)
    assert np.array_equal(is_hole, hole) and info["holes"] == int(hole.sum())
    assert np.all(p_sensor[:10, :60] == 0)
    assert np.all(np.all(p_err == preview.HOLE_COLOUR, axis=2)[hole])
    # The error panel: white where exact, red too far, blue too near; its scale the 95th percentile rounded up.
    e = np.where(np.isfinite(sensor) & (depth > 0), sensor - depth, np.nan)
    assert info["limit"] in (0.02, 0.05) and info["limit"] >= np.nanpercentile(np.abs(e), 95)
    ex_err = _panels(exact, bar)[3]
    assert np.all(ex_err[20:, :] == 255)  # (rows 20+: below the scale's label)
    far = preview.error_colour(np.array([[1.0]]), 0.05)[0, 0]
    near = preview.error_colour(np.array([[-1.0]]), 0.05)[0, 0]
    assert far[0] > far[2] and near[2] > near[0]
    assert abs(info["coverage"] - (1 - hole.sum() / (depth > 0).sum())) < 1e-9


def test_sensor_gallery_writes_sheets_and_an_index(tmp_path):
    rgb, depth, sensor = _maps()
    items = [{"frame_id": f"t.m.s.000{i}.l", "rgb": rgb, "depth": depth, "sensor": sensor} for i in range(2)]
    assert write_sensor_gallery(tmp_path / "pv", "zed2i: stereo sensor zed2i", items) == 2
    names = sorted(p.name for p in (tmp_path / "pv").iterdir())
    assert names == ["index.html", "t.m.s.0000.l.png", "t.m.s.0001.l.png"]  # no temporary files left
    page = (tmp_path / "pv" / "index.html").read_text()
    assert page.count("<figure>") == 2 and "magenta" in page and "t.m.s.0001.l" in page
    img = frames.decode_png((tmp_path / "pv" / "t.m.s.0000.l.png").read_bytes(), rgb=True)
    assert np.array_equal(img, preview.sensor_sheet(rgb, depth, sensor)[0])
