"""The metric bins head with wavelet convolutions (paper 001): Haar/WTConv, bins, SSIM, fitting, save/load, runs."""

import json
import math

import numpy as np
import pytest


torch = pytest.importorskip("torch")

from orchardgen.errors import InputError  # noqa: E402
from orchardgen.train import bins, losses  # noqa: E402
from tests.helpers import DATA, ROOT  # noqa: E402


def _tiny_bins(hidden=16, seed=0, **kw):
    from transformers import DepthAnythingForDepthEstimation

    from orchardgen.train.da2 import tiny_config

    torch.manual_seed(seed)
    return bins.BinsDepth(DepthAnythingForDepthEstimation(tiny_config(hidden=hidden)), **kw)


def test_haar_then_inverse_reproduces_the_input_exactly():
    g = torch.Generator().manual_seed(0)
    for h, w in ((8, 6), (7, 10), (1, 1), (5, 3)):
        x = torch.randint(-4096, 4096, (2, 3, h, w), generator=g).float() / 64  # dyadic: every step exact
        y = bins.haar(x)
        assert y.shape == (2, 3, 4, (h + 1) // 2, (w + 1) // 2)
        assert torch.equal(bins.inverse_haar(y, (h, w)), x)
        xd = torch.randn(2, 3, h, w, generator=g, dtype=torch.float64)
        assert (bins.inverse_haar(bins.haar(xd), (h, w)) - xd).abs().max() < 1e-13
    # A constant has only the low-pass band; the transform is orthonormal (energy kept).
    y = bins.haar(torch.full((1, 1, 4, 4), 3.0))
    assert torch.all(y[:, :, 0] == 6.0) and torch.all(y[:, :, 1:] == 0)
    x = torch.randn(1, 2, 6, 8, generator=g, dtype=torch.float64)
    assert float((bins.haar(x) ** 2).sum()) == pytest.approx(float((x ** 2).sum()), rel=1e-12)


def test_wtconv_residual_and_gradients_reach_the_subband_scales():
    torch.manual_seed(0)
    wt = bins.WTConv(3)
    assert wt.band_scale.shape == (4,)
    x = torch.randn(2, 3, 9, 12)
    with torch.no_grad():
        wt.band_scale.zero_()
    assert torch.equal(wt(x), x)  # no sub-band contribution: the residual alone
    with torch.no_grad():
        wt.band_scale.fill_(0.1)
    y = wt(x)
    assert y.shape == x.shape and not torch.allclose(y, x)
    (y * torch.randn_like(y)).sum().backward()
    g = wt.band_scale.grad
    assert g is not None and torch.all(torch.isfinite(g)) and torch.all(g != 0), g
    assert wt.conv.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("spacing", bins.SPACINGS)
def test_one_hot_logits_give_the_bin_centre_and_depth_stays_in_range(spacing):
    d_min, d_max, n = 0.1, 12.0, 32
    c = bins.bin_centres(n, d_min, d_max, spacing)
    assert c.shape == (n,) and torch.all(c[1:] > c[:-1]) and c[0] > d_min and c[-1] < d_max
    step = (c[1:] - c[:-1]) if spacing == "uniform" else (c[1:] / c[:-1])
    assert torch.allclose(step, step[0].expand_as(step), rtol=1e-4)
    for k in range(n):
        z = torch.zeros(1, n, 2, 3)
        z[:, k] = 1e3
        assert torch.equal(bins.expected_depth(z, c), torch.full((1, 2, 3), float(c[k])))
        with torch.autocast("cpu", dtype=torch.bfloat16):  # AMP: the expectation stays in float32
            assert torch.equal(bins.expected_depth(z.bfloat16(), c), torch.full((1, 2, 3), float(c[k])))
    g = torch.Generator().manual_seed(0)
    z = torch.randn(4, n, 8, 8, generator=g) * 200
    d = bins.expected_depth(z, c)
    assert d.min() >= d_min and d.max() <= d_max
    head = bins.BinsHead(8, n, d_min, d_max, spacing)
    with torch.no_grad():
        for p in head.parameters():
            p.normal_(0, 5)
        out = head(torch.randn(2, 8, 6, 6, generator=g) * 1e3,
                   [torch.randn(2, 8, s, s, generator=g) * 1e3 for s in (12, 6, 3, 2)], (21, 21))
    assert out.shape == (2, 21, 21) and out.min() >= d_min and out.max() <= d_max
    with pytest.raises(ValueError):
        bins.bin_centres(8, 0.0, 5.0, "log")


def _smooth_depth(seed, n=2, h=40, w=48):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(n, 1, h, w, generator=g)
    k = torch.ones(1, 1, 7, 7) / 49
    return 1.0 + 3.0 * torch.sigmoid(3 * torch.nn.functional.conv2d(noise, k, padding=3))[:, 0]


def test_ssim_of_a_map_with_itself_is_one_and_a_shifted_copy_scores_lower():
    x = _smooth_depth(0)
    full = torch.ones_like(x, dtype=torch.bool)
    for mask in (full, _smooth_depth(1) > 2.5):
        s = losses.ssim_map(x, x, mask, dynamic_range=5.0)
        assert torch.all(s[mask] == 1.0)
        assert float(losses.ssim_loss(x, x, mask, 5.0)) == 0.0
        shifted = torch.roll(x, shifts=(2, 3), dims=(1, 2))
        ms = float(losses.ssim_map(shifted, x, mask, 5.0)[mask].mean())
        assert ms < 0.999
        loss = float(losses.ssim_loss(shifted, x, mask, 5.0))
        assert loss == pytest.approx(-math.log((1 + ms) / 2), rel=1e-5) and loss > 0
    # Pixels outside the mask take no part, in the prediction or the ground truth.
    mask = _smooth_depth(1) > 2.5
    a = losses.ssim_loss(torch.roll(x, 2, 1), x, mask, 5.0)
    b = losses.ssim_loss(torch.where(mask, torch.roll(x, 2, 1), 1e3), torch.where(mask, x, -7.0), mask, 5.0)
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    # Eq. 28 by hand at one pixel of a full mask (Gaussian 11 x 1.5 window, C1 = (0.01 L)^2, C2 = (0.03 L)^2).
    y = torch.roll(x, 1, 2)
    r = np.arange(11) - 5.0
    g1 = np.exp(-r ** 2 / 4.5)
    win = np.outer(g1, g1) / np.outer(g1, g1).sum()
    px, py = x[0, 15:26, 19:30].double().numpy(), y[0, 15:26, 19:30].double().numpy()
    mx, my = (win * px).sum(), (win * py).sum()
    vx, vy = (win * px * px).sum() - mx ** 2, (win * py * py).sum() - my ** 2
    cxy = (win * px * py).sum() - mx * my
    c1, c2 = (0.01 * 5.0) ** 2, (0.03 * 5.0) ** 2
    want = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
    got = float(losses.ssim_map(y, x, full, 5.0)[0, 20, 24])
    assert got == pytest.approx(want, abs=2e-5)
    assert float(losses.ssim_loss(x, x, torch.zeros_like(full), 5.0)) == 0.0


def test_supervised_mask_follows_the_box_modes():
    t = torch.tensor([[[True, False, False]], [[True, False, False]]])
    b = torch.tensor([[[False, True, False]], [[False, True, False]]])
    present = torch.tensor([True, False])
    assert torch.equal(losses.supervised_mask(t, b, present, "none"), t)
    for mode in ("union", "weighted", "balanced", "anchor"):
        m = losses.supervised_mask(t, b, present, mode)
        assert m.tolist() == [[[True, True, False]], [[True, False, False]]]


def test_tiny_da2_with_bins_fits_a_constant_plane():
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.loop import param_groups

    model = _tiny_bins(bins=128, d_min=0.05, d_max=20.0)
    cfg = TrainConfig(head="bins", lr=1e-3)
    opt = torch.optim.AdamW(param_groups(model, cfg), weight_decay=0.0)
    g = torch.Generator().manual_seed(1)
    gt = torch.full((2, 28, 28), 2.5)
    mask = torch.ones_like(gt, dtype=torch.bool)
    first = None
    for _ in range(30):
        pred = model(pixel_values=torch.randn(2, 3, 28, 28, generator=g)).predicted_depth
        loss = losses.silog(pred, gt, mask) + losses.ssim_loss(pred, gt, mask, 19.95)
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():  # unseen images of the same plane
        pred = model(pixel_values=torch.randn(4, 3, 28, 28, generator=g)).predicted_depth
    assert float(pred.mean()) == pytest.approx(2.5, abs=0.05), float(pred.mean())
    assert float(pred.max() - pred.min()) < 0.1
    assert float(loss.detach()) < 0.05 * first


def test_two_stage_switch_and_parameter_counts():
    from transformers import DepthAnythingForDepthEstimation

    from orchardgen.train.da2 import tiny_config

    torch.manual_seed(0)
    da2 = DepthAnythingForDepthEstimation(tiny_config(hidden=16))
    da2.head.max_depth = 8.0
    x = torch.randn(1, 3, 42, 56)
    with torch.no_grad():
        plain = da2(pixel_values=x).predicted_depth
    model = bins.BinsDepth(da2, bins=16, d_min=0.1, d_max=8.0)
    counts = model.parameter_counts()
    assert sum(counts.values()) == sum(p.numel() for p in model.parameters())
    assert counts["metric_branch"] > 0 and counts["bins_head"] > 0 and counts["relative_head"] > 0
    assert "metric branch" in bins.describe(model, 2) and "epochs 0-1 relative branch only" in bins.describe(model, 2)
    on = model(pixel_values=x).predicted_depth
    assert bins.set_metric_branch(model, False) == 1
    off = model(pixel_values=x).predicted_depth
    assert torch.equal(off, plain)  # stage 1 is the relative backbone alone: encoder, DPT neck, DPT head
    assert not torch.equal(on, off)
    off.mean().backward()
    module = [p for m in (model.head.wt, model.head.mix, model.head.metric_out, model.head.norm, model.head.logits)
              for p in m.parameters()]
    assert all(p.grad is None for p in module)  # the bins module sat out
    assert model.neck.convs[0].weight.grad is not None and model.head.relative.conv3.weight.grad is not None
    model.zero_grad(set_to_none=True)
    bins.set_metric_branch(model, True)
    with torch.no_grad():
        model.head.metric_out.weight.normal_(0, 0.5)
    model(pixel_values=x).predicted_depth.mean().backward()
    assert all(wt.band_scale.grad is not None and torch.all(wt.band_scale.grad != 0) for wt in model.head.wt)
    assert all(p.grad is None for p in model.head.relative.parameters())  # the DPT head sits out in stage 2


def test_stage_two_from_a_stage_one_run_takes_its_relative_branch(tmp_path):
    """The paper's stage 1 on other data: a DPT run's best/ as --weights of a bins run."""
    from transformers import DepthAnythingForDepthEstimation

    from orchardgen.train.config import TrainConfig
    from orchardgen.train.da2 import tiny_config
    from orchardgen.train.loop import make_model

    torch.manual_seed(3)
    stage1 = DepthAnythingForDepthEstimation(tiny_config(hidden=16))
    stage1.save_pretrained(str(tmp_path / "best"))
    model, info = make_model(TrainConfig(head="bins", bins=16), str(tmp_path / "best"))
    assert isinstance(model, bins.BinsDepth) and info["head"] == "bins"
    want = stage1.state_dict()
    got = model.state_dict()
    for k in want:  # encoder, neck and DPT head as stage 1 trained them
        mine = k.replace("head.", "head.relative.", 1) if k.startswith("head.") else k
        assert torch.equal(got[mine], want[k]), k
    x = torch.randn(1, 3, 42, 42)
    bins.set_metric_branch(model, False)
    with torch.no_grad():
        assert torch.equal(model(pixel_values=x).predicted_depth, stage1(pixel_values=x).predicted_depth)


def test_save_load_gives_identical_outputs_and_lora_keeps_the_head_trainable(tmp_path):
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.da2 import build_model, load_predictor
    from orchardgen.train.loop import apply_lora, save_best, trainable_parameters

    model = _tiny_bins(bins=24, d_min=0.2, d_max=6.0, spacing="log")
    with torch.no_grad():  # make the metric branch matter
        model.head.metric_out.weight.normal_(0, 0.3)
        for wt in model.head.wt:
            wt.band_scale.uniform_(0.5, 1.5)
    cfg = TrainConfig(head="bins", bins=24, bins_spacing="log", bins_range=(0.2, 6.0))
    x = torch.randn(2, 3, 42, 70)
    for branch in (True, False):
        bins.set_metric_branch(model, branch)
        model.eval()
        with torch.no_grad():
            want = model(pixel_values=x).predicted_depth
        run = tmp_path / f"run{branch}"
        (run / "best").mkdir(parents=True)
        save_best(run / "best", model, {"source": "tiny", "pretrained": False}, cfg, 0, {"val_rmse_per_image": 1.0})
        doc = json.loads((run / "best" / "orchardgen.json").read_text())["model_info"]
        assert doc["head"] == "bins" and doc["bins"] == 24 and doc["bins_spacing"] == "log"
        assert doc["bins_range"] == [0.2, 6.0] and doc["bins_metric_branch"] is branch
        loaded, info = build_model(str(run))
        assert isinstance(loaded, bins.BinsDepth) and info["pretrained"] is False
        loaded.eval()
        with torch.no_grad():
            assert torch.equal(loaded(pixel_values=x).predicted_depth, want)
    p = load_predictor(str(tmp_path / "runTrue"), input_size=42)
    assert p.kind == "metric"
    out = p.predict(np.zeros((1, 60, 80, 3), np.uint8))
    assert out.shape == (1, 60, 80) and np.all((out >= 0.2) & (out <= 6.0))
    plain = _tiny_bins(bins=24)
    head_neck = sum(p.numel() for m in (plain.head, plain.neck) for p in m.parameters())
    trainable, _ = trainable_parameters(apply_lora(plain, rank=2, alpha=4))
    assert trainable == head_neck + 4 * 3 * 2 * (16 + 16)


def test_bins_config_file_and_errors(tmp_path):
    from orchardgen.train import config

    cfg = config.load(ROOT / "configs" / "train_bins.toml")
    assert (cfg.head, cfg.bins, cfg.bins_spacing, cfg.bins_range) == ("bins", 128, "uniform", None)
    assert cfg.ssim_weight == 1.0 and cfg.bins_relative_epochs == 1
    assert config.load(ROOT / "configs" / "train_default.toml").ssim_weight == 0.0
    base = (DATA / "train_tiny.toml").read_text()
    for model_keys, loss_keys, msg in (
            ('head = "bins"\nbins_spacing = "log"\nbins_range = [0.0, 5.0]', "", "model.bins_range"),
            ('bins_relative_epochs = 1', "", "model.bins_relative_epochs: only for head"),
            ('head = "bins"\nbins = 1', "", "model.bins"),
            ('head = "bins"\nbins_spacing = "cubic"', "", "model.bins_spacing"),
            ('head = "bins"', "ssim_weight = -1", "loss.ssim_weight")):
        bad = tmp_path / "bad.toml"
        bad.write_text(base.replace('[model]\n', f'[model]\n{model_keys}\n')
                       + (f"\n[loss]\n{loss_keys}\n" if loss_keys else ""))
        with pytest.raises(InputError, match=msg):
            config.load(bad)


