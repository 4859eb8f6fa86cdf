"""Contact sheets: RGB | depth in colour with a scale bar | labels over RGB | (with the pruning ground truth)
part instances in random colours with their cut points; and sensor sheets (:func:`sensor_sheet`): RGB | perfect
depth | sensor depth on the same colour scale, holes in magenta | signed error (OpenCV only)."""

from __future__ import annotations

import cv2
import numpy as np

# BGR-free: colours below are RGB, one per class id.
LABEL_COLOURS = np.array([
    (0, 0, 0), (220, 60, 30), (250, 170, 30), (60, 200, 60), (60, 120, 255), (130, 100, 70), (160, 160, 160),
    (180, 80, 200)] + [(255, 255, 255)] * 248, dtype=np.uint8)


def depth_colour(depth: np.ndarray, lo: float | None = None, hi: float | None = None):
    """Depth → RGB (turbo on log depth, near = red); no-hit pixels black. Returns (image, lo, hi)."""
    valid = depth > 0
    if lo is None or hi is None:
        if valid.any():
            lo, hi = (float(x) for x in np.percentile(depth[valid], [0.5, 99.5]))
        else:
            lo, hi = 0.1, 1.0
        if hi <= lo * 1.001:
            hi = lo * 1.001 + 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip((np.log(np.maximum(depth, 1e-6)) - np.log(lo)) / (np.log(hi) - np.log(lo)), 0, 1)
    img = cv2.applyColorMap(((1 - t) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    img[~valid] = 0
    return img, float(lo), float(hi)


def _scale_bar(height: int, width: int, lo: float, hi: float) -> np.ndarray:
    bar = np.zeros((height, width, 3), np.uint8)
    ramp = np.geomspace(hi, lo, height)[:, None].repeat(max(1, width // 3), axis=1)
    col, _, _ = depth_colour(ramp, lo, hi)
    bar[:, : col.shape[1]] = col
    scale = max(0.3, height / 500)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(np.clip(frac * (height - 1), 10 * scale, height - 4))
        value = float(ramp[int(frac * (height - 1)), 0])
        cv2.putText(bar, f"{value:.2f}m", (col.shape[1] + 2, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return bar


def part_colours(n: int) -> np.ndarray:
    """(n + 1, 3) uint8 RGB: black for 0, then a fixed random bright colour per part id."""
    rng = np.random.default_rng(12345)
    hsv = np.stack([rng.integers(0, 180, n), rng.integers(150, 256, n), rng.integers(170, 256, n)], axis=1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    return np.concatenate([np.zeros((1, 3), np.uint8), rgb])


def instances_panel(rgb: np.ndarray, part_ids: np.ndarray, parts: list[dict] | None) -> np.ndarray:
    """Part instances in random colours over the darkened RGB; cut points marked (visible: a white ring
    with a dark edge; not visible: a small grey cross)."""
    n = max(int(part_ids.max()), len(parts or ()))
    col = part_colours(n)[part_ids]
    img = np.where((part_ids > 0)[:, :, None], col, rgb // 3).astype(np.uint8)
    H, W = part_ids.shape
    size = max(2, round(min(H, W) / 90))
    for p in parts or ():
        uv = p.get("cut_point_px")
        if uv is None or not (-0.5 <= uv[0] < W - 0.5 and -0.5 <= uv[1] < H - 0.5):
            continue
        c = (int(round(uv[0])), int(round(uv[1])))
        if p.get("cut_visible"):
            cv2.circle(img, c, size + 1, (0, 0, 0), 2, cv2.LINE_8)
            cv2.circle(img, c, size + 1, (255, 255, 255), 1, cv2.LINE_8)
        else:
            cv2.drawMarker(img, c, (150, 150, 150), cv2.MARKER_TILTED_CROSS, 2 * size, 1, cv2.LINE_AA)
    return img


def contact_sheet(rgb: np.ndarray, depth: np.ndarray, labels: np.ndarray, part_ids: np.ndarray | None = None,
                  parts: list[dict] | None = None) -> np.ndarray:
    """One RGB image: [rgb | depth colour + scale bar | labels blended over rgb], and with ``part_ids`` (the
    frame's parts table ``parts`` for the cut points) [| part instances with cut points]."""
    H, W = depth.shape
    dcol, lo, hi = depth_colour(depth)
    bar = _scale_bar(H, max(48, W // 8), lo, hi)
    over = labels_overlay(rgb, labels)
    sep = np.full((H, 4, 3), 255, np.uint8)
    panels = [rgb, sep, dcol, bar, sep, over]
    if part_ids is not None:
        panels += [sep, instances_panel(rgb, part_ids, parts)]
    return np.concatenate(panels, axis=1)


def write_contact_sheet(path, rgb, depth, labels, part_ids=None, parts=None) -> None:
    from orchardgen import atomic
    from orchardgen.frames import encode_png

    atomic.write_bytes(path, encode_png(contact_sheet(rgb, depth, labels, part_ids, parts)))


#: Colour of a sensor's holes (no measurement where the perfect depth has a surface), RGB.
HOLE_COLOUR = (255, 0, 255)


def error_colour(err: np.ndarray, limit: float) -> np.ndarray:
    """Signed error (metres; NaN = none) → RGB: blue where the sensor reads too near, white at 0, red too far,
    saturated at ±``limit``; black where there is no error."""
    t = np.clip(np.nan_to_num(err, nan=0.0) / limit, -1.0, 1.0)[..., None]
    white = np.array([255.0, 255.0, 255.0])
    far, near = np.array([200.0, 30.0, 30.0]), np.array([30.0, 60.0, 210.0])
    img = np.where(t >= 0, white + t * (far - white), white - t * (near - white))
    img[~np.isfinite(err)] = 0
    return img.astype(np.uint8)


def _nice(x: float) -> float:
    """The smallest of 1, 2, 5 × 10^k that is >= x."""
    k = np.floor(np.log10(x))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10 ** k >= x * (1 - 1e-9):
            return float(m * 10 ** k)
    return float(10 ** (k + 1))


def sensor_sheet(rgb: np.ndarray, depth: np.ndarray, sensor: np.ndarray, error: bool = True) -> tuple[np.ndarray, dict]:
    """One RGB image [rgb | perfect depth | sensor depth + scale bar | signed error] and what it shows.

    Both depths use one colour scale (the perfect depth's, :func:`depth_colour`; the bar between them). In the
    sensor panel, pixels without a measurement (NaN or <= 0) where the perfect depth has a surface are holes, in
    :data:`HOLE_COLOUR`; where neither has anything, black. The error panel (``error``) is sensor − perfect depth
    (:func:`error_colour`) at ±``limit`` metres: the 95th percentile of |error| rounded up to 1, 2 or 5 × 10^k
    (at least 1 mm), written in its corner; holes in the hole colour. Returns (image, ``{"lo", "hi", "limit",
    "holes", "coverage", "median_abs_error"}``)."""
    H, W = depth.shape
    surface = depth > 0
    measured = np.isfinite(sensor) & (sensor > 0)
    dcol, lo, hi = depth_colour(depth)
    scol, _, _ = depth_colour(np.where(measured, sensor, 0.0).astype(np.float32), lo, hi)
    holes = surface & ~measured
    scol[holes] = HOLE_COLOUR
    bar = _scale_bar(H, max(48, W // 8), lo, hi)
    sep = np.full((H, 4, 3), 255, np.uint8)
    both = surface & measured
    err = np.where(both, np.where(measured, sensor, 0.0) - depth, np.nan)
    abs_err = np.abs(err[both])
    limit = _nice(max(float(np.percentile(abs_err, 95)) if abs_err.size else 0.0, 1e-3))
    panels = [rgb, sep, dcol, sep, scol, bar]
    if error:
        ecol = error_colour(err, limit)
        ecol[holes] = HOLE_COLOUR
        scale = max(0.3, H / 500)
        text = f"+-{100 * limit:g} cm" if limit >= 0.01 else f"+-{1000 * limit:g} mm"
        for colour, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
            cv2.putText(ecol, text, (3, int(12 * scale) + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale, colour, thick,
                        cv2.LINE_AA)
        panels += [sep, ecol]
    info = {"lo": lo, "hi": hi, "limit": limit, "holes": int(holes.sum()),
            "coverage": float(both.sum() / surface.sum()) if surface.any() else 0.0,
            "median_abs_error": float(np.median(abs_err)) if abs_err.size else None}
    return np.concatenate(panels, axis=1), info


def write_sensor_sheet(path, rgb, depth, sensor, error: bool = True) -> dict:
    """:func:`sensor_sheet` as a PNG, written atomically; returns its info."""
    from orchardgen import atomic
    from orchardgen.frames import encode_png

    img, info = sensor_sheet(rgb, depth, sensor, error)
    atomic.write_bytes(path, encode_png(img))
    return info


def labels_overlay(rgb: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Class colours (:data:`LABEL_COLOURS`) blended over the RGB where there is a class, the RGB dimmed elsewhere."""
    lab = LABEL_COLOURS[labels]
    return np.where((labels > 0)[:, :, None], (0.35 * rgb + 0.65 * lab).astype(np.uint8), rgb // 2)


def depth_ticks(lo: float, hi: float, n: int = 6) -> list[tuple[float, float]]:
    """(value in metres, position 0..1 along a :func:`depth_colour` ramp from near to far) of ``n`` log-spaced ticks,
    rounded to 2 significant digits."""
    out = []
    for v in np.geomspace(lo, hi, n):
        r = float(f"{v:.2g}")
        if lo <= r <= hi:
            out.append((r, float((np.log(r) - np.log(lo)) / (np.log(hi) - np.log(lo)))))
    return out


def depth_ramp(lo: float, hi: float, width: int = 512, height: int = 18) -> np.ndarray:
    """A horizontal colour ramp of :func:`depth_colour` from ``lo`` (left, near) to ``hi`` (right, far), log spaced."""
    row = np.geomspace(lo, hi, width).astype(np.float32)[None, :].repeat(height, axis=0)
    img, _, _ = depth_colour(row, lo, hi)
    return img
