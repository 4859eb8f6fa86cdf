"""Tiled inference: reconstruction, partition of unity, seams, batch equivalence, odd sizes."""

import cv2
import numpy as np
import pytest

from orchardgen.depth import predictor as predictors
from orchardgen.depth import tiling


def _image(h, w, seed=0):
    """A smooth random RGB image with some edges."""
    rng = np.random.default_rng(seed)
    small = rng.random((max(2, h // 8), max(2, w // 8), 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img[h // 3: h // 3 + 3, :] = 0.9  # a thin bright branch
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


@pytest.mark.parametrize("shape", [(120, 160), (97, 161), (121, 83)])
def test_reconstructs_the_known_function(shape):
    img = _image(*shape)
    f = predictors.LumaPredictor().predict(img[None])[0].astype(np.float64)
    # A metric predictor whose output is a local function of the image: tiling changes nothing.
    out = tiling.tiled_predict(img, predictors.LumaPredictor())
    assert out["final"].shape == shape
    assert np.abs(out["final"] - f).max() <= 1e-5 * np.ptp(f)
    # A relative predictor re-standardises every tile: matching to the base map must undo that.
    out = tiling.tiled_predict(img, predictors.RelativeLumaPredictor())
    target = (f - f.mean()) / f.std()
    assert np.abs(out["final"] - target).max() <= 1e-5 * np.ptp(target)
    for g, m in out["grids"].items():
        assert np.abs(m - target).max() <= 1e-5 * np.ptp(target), g


@pytest.mark.parametrize("shape", [(1080, 1920), (120, 160), (97, 161), (33, 59)])
@pytest.mark.parametrize("overlap", [0.5, 0.1, 0.3])
def test_blend_weights_sum_to_one(shape, overlap):
    h, w = shape
    for g in (4, 8):
        tiles, (th, tw), wy, wx = tiling.layout(h, w, g, overlap)
        s = np.zeros((h, w))
        for iy, ix, y, x in tiles:
            s[y:y + th, x:x + tw] += np.outer(wy[iy], wx[ix])
        assert np.abs(s - 1).max() < 1e-12, (shape, overlap, g)


def test_tile_counts_and_calls():
    opt1 = tiling.TileOptions(batch=1)
    assert [len(tiling.layout(1080, 1920, g, 0.5)[0]) for g in (4, 8)] == [49, 225]
    assert tiling.calls_per_frame(1080, 1920, opt1) == 275
    assert tiling.calls_per_frame(1080, 1920, tiling.TileOptions(batch=16)) == 1 + 4 + 15
    p = predictors.LumaPredictor()
    tiling.tiled_predict(_image(120, 160), p, tiling.TileOptions(batch=16))
    assert p.calls == tiling.calls_per_frame(120, 160, tiling.TileOptions(batch=16))


def _steps(residual, cols):
    """Largest |step| of a map across the given column boundaries, and the 99.9th percentile elsewhere."""
    d = np.abs(np.diff(residual, axis=1))
    cols = [c for c in sorted(set(cols)) if 0 <= c < d.shape[1]]
    return d[:, cols].max(), np.percentile(np.delete(d, cols, axis=1), 99.9)


def test_no_seams_with_a_non_affine_distortion():
    img = _image(120, 160, seed=3)
    p = predictors.VignettePredictor()
    base = p.predict(img[None])[0].astype(np.float64)
    blended, _ = tiling.fuse_grid(img, base, p, 4, tiling.TileOptions(grids=(4,)))
    tiles, (th, tw), wy, wx = tiling.layout(120, 160, 4, 0.5)
    xs = sorted({x for _, _, _, x in tiles})
    # The image content is common to the base and the tiles: what is left over must be smooth where tiles end.
    borders = [x + tw - 1 for x in xs[:-1]] + [x - 1 for x in xs[1:]]
    jump, inner = _steps(blended - base, borders)
    assert jump <= 1.5 * inner, (jump, inner)
    # The same matched tiles pasted without blending (each owns its central half) do show steps there.
    hard = np.zeros((120, 160))
    preds = p.predict(np.stack([img[y:y + th, x:x + tw] for _, _, y, x in tiles]))
    for (iy, ix, y, x), t in zip(tiles, preds):
        t = tiling._match(t, base[y:y + th, x:x + tw], "mean_std")
        hard[y + th // 4: y + th - th // 4, x + tw // 4: x + tw - tw // 4] = \
            t[th // 4: th - th // 4, tw // 4: tw - tw // 4]
    c0, c1 = tw // 4, 160 - tw // 4  # the part the central halves cover
    cuts = [x + tw // 4 - 1 - c0 for x in xs[1:]]
    jump, inner = _steps((hard - base)[th // 4: 120 - th // 4, c0:c1], cuts)
    assert jump > 3 * inner, (jump, inner)


def test_batch_equivalence_exact_for_test_predictor():
    img = _image(97, 161)
    for cls in (predictors.RelativeLumaPredictor, predictors.VignettePredictor):
        a = tiling.tiled_predict(img, cls(), tiling.TileOptions(batch=1))["final"]
        b = tiling.tiled_predict(img, cls(), tiling.TileOptions(batch=16))["final"]
        assert np.array_equal(a, b)


def test_batch_equivalence_float32_network():
    pytest.importorskip("torch")
    from orchardgen.train.da2 import load_predictor

    img = _image(60, 84)
    p = load_predictor("da2-tiny", input_size=28)
    a = tiling.tiled_predict(img, p, tiling.TileOptions(batch=1))["final"].astype(np.float64)
    b = tiling.tiled_predict(img, p, tiling.TileOptions(batch=16))["final"].astype(np.float64)
    assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_edge_mask_range_and_options():
    img = np.full((300, 400, 3), 120, np.uint8)
    img[:, 300:] = _image(300, 100)  # texture on the right, flat on the left
    m = tiling.edge_mask(img, "abs")  # orchardgen's earlier mask, now `--edge-mask abs`
    assert m.shape == (300, 400) and m.min() >= 0 and m.max() == pytest.approx(0.999)
    assert m[:, :60].max() < 0.2  # far from any edge the fine grid is not used
    from orchardgen.errors import InputError

    for bad in (tiling.TileOptions(grids=()), tiling.TileOptions(overlap=1.0), tiling.TileOptions(match="x")):
        with pytest.raises(InputError):
            bad.check()


def _notebook_blur(a, sigma):
    """scipy.ndimage.gaussian_filter(a, sigma) as the notebook calls it (truncate 4, mode 'reflect'), by hand."""
    r = int(4.0 * sigma + 0.5)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    for axis in (0, 1):
        pad = [(0, 0), (0, 0)]
        pad[axis] = (r, r)
        p = np.pad(a, pad, mode="symmetric")  # scipy's 'reflect' (d c b a | a b c d)
        n = a.shape[axis]
        a = sum(k[i] * np.take(p, np.arange(i, i + n), axis=axis) for i in range(2 * r + 1))
    return a


def _notebook_mask(im):
    """TilingZoeDepth v3's mask, step by step: grey = mean over channels; blur(20) − grey; ÷ max;
    blur(40); ×5; clip [0, 0.999]."""
    grey_im = np.mean(im, axis=2)
    d = _notebook_blur(grey_im, 20) - grey_im
    d = d / np.max(d)
    d = _notebook_blur(d, 40)
    d *= 5
    return np.clip(d, 0, 0.999)


def _line_image(h=360, w=640, x0=150, width=3, fg=40, bg=200):
    img = np.full((h, w, 3), bg, np.uint8)
    img[:, x0:x0 + width] = fg
    return img


def test_signed_edge_mask_is_the_notebooks():
    img = _line_image()
    m = tiling.edge_mask(img)
    assert m.shape == img.shape[:2] and m.dtype == np.float64
    assert 150 <= int(m[0].argmax()) <= 152  # peaks on the dark line...
    assert m[:, 150:153].min() > 1e4 * max(m[:, 450:].max(), 1e-12)  # ...and is about zero away from it
    assert np.abs(m - _notebook_mask(img)).max() <= 1e-6
    # The notebook's steps amount to a band-pass of the grey image at σ ≈ 40–45 px scaled by 5 / the finest
    # dark contrast: one 3-px line reaches only ≈0.017; a dark blob of radius 80 px crosses 0.5.
    assert 0.01 < m[:, 150:153].min() < 0.03
    blob = np.full((400, 640, 3), 200, np.uint8)
    cv2.circle(blob, (320, 200), 80, (40, 40, 40), -1)
    mb = tiling.edge_mask(blob)
    assert mb[200, 320] > 0.5 and mb[:, :100].max() < 1e-3
    assert np.abs(mb - _notebook_mask(blob)).max() <= 1e-6
    # A light line on a dark background is no dark structure: the signed mask stays near zero on it where
    # the absolute one fires.
    inv = 255 - img
    assert tiling.edge_mask(inv)[:, 150:153].max() < 1e-3 and tiling.edge_mask(inv, "abs")[:, 150:153].min() > 0.2
    # An image with texture, dark lines and an odd size (kernel radius > image size: repeated mirroring).
    tex = _image(97, 131, seed=4)
    tex[40:42, :] = 10
    tex[:, 70:71] = 5
    assert np.abs(tiling.edge_mask(tex) - _notebook_mask(tex)).max() <= 1e-6
    assert np.array_equal(tiling.edge_mask(np.full((50, 60, 3), 90, np.uint8)), np.zeros((50, 60)))
    from orchardgen.errors import InputError

    with pytest.raises(InputError, match="--edge-mask"):
        tiling.TileOptions(edge_mask="sobel").check()


def test_tiled_predict_uses_the_chosen_mask():
    img = _line_image(120, 200, x0=60)
    p = predictors.load("test-relative")
    out = {k: tiling.tiled_predict(img, p, tiling.TileOptions(grids=(2, 4), batch=8, edge_mask=k)) for k in ("signed", "abs")}
    assert np.array_equal(out["signed"]["mask"], tiling.edge_mask(img))
    assert np.array_equal(out["abs"]["mask"], tiling.edge_mask(img, "abs"))


