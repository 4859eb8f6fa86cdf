"""Fisheye metric depth (paper 002, DepthFisheye): the camera embedding, the distortion-aware adapters, the
ScaleFormer head, and training / predicting / evaluating on rendered fisheye frames."""

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from orchardgen import fisheye  # noqa: E402
from orchardgen.errors import InputError  # noqa: E402
from orchardgen.train import daa, fisheye_embed  # noqa: E402
from tests.helpers import ROOT  # noqa: E402

CONFIG = ROOT / "configs" / "fisheye_daa.toml"


def _lenses(W=120, H=90):
    poly, _ = fisheye.from_opencv(40.0, 40.0, (W - 1) / 2, (H - 1) / 2, [0.05, -0.01, 0.002, -0.0003], W, H, 160.0)
    return {
        "equidistant": fisheye.FisheyeLens("fisheye_equidistant", W, H, math.radians(180)),
        "equisolid": fisheye.FisheyeLens("fisheye_equisolid", W, H, math.radians(170), lens_mm=9.0),
        "polynomial": poly,
    }


# ------------------------------------------------------------------------------------ camera embedding

@pytest.mark.parametrize("order", [3, 5])
def test_spherical_harmonics_are_orthonormal_on_the_sphere(order):
    z, w = np.polynomial.legendre.leggauss(2 * order + 4)  # exact for these polynomial degrees
    n_phi = 4 * order + 8
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    Z, P = np.meshgrid(z, phi, indexing="ij")
    s = np.sqrt(1 - Z * Z)
    dirs = np.stack([s * np.cos(P), s * np.sin(P), Z], axis=-1).reshape(-1, 3)
    weights = (np.repeat(w[:, None], n_phi, axis=1) * (2 * np.pi / n_phi)).reshape(-1)
    Y = fisheye_embed.real_sh(dirs, order)
    assert Y.shape[1] == fisheye_embed.channels(order) == (order + 1) ** 2
    gram = (Y * weights[:, None]).T @ Y
    assert np.abs(gram - np.eye(len(gram))).max() < 1e-3
    assert Y[0, 0] == pytest.approx(0.5 / math.sqrt(math.pi))


@pytest.mark.parametrize("name", ["equidistant", "equisolid", "polynomial"])
def test_embedding_rays_round_trip_through_the_lens(name):
    lens = _lenses()[name]
    H, W = lens.height, lens.width
    resized, window = (84, 112), (7, 10, 56, 70)  # a resize and a crop, as the training loader makes
    rays, ok = fisheye_embed.input_rays(lens, H, W, resized, window)
    u, v = fisheye_embed.input_pixels(H, W, resized, window)
    assert ok.mean() > 0.5 and np.allclose(np.linalg.norm(rays, axis=-1), 1.0)
    px, inside = fisheye.project(lens, rays[ok])
    assert inside.all()
    assert np.abs(px - np.stack([u[ok], v[ok]], axis=1)).max() < 1e-6
    # The flipped sample is the mirrored camera: columns reversed, x negated.
    fr, fok = fisheye_embed.input_rays(lens, H, W, resized, window, flip=True)
    assert np.array_equal(fok, ok[:, ::-1])
    assert np.allclose(fr, rays[:, ::-1] * [-1, 1, 1])
    # The embedding: 16 channels on the patch grid, the patch means of the per-pixel harmonics, 0 outside.
    emb = fisheye_embed.camera_embedding(lens, H, W, resized, window, order=3, patch=14)
    assert emb.shape == (16, 4, 5) and emb.dtype == np.float32
    per_pixel = fisheye_embed.real_sh(rays.reshape(-1, 3), 3).reshape(56, 70, 16) * ok[..., None]
    assert np.allclose(emb[:, 1, 2], per_pixel[14:28, 28:42].mean(axis=(0, 1)), atol=1e-6)


def test_pinhole_frames_embed_their_K():
    K = np.array([[100.0, 0, 59.5], [0, 100.0, 44.5], [0, 0, 1]])
    frame = {"camera_model": "pinhole", "K": K, "camera_params": {}}
    lens = fisheye_embed.frame_lens(frame)
    rays, ok = fisheye_embed.input_rays(lens, 90, 120, (90, 120))
    assert ok.all()
    uv = rays @ K.T
    u, v = fisheye_embed.input_pixels(90, 120, (90, 120))
    assert np.allclose(uv[..., 0] / uv[..., 2], u) and np.allclose(uv[..., 1] / uv[..., 2], v)
    fish = {"camera_model": "fisheye_equisolid", "camera_params": _lenses()["equisolid"].to_dict(), "K": K}
    assert isinstance(fisheye_embed.frame_lens(fish), fisheye.FisheyeLens)


# ------------------------------------------------------------------------------------------ the model

def _inputs(n=2, h=56, w=84, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, h, w, generator=g), torch.randn(n, 16, h // 14, w // 14, generator=g)


def _cfg(**over):
    from orchardgen.train import config

    c = config.load(CONFIG)
    c.daa_rank = 4
    for k, v in over.items():
        setattr(c, k, v)
    return c


def test_zero_projector_adapted_model_equals_the_frozen_base_and_only_adapters_and_head_train():
    x, cam = _inputs()
    with torch.no_grad():
        base = daa.tiny_base("relative", seed=3).eval()
        want = base(pixel_values=x).predicted_depth
        metric = daa.tiny_base("metric", seed=4).eval()
        want_metric = metric(pixel_values=x).predicted_depth
    model, _ = daa.make_model(_cfg(seed=3))
    model.eval()
    with torch.no_grad():
        out = model(x, camera=cam)
        assert torch.equal(out.disparity, want)  # bit for bit: the adapters add exactly zero
        assert out.predicted_depth.shape == want.shape and (out.predicted_depth > 0).all()
        only = daa.DAADepth(metric, head="dpt", rank=4)
        assert torch.equal(only(x, camera=cam).predicted_depth, want_metric)
    with pytest.raises(ValueError, match="camera embedding"):
        model(x)

    from orchardgen.train import losses
    from orchardgen.train.loop import param_groups

    cfg = _cfg(seed=3)
    model.train()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = torch.optim.AdamW(param_groups(model, cfg), weight_decay=0.0)
    gt = 1.0 + torch.rand(2, 56, 84)
    for _ in range(2):  # the first step moves the zero projector, the second the rest
        pred = model(x, camera=cam).predicted_depth
        mask = torch.ones_like(gt, dtype=torch.bool)
        loss = 10 * losses.silog(pred, gt, mask) + losses.masked_l1(pred, gt, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed and all(n.startswith(("adapters.", "scale_head.")) for n in changed), changed
    assert {"adapters.out_proj.weight", "adapters.b", "scale_head.out.weight"} <= changed
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == {n for n in before if n.startswith(("adapters.", "scale_head."))}


class _FixedDisparity(torch.nn.Module):
    """Stands in for the DPT head: the disparity k / GT of the batch at hand."""

    def __init__(self):
        super().__init__()
        self.value = None

    def forward(self, levels, gh, gw):
        return self.value


@pytest.mark.slow
def test_scale_head_alone_recovers_the_disparity_scale():
    from orchardgen.train import losses

    k = 4.0  # disparity = k / GT, so metric depth = GT needs scale 1/k
    model = daa.DAADepth(daa.tiny_base("relative", seed=1), head="scaleformer", rank=4)
    model.head = _FixedDisparity()
    for n, p in model.named_parameters():
        p.requires_grad_(n.startswith("scale_head."))
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=0.03)
    g = torch.Generator().manual_seed(0)
    for step in range(200):
        x = torch.randn(4, 3, 28, 28, generator=g)
        cam = torch.randn(4, 16, 2, 2, generator=g)
        gt = 0.5 + 4.5 * torch.rand(4, 28, 28, generator=g)
        model.head.value = k / gt
        out = model(x, camera=cam)
        mask = torch.ones_like(gt, dtype=torch.bool)
        loss = 10 * losses.silog(out.predicted_depth, gt, mask) + losses.masked_l1(out.predicted_depth, gt, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        for grp in opt.param_groups:
            grp["lr"] = 0.03 * (1 - step / 200)
    with torch.no_grad():
        gt = 0.5 + 4.5 * torch.rand(4, 28, 28, generator=g)
        model.head.value = k / gt
        out = model(torch.randn(4, 3, 28, 28, generator=g), camera=torch.randn(4, 16, 2, 2, generator=g))
    assert (1 / out.scale).numpy() == pytest.approx(k, rel=0.02)
    assert torch.allclose(out.predicted_depth, gt, rtol=0.02)


def test_parameter_counts_of_a_vit_s_sized_model():
    """The paper (Table 4, ViT-S): DAA 1.01 M, SFH 0.09 M; the rank is not given (r = 32 here)."""
    def n(m):
        return sum(p.numel() for p in m.parameters())

    adapters = daa.DistortionAwareAdapters(12, 384, 16, rank=32, grid=(37, 37))
    head = daa.ScaleFormerHead(384, layers=1)
    assert n(adapters) == 975_744 and abs(n(adapters) / 1.01e6 - 1) < 0.05
    assert n(head) == 91_457 and abs(n(head) / 0.09e6 - 1) < 0.05


def test_configuration_checks(tmp_path):
    from orchardgen.train import config

    text = CONFIG.read_text()
    for old, new, where in [('adapter = "daa"', 'adapter = "none"', "model.head"),
                            ('head = "scaleformer"', 'head = "lite_fpn"', "model.adapter"),
                            ("enabled = false", "enabled = true", "lora.enabled")]:
        p = tmp_path / "c.toml"
        p.write_text(text.replace(old, new, 1))
        with pytest.raises(InputError) as exc:
            config.load(p)
        assert str(exc.value).startswith(f"{p}: {where}") and "\n" not in str(exc.value)
    cfg = config.load(CONFIG)
    assert (cfg.adapter, cfg.head, cfg.sh_order, cfg.silog_weight, cfg.l1_weight) == ("daa", "scaleformer", 3, 10.0, 1.0)


def test_save_load_and_the_predictor_uses_each_frames_lens(tmp_path):
    from orchardgen.train.da2 import DA2Predictor, build_model

    model, info = daa.make_model(_cfg(seed=2))
    with torch.no_grad():
        model.adapters.out_proj.weight.normal_(0, 0.1)  # a trained adapter: not the base any more
    d = tmp_path / "best"
    d.mkdir()
    daa.save(model, d)
    (d / "orchardgen.json").write_text(json.dumps({"model_info": {**info, **daa.head_info(model)}}))
    loaded, info2 = build_model(str(d))
    assert isinstance(loaded, daa.DAADepth) and info2["depth_kind"] == "frame"
    x, cam = _inputs()
    with torch.no_grad():
        assert torch.equal(loaded.eval()(x, camera=cam).predicted_depth, model.eval()(x, camera=cam).predicted_depth)
    p = DA2Predictor(loaded, info2, input_size=56)
    assert p.kind == "metric" and p.needs_camera and "camera_params" in p.frame_columns
    lens = _lenses(84, 56)["equidistant"]
    frame = {"camera_model": lens.model, "camera_params": lens.to_dict(), "K": np.eye(3), "height": 56, "width": 84}
    img = np.random.default_rng(0).integers(0, 255, (1, 56, 84, 3), dtype=np.uint8)
    with pytest.raises(InputError, match="lens"):
        p.predict(img)
    p.use_frame(frame)
    out = p.predict(img)
    assert out.shape == (1, 56, 84) and np.isfinite(out).all() and (out > 0).all()
    with pytest.raises(InputError, match="tiling"):
        p.predict(img[:, :28, :42])


def test_pinhole_and_fisheye_samples_carry_their_camera_embedding():
    from orchardgen.train.data import to_sample

    rng = np.random.default_rng(0)
    lens = _lenses(120, 90)["equisolid"]
    base = {"rgb": rng.integers(0, 255, (90, 120, 3), dtype=np.uint8), "depth": np.full((90, 120), 2.0, np.float32),
            "labels": np.ones((90, 120), np.uint8), "frame_id": "f", "box_present": False}
    fish = {**base, "camera_model": lens.model, "camera_params": lens.to_dict(), "K": fisheye.linear_K(lens)}
    pin = {**base, "camera_model": "pinhole", "camera_params": {}, "K": np.array([[90.0, 0, 59.5], [0, 90, 44.5],
                                                                                   [0, 0, 1]])}
    for f in (fish, pin):
        s = to_sample(f, 56, rng, camera_order=3)
        assert s["camera"].shape == (16, 4, 4) and torch.isfinite(s["camera"]).all()
        assert "camera" not in to_sample(f, 56, rng)
    full = to_sample(fish, 56, None, camera_order=3)  # validation: the whole resized frame
    assert full["camera"].shape[1:] == (full["image"].shape[1] // 14, full["image"].shape[2] // 14)


# ---------------------------------------------------------------------- rendered fisheye frames, end to end


def test_the_shipped_fisheye_recipe_loads():
    from orchardgen.dataset import recipe

    r = recipe.load(ROOT / "datasets" / "fisheye.toml")
    assert r.resolution == (518, 518) and set(r.camera_sets) == {"equidistant", "equisolid"}


