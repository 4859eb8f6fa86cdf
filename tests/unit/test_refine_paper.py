"""The paper's refiner settings and architectures (#17): arch = "paper" (the seed's stereo U-Net and DINOv2
RGB-D refiner: channel ladder, BatchNorm, bilinear up, fusion V·C → C, tapped blocks, depth side branch),
parameter counts, weight decay / optimizer / warm-up in epochs / batches of view groups, the size rules,
configs/paper/refine.toml, and `refine sweep` forwarding its options to every run."""


import pytest

torch = pytest.importorskip("torch")

from orchardgen.errors import InputError  # noqa: E402
from orchardgen.refine.config import RefineConfig  # noqa: E402
from orchardgen.refine.models import (PaperDinoRefiner, PaperStereoUNet, StereoUNet, paper_widths,  # noqa: E402
                                      parameter_counts, side_widths, tap_layers, tiny_dino)
from tests.helpers import ROOT  # noqa: E402


def _inputs(B, V, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, V, 3, H, W, generator=g), torch.rand(B, V, 1, H, W, generator=g) * 3 + 1


def _dino(layers=2):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    return Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=layers, num_attention_heads=2,
                                    intermediate_size=64, patch_size=14, image_size=112))


# ---------------------------------------------------------------------- the paper CNN


def test_paper_cnn_channel_ladder_bottleneck_and_batchnorm():
    assert paper_widths(64, 4) == [64, 128, 256, 512, 512]  # four downsamplings, bottleneck 512 at H/16
    for base, levels in ((8, 4), (4, 3), (16, 2)):
        assert paper_widths(base, levels) == [base * 2 ** min(i, levels - 1) for i in range(levels + 1)]
    V, B, H, W = 4, 2, 64, 96
    m = PaperStereoUNet(V, base=8, levels=4)
    rgb, d = _inputs(B, V, H, W)
    feats = m.encode(rgb, d)
    assert [tuple(f.shape) for f in feats] == [(B * V, paper_widths(8, 4)[i], H // 2 ** i, W // 2 ** i)
                                               for i in range(5)]
    assert feats[-1].shape[1:] == (64, H // 16, W // 16)  # 8·base at H/16
    norms = [type(x) for x in m.modules() if "Norm" in type(x).__name__]
    assert norms and set(norms) == {torch.nn.BatchNorm2d}
    fuse = m.decoder.fuse
    assert (fuse.in_channels, fuse.out_channels, fuse.kernel_size) == (V * 64, 64, (1, 1))  # V·C → C
    out = m(rgb, d)
    assert out.shape == (B, V, H, W) and torch.all(out > 0)
    out.mean().backward()
    assert all(p.grad is not None for p in m.parameters())
    full = PaperStereoUNet(6, base=64, levels=4)  # the paper's: 512 at the bottleneck, fusion 6·512 → 512
    assert full.enc[-1][3].out_channels == 512
    assert (full.decoder.fuse.in_channels, full.decoder.fuse.out_channels) == (6 * 512, 512)
    assert parameter_counts(full)["frozen"] == 0


@pytest.mark.parametrize("kind", ["cnn", "dino"])
@pytest.mark.parametrize("inputs", ["rgbd", "rgb", "depth"])
def test_paper_fusion_on_mixes_views_off_keeps_them_apart(kind, inputs):
    V, H, W = 4, 112, 112

    def make(fusion):
        torch.manual_seed(1)
        if kind == "cnn":
            m = PaperStereoUNet(V, inputs=inputs, base=4, levels=4, fusion=fusion)
        else:
            m = PaperDinoRefiner(tiny_dino(), V, inputs=inputs, base=4, levels=4, fusion=fusion)
        for bn in m.modules():  # BatchNorm statistics of the inputs (eval mode then normalises as trained)
            if isinstance(bn, torch.nn.BatchNorm2d):
                bn.momentum = None
        with torch.no_grad():
            m.train()(rgb, d)
        return m.eval()

    rgb, d = _inputs(1, V, H, W)
    rgb2, d2 = rgb.clone(), d.clone()
    rgb2[:, 3] = torch.randn_like(rgb2[:, 3])
    d2[:, 3] = d2[:, 3] * 1.7
    for fusion, independent in ((False, True), (True, False)):
        m = make(fusion)
        seen = []  # what the first decoder block gets of the bottleneck (upsampled), per view
        c = m.widths[-1] if kind == "cnn" else m.skip_channels[-1]
        m.decoder.dec[0].register_forward_pre_hook(lambda mod, args: seen.append(args[0][:, :c].clone()))
        with torch.no_grad():
            a, b = m(rgb, d), m(rgb2, d2)
        (x, y) = seen
        change = ((x[:3] - y[:3]).abs().max() / x[:3].std()).item()
        assert (change == 0) is independent and (independent or change > 1e-2), (kind, inputs, fusion, change)
        assert torch.equal(a[:, :3], b[:, :3]) is independent, (kind, inputs, fusion)
        assert not torch.allclose(a[:, 3], b[:, 3])


@pytest.mark.parametrize("arch", ["compact", "paper"])
def test_a_batch_of_groups_is_the_groups_one_by_one(arch):
    """Fusion mixes the views of a group, never the groups of a batch (eval mode: BatchNorm's running stats)."""
    V, H, W = 2, 48, 64
    torch.manual_seed(0)
    m = (PaperStereoUNet if arch == "paper" else StereoUNet)(V, base=4, levels=3, fusion=True).eval()
    rgb, d = _inputs(3, V, H, W)
    with torch.no_grad():
        together = m(rgb, d)
        apart = torch.cat([m(rgb[b:b + 1], d[b:b + 1]) for b in range(3)])
    assert torch.allclose(together, apart, atol=1e-5)


# ---------------------------------------------------------------------- the paper DINOv2 refiner


def test_dino_taps_for_24_and_12_layers():
    assert tap_layers(24) == [5, 11, 17, 23]
    assert tap_layers(12) == [2, 5, 8, 11]
    assert tap_layers(2) == [0, 0, 0, 1]  # the tiny random encoder: the last block is still the last tap
    m = PaperDinoRefiner(_dino(12), 2, base=4, levels=4)
    assert m.taps == [2, 5, 8, 11]
    # Each projection sees its tapped block's output (layer-normed patch tokens on the patch grid).
    seen = {}
    for i, proj in enumerate(m.rgb_proj):
        proj.register_forward_hook(lambda mod, args, out, i=i: seen.__setitem__(i, args[0].detach()))
    rgb, d = _inputs(1, 2, 112, 112)
    m.eval()
    with torch.no_grad():
        m(rgb, d)
        hidden = m.dino(pixel_values=rgb.reshape(2, 3, 112, 112), output_hidden_states=True).hidden_states
    for i, layer in enumerate([2, 5, 8, 11]):
        want = m.dino.layernorm(hidden[layer + 1])[:, 1:].transpose(1, 2).reshape(2, 32, 8, 8)
        assert torch.allclose(seen[i], want, atol=1e-6)


def test_dino_side_branch_shapes_skips_and_frozen_encoder():
    assert side_widths(64) == [32, 64, 128]
    V, B, H, W, base = 2, 2, 112, 224, 8
    m = PaperDinoRefiner(tiny_dino(), V, base=base, levels=4)
    rgb, d = _inputs(B, V, H, W)
    side = []
    x = torch.log(d.reshape(B * V, 1, H, W).clamp_min(1e-3))
    for i, block in enumerate(m.side_enc):
        x = block(x if i == 0 else torch.nn.functional.max_pool2d(x, 2))
        side.append(tuple(x.shape))
    assert side == [(B * V, c, H // 2 ** i, W // 2 ** i) for i, c in enumerate(side_widths(base))]
    w = paper_widths(base, 4)
    # Skips: side branch alone at H; DINOv2 projection ⊕ side branch at H/2 and H/4; projection below.
    assert m.skip_channels == [4, w[1] + 8, w[2] + 16, w[3], w[4]]
    feats = m.encode(rgb, d)
    assert [tuple(f.shape) for f in feats] == [(B * V, c, H // 2 ** i, W // 2 ** i)
                                               for i, c in enumerate(m.skip_channels)]
    assert any(isinstance(x, torch.nn.BatchNorm2d) for x in m.side_enc.modules())
    out = m(rgb, d)
    assert out.shape == (B, V, H, W) and torch.all(out > 0)
    out.mean().backward()
    assert all(p.grad is None for p in m.dino.parameters())
    assert all(p.grad is not None for p in m.parameters() if p.requires_grad)
    counts = parameter_counts(m)
    assert counts["frozen"] == sum(p.numel() for p in m.dino.parameters()) > 0
    assert counts["trainable"] == sum(p.numel() for n, p in m.named_parameters() if not n.startswith("dino."))
    assert PaperDinoRefiner(tiny_dino(), V, inputs="rgb", base=base, levels=4).skip_channels[0] == 0  # no branch
    depth_only = PaperDinoRefiner(tiny_dino(), V, inputs="depth", base=base, levels=4)
    assert depth_only.dino is None and parameter_counts(depth_only)["frozen"] == 0
    assert depth_only(rgb, d).shape == (B, V, H, W)


# ---------------------------------------------------------------------- settings


def test_size_rules_and_warmup_checks():
    RefineConfig(pred="p", arch="paper", levels=4, width=512, height=280).check()  # the paper's: padded inside
    RefineConfig(pred="p", arch="paper", levels=4, model="dino", width=512, height=280).check()
    for kw, msg in [(dict(width=512, height=8), "at least 16"), (dict(width=15, height=280, model="dino"),
                                                                   "at least 16")]:
        with pytest.raises(InputError, match=f"^--size: width and height must be {msg}") as exc:
            RefineConfig(pred="p", arch="paper", levels=4, **kw).check()
        assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match="^--size: width and height must be multiples of 8 and of 14"):
        RefineConfig(pred="p", model="dino", width=100, height=56).check()  # compact: exact multiples
    with pytest.raises(InputError, match="^warmup_epochs: one warm-up only"):
        RefineConfig(pred="p", warmup_epochs=2).check()  # warmup_steps keeps its default 10
    RefineConfig(pred="p", warmup_epochs=2, warmup_steps=0).check()


def test_config_files_paper_values_and_one_line_errors(tmp_path):
    from orchardgen.refine import config

    r = config.load(ROOT / "configs" / "paper" / "refine.toml", "x")
    assert (r.arch, r.base, r.levels, r.optimizer, r.lr, r.weight_decay, r.warmup_epochs, r.warmup_steps, r.clip,
            r.batch_size, r.epochs, r.patience, r.select) == (
        "paper", 64, 4, "adam", 3e-5, 1e-4, 5, 0, 1.0, 2, 80, 10, "rmse")
    r.check()
    r.model = "dino"
    r.check()  # one size for both refiners
    assert config.load(ROOT / "configs" / "refine_default.toml", "x") == RefineConfig(pred="x")
    p = tmp_path / "r.toml"
    p.write_text('schema = "orchardgen.refine/1"\nwarmup_epochs = 3\n')
    c = config.load(p, "x")
    assert (c.warmup_epochs, c.warmup_steps) == (3, 0)  # the file warms up in epochs only
    for body, msg in [("warmup_epochs = 3\nwarmup_steps = 4\n", "warmup_epochs: one warm-up only"),
                      ('arch = "paper"\nlevels = 4\nwidth = 12\nheight = 280\n', "width: width and height must be"
                                                                                 " at least 16"),
                      ('optimizer = "sgd"\n', "optimizer: must be one of adam, adamw"),
                      ("batch_size = 0\n", "batch_size: must be an integer >= 1")]:
        p.write_text('schema = "orchardgen.refine/1"\n' + body)
        with pytest.raises(InputError) as exc:
            config.load(p, "x")
        assert str(exc.value).startswith(f"{p}: {msg}") and "\n" not in str(exc.value), str(exc.value)


def test_optimizer_weight_decay_and_warmup_epochs():
    from orchardgen.refine.train import lr_at, make_optimizer

    params = [torch.nn.Parameter(torch.zeros(3))]
    cfg = RefineConfig(pred="p", lr=3e-5, weight_decay=1e-4, warmup_epochs=5, warmup_steps=0)
    opt = make_optimizer(cfg, params)
    assert type(opt) is torch.optim.Adam and opt.param_groups[0]["weight_decay"] == 1e-4
    assert type(make_optimizer(RefineConfig(pred="p", optimizer="adamw", weight_decay=0.01), params)) \
        is torch.optim.AdamW
    assert make_optimizer(RefineConfig(pred="p"), params).param_groups[0]["weight_decay"] == 0.0  # today's
    spe = 3  # steps per epoch: 5 epochs of warm-up = 15 steps
    assert [lr_at(cfg, k, spe) for k in (0, 6, 14, 15, 100)] == pytest.approx(
        [3e-5 / 15, 3e-5 * 7 / 15, 3e-5, 3e-5, 3e-5])
    steps = RefineConfig(pred="p", lr=1e-3)  # today's: 10 warm-up steps
    assert [lr_at(steps, k, spe) for k in (0, 9, 50)] == pytest.approx([1e-4, 1e-3, 1e-3])
    none = RefineConfig(pred="p", warmup_steps=0)
    assert lr_at(none, 0, spe) == none.lr


# ---------------------------------------------------------------------- runs on the tiny dataset


def test_paper_refiners_take_any_working_size():
    """The paper's 280×512 is not a multiple of 16 (nor of 14): the paper refiners pad the views to the next
    multiple of 2**levels (replicate), crop the output back, and give the DINOv2 the nearest patch grid.
    Padding never reaches the kept pixels' values through anything but the convolutions' context: the
    padded forward equals the unpadded one on an input that is already a multiple."""
    from orchardgen.refine.models import padded

    assert (padded(280, 4), padded(512, 4), padded(288, 4)) == (288, 512, 288)
    torch.manual_seed(0)
    B, V, H, W = 1, 2, 28, 50
    rgb, d = _inputs(B, V, H, W)
    for m in (PaperStereoUNet(V, base=4, levels=4), PaperDinoRefiner(_dino(), V, base=4, levels=4)):
        m.eval()
        with torch.no_grad():
            out = m(rgb, d)
            assert out.shape == (B, V, H, W) and torch.isfinite(out).all()
            # a multiple-of-16 input goes through unpadded: the same as calling the parts directly
            r2, d2 = _inputs(B, V, 32, 48, seed=1)
            direct = m.decoder(m.encode(r2, d2), d2.reshape(B * V, 1, 32, 48), B).reshape(B, V, 32, 48)
            assert torch.equal(m(r2, d2), direct)
