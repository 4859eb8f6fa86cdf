"""The seeds' networks as published (issue 34): MogaDepth (003) with MambaSync and a ResNet-18 pose network,
MFMDepth's two stages and SSIM-only loss (001), DepthFisheye's trained DPT head and schedule (002): output
shapes, parameter counts against the papers' (within 5 %), one training step each on the CPU at tiny sizes."""

import math

import pytest

torch = pytest.importorskip("torch")

from orchardgen.errors import InputError  # noqa: E402
from tests.helpers import ROOT  # noqa: E402



def _n(m) -> int:
    return sum(p.numel() for p in m.parameters())


# ------------------------------------------------------------------ MogaDepth (003)


def _moga_cfg(**kw):
    import dataclasses

    from orchardgen.selfsup import config

    return dataclasses.replace(config.load(ROOT / "configs" / "selfsup_mogadepth.toml"), **kw)


def test_mogadepth_config_is_the_papers_schedule_and_the_default_stays_small():
    from orchardgen.selfsup import config

    cfg = config.load(ROOT / "configs" / "selfsup_mogadepth.toml")
    assert (cfg.depth_net, cfg.pose_net, cfg.epochs, cfg.batch) == ("mogadepth", "resnet18", 30, 12)
    assert (cfg.lr, cfg.weight_decay, cfg.smoothness, cfg.ssim_weight) == (5e-4, 1e-2, 0.1, 0.85)
    small = config.load(ROOT / "configs" / "selfsup_default.toml")
    assert (small.depth_net, small.pose_net, small.epochs, small.batch) == ("small", "small", 20, 4)


@pytest.mark.parametrize("text, message", [
    ('depth_net = "huge"', "depth_net: must be one of"),
    ('pose_net = "resnet50"', "pose_net: must be one of"),
    ("mambasync_stages = [3, 3]", "mambasync_stages: must be distinct"),
    ("mambasync_stages = [1]", "mambasync_stages"),
    ("moga_widths = [48, 48, 88]", "moga_widths"),
])
def test_mogadepth_bad_keys_are_one_line_errors(tmp_path, text, message):
    from orchardgen.selfsup import config

    p = tmp_path / "bad.toml"
    p.write_text(f'schema = "orchardgen.selfsup/1"\n{text}\n')
    with pytest.raises(InputError, match=message) as e:
        config.load(p)
    assert "\n" not in str(e.value) and "bad.toml" in str(e.value)


def test_mogadepth_parameter_counts_match_the_paper():
    from orchardgen.selfsup.moga import SEED_DEPTH_PARAMETERS
    from orchardgen.selfsup.models import DepthNet, PoseNet, SelfsupModel, parameter_counts
    from orchardgen.selfsup.pose_resnet import PoseDecoder, ResNet18Encoder

    m = SelfsupModel(_moga_cfg())
    c = parameter_counts(m)
    assert abs(c["depth"] / SEED_DEPTH_PARAMETERS - 1) < 0.05, c  # the paper: 3.4 M
    assert c["depth"] == 3_378_731
    # ResNet-18 (He et al.) without its classifier is 11,176,512; a 6-channel first layer adds 64·3·7·7
    assert _n(ResNet18Encoder(6)) == 11_176_512 + 64 * 3 * 49
    assert _n(PoseDecoder()) == (512 * 256 + 256) + 2 * (256 * 256 * 9 + 256) + (256 * 6 + 6)
    assert c["pose"] == _n(ResNet18Encoder(6)) + _n(PoseDecoder())
    # the small default networks are unchanged
    assert _n(DepthNet()) == 114_861 and _n(PoseNet()) == _n(PoseNet(16))


def test_mogadepth_structure_dilations_and_mambasync_placement():
    from orchardgen.selfsup.mambasync import HSMSSD, MambaSync
    from orchardgen.selfsup.moga import CMOGA
    from orchardgen.selfsup.models import MogaDepthNet

    net = MogaDepthNet()
    stages = net.encoder.stages
    d123, d125 = (1, 2, 3), (1, 2, 5)
    one = [d123, d123, d125]
    want = [one, one, one * 3]  # 3 × [(1, 2, 3) × 2 + (1, 2, 5)] in the last stage
    for stage, dil, mamba in zip(stages, want, (False, True, True)):
        blocks = list(stage)
        assert [b.dilations for b in blocks if isinstance(b, CMOGA)] == dil
        assert isinstance(blocks[-1], MambaSync) is mamba
        assert all(isinstance(b.norm1, torch.nn.BatchNorm2d) for b in blocks if isinstance(b, CMOGA))
    assert sum(isinstance(m, HSMSSD) for m in net.modules()) == 2
    assert [s[0].proj.in_channels for s in stages] == [48, 88, 136]
    every = MogaDepthNet(mamba_stages=(2, 3, 4))
    assert sum(isinstance(m, MambaSync) for m in every.modules()) == 3


def test_hsmssd_mixes_globally_and_runs_at_any_size():
    from orchardgen.selfsup.mambasync import HSMSSD

    torch.manual_seed(0)
    h = HSMSSD(8, state_dim=4, ssd_expand=2).eval()
    x = torch.randn(1, 8, 12, 16)
    y = h(x)
    assert y.shape == x.shape and torch.isfinite(y).all()
    x2 = x.clone()
    x2[0, :, 0, 0] += 5.0  # one corner token
    far = (h(x2) - y)[0, :, -1, -1].abs().max()
    assert far > 1e-4  # the far corner sees it: a global mixer (a 3×3 local branch could not)
    assert h(torch.randn(2, 8, 5, 7)).shape == (2, 8, 5, 7)


def test_mogadepth_output_shapes_and_identity_pose_at_a_tiny_size():
    from orchardgen.selfsup.models import SelfsupModel, disp_to_depth

    torch.manual_seed(0)
    cfg = _moga_cfg(width=96, height=64)
    m = SelfsupModel(cfg).eval()
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        disps = m.depth(x)
        T = m.pose(x, torch.rand(2, 3, 64, 96))
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64, 96), (2, 1, 32, 48), (2, 1, 16, 24)]
    assert all(float(d.min()) > 0 and float(d.max()) < 1 for d in disps)
    depth = disp_to_depth(disps[0], cfg.min_depth, cfg.max_depth)
    assert abs(float(depth.median()) / cfg.init_depth - 1) < 0.2  # starts near init_depth
    assert T.shape == (2, 4, 4) and torch.allclose(T, torch.eye(4).expand(2, 4, 4))


def _sequence_batch(B=2, H=64, W=96, S=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, 3, H, W, generator=g)
    sources = torch.rand(B, S, 3, H, W, generator=g)
    K = torch.tensor([[80.0, 0, (W - 1) / 2], [0, 80.0, (H - 1) / 2], [0, 0, 1]]).expand(B, 3, 3).clone()
    T = torch.eye(4).expand(B, S, 4, 4).clone()
    T[..., 0, 3] = 0.05
    return {"target": target, "sources": sources, "target_in": target, "sources_in": sources, "K": K, "T_gt": T}


def test_mogadepth_one_training_step_on_the_cpu():
    from orchardgen.selfsup.models import SelfsupModel
    from orchardgen.selfsup.train import loss_of

    torch.manual_seed(0)
    cfg = _moga_cfg(width=96, height=64)
    m = SelfsupModel(cfg).train()
    opt = torch.optim.AdamW(m.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    before = {k: v.detach().clone() for k, v in m.state_dict().items()}
    loss, parts = loss_of(m, _sequence_batch(), cfg)
    assert math.isfinite(float(loss.detach())) and set(parts) == {"photometric", "smoothness", "automask"}
    opt.zero_grad()
    loss.backward()
    enc = m.depth.encoder
    assert enc.stages[2][-1].glob.bcdt.weight.grad is not None  # the HSMSSD branch learns
    assert m.pose.decoder.out.weight.grad.abs().sum() > 0
    opt.step()
    after = m.state_dict()
    assert not torch.equal(before["depth.encoder.stem.0.0.weight"], after["depth.encoder.stem.0.0.weight"])
    assert not torch.equal(before["pose.decoder.out.weight"], after["pose.decoder.out.weight"])
    assert not torch.equal(before["depth.encoder.stem.0.1.running_mean"], after["depth.encoder.stem.0.1.running_mean"])


def test_mogadepth_training_forward_repeats_from_the_torch_rng_state():
    """Drop-path draws from torch's CPU generator, which latest/ saves and --resume restores
    (orchardgen.train.checkpoint): a resumed step repeats the uninterrupted one bit for bit."""
    from orchardgen.selfsup.models import MogaDepthNet

    torch.manual_seed(0)
    net = MogaDepthNet(drop_path=0.5).train()
    x = torch.rand(2, 3, 32, 48)
    state = torch.get_rng_state()
    a = net(x)[0]
    torch.set_rng_state(state)
    b = net(x)[0]
    c = net(x)[0]
    assert torch.equal(a, b) and not torch.equal(b, c)


# ------------------------------------------------------------------ MFMDepth (001)


def test_mfmdepth_size_against_the_paper():
    from orchardgen.train.seed_sizes import SEED, mfmdepth_counts

    c = mfmdepth_counts("large")
    assert abs(c["total"] / SEED["mfmdepth_total"] - 1) < 0.05, c  # the paper: 323 M (Table 5)
    assert c["metric_branch"] > 0 and c["bins_head"] > 0 and c["relative_head"] > 0


def test_bins_config_states_its_stages_and_the_ssim_only_setting_is_one_key_away(tmp_path):
    from orchardgen.train import config

    text = (ROOT / "configs" / "train_bins.toml").read_text()
    cfg = config.load(ROOT / "configs" / "train_bins.toml")
    assert cfg.head == "bins" and cfg.bins_relative_epochs == 1 and cfg.ssim_weight == 1.0
    assert "C2 = 0.358 m^2" in text and "silog_weight = 0.0" in text
    span = cfg.depth_range[1] - cfg.depth_range[0]
    assert abs((0.03 * span) ** 2 - 0.358) < 1e-3 and abs((0.01 * span) ** 2 - 0.040) < 1e-3
    seed = tmp_path / "ssim_only.toml"
    seed.write_text(text.replace("silog_weight = 1.0 ", "silog_weight = 0.0 ", 1))
    s = config.load(seed)
    assert (s.silog_weight, s.ssim_weight) == (0.0, 1.0)
    none = tmp_path / "none.toml"
    none.write_text(seed.read_text().replace("ssim_weight = 1.0 ", "ssim_weight = 0.0 ", 1))
    with pytest.raises(InputError, match="loss.silog_weight: every loss weight"):
        config.load(none)


def test_mfmdepth_two_stages_one_ssim_only_step_each():
    from transformers import DepthAnythingForDepthEstimation

    from orchardgen.train import bins, losses
    from orchardgen.train.da2 import tiny_config

    torch.manual_seed(0)
    m = bins.BinsDepth(DepthAnythingForDepthEstimation(tiny_config(hidden=16)), bins=16, d_min=0.05, d_max=20.0)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    x = torch.rand(2, 3, 42, 56)
    gt = torch.full((2, 42, 56), 2.0) + torch.linspace(0, 0.5, 56)
    mask = torch.ones(2, 42, 56, dtype=torch.bool)
    bins_module = [m.head.wt, m.head.mix, m.head.metric_out, m.head.norm, m.head.logits]
    for stage, metric in ((1, False), (2, True)):
        bins.set_metric_branch(m, metric)
        pred = m(pixel_values=x).predicted_depth
        assert pred.shape == (2, 42, 56)
        loss = losses.ssim_loss(pred, gt, mask, 19.95)  # the paper's loss alone
        opt.zero_grad(set_to_none=True)
        loss.backward()
        got_bins = any(p.grad is not None for mod in bins_module for p in mod.parameters())
        got_dpt = any(p.grad is not None for p in m.head.relative.parameters())
        assert (got_bins, got_dpt) == ((False, True) if stage == 1 else (True, False)), stage
        assert m.backbone.embeddings.patch_embeddings.projection.weight.grad is not None
        opt.step()


def test_bins_models_saved_before_the_relative_head_still_load(tmp_path):
    from safetensors.torch import save_file
    from transformers import DepthAnythingForDepthEstimation

    from orchardgen.train import bins
    from orchardgen.train.da2 import tiny_config

    torch.manual_seed(0)
    m = bins.BinsDepth(DepthAnythingForDepthEstimation(tiny_config(hidden=16)), bins=8).eval()
    m.config.save_pretrained(str(tmp_path))
    save_file({k: v.contiguous() for k, v in m.state_dict().items() if not k.startswith("head.relative.")},
              str(tmp_path / "model.safetensors"))
    info = {"bins": 8, "bins_range": [0.05, 20.0], "bins_metric_branch": True}
    loaded = bins.load(tmp_path, info).eval()
    x = torch.rand(1, 3, 28, 28)
    with torch.no_grad():
        assert torch.equal(loaded(pixel_values=x).predicted_depth, m(pixel_values=x).predicted_depth)
    with pytest.raises(ValueError, match="do not match"):  # a stage-1 model needs its DPT head
        bins.load(tmp_path, {**info, "bins_metric_branch": False})


# ------------------------------------------------------------------ DepthFisheye (002)


def test_fisheye_paper_config_and_schedule_keys(tmp_path):
    from orchardgen.train import config

    cfg = config.load(ROOT / "configs" / "fisheye_daa_paper.toml")
    assert (cfg.adapter, cfg.head, cfg.daa_tune_dpt) == ("daa", "scaleformer", True)
    assert (cfg.optimizer, cfg.lr, cfg.head_lr_mult, cfg.weight_decay) == ("adam", 1e-5, 1.0, 0.0)
    assert (cfg.schedule, cfg.iterations, cfg.max_depth, cfg.depth_range[1]) == ("multistep", 50000, 40, 40.0)
    assert (cfg.silog_weight, cfg.l1_weight, cfg.size) == (10.0, 1.0, 518)
    light = config.load(ROOT / "configs" / "fisheye_daa.toml")
    assert (light.daa_tune_dpt, light.optimizer, light.schedule, light.iterations) == (False, "adamw", "poly", 0)
    base = (ROOT / "configs" / "fisheye_daa_paper.toml").read_text()
    for old, new, msg in (("milestones = [0.6, 0.8]", "milestones = [0.8, 0.6]", "optim.milestones: must be increasing"),
                          ("milestones = [0.6, 0.8]", "milestones = [0.6, 1.5]", "optim.milestones"),
                          ('optimizer = "adam"', 'optimizer = "sgd"', "optim.optimizer: must be one of"),
                          ("gamma = 0.1", "gamma = 0.0", "optim.gamma"),
                          ("iterations = 50000", "iterations = -1", "train.iterations")):
        bad = tmp_path / "bad.toml"
        assert base.count(old) == 1, old
        bad.write_text(base.replace(old, new))
        with pytest.raises(InputError, match=msg):
            config.load(bad)


def test_fisheye_trainable_share_and_parts_against_the_paper():
    from orchardgen.train.seed_sizes import SEED, fisheye_counts

    c = fisheye_counts(tune_dpt=True)
    for part in ("backbone", "daa", "dpt", "sfh", "total"):
        assert abs(c[part] / SEED[f"fisheye_{part}"] - 1) < 0.05, (part, c)
    assert abs(c["trainable_share"] / SEED["fisheye_trainable_share"] - 1) < 0.05, c  # 14.7 % against 14.6 %
    assert c["trainable"] == c["daa"] + c["dpt"] + c["sfh"]
    frozen = fisheye_counts(tune_dpt=False)
    assert frozen["trainable"] == c["daa"] + c["sfh"]


def test_schedules_and_run_length():
    from types import SimpleNamespace

    from orchardgen.train.schedule import epoch_steps, lr_factor

    ms = SimpleNamespace(schedule="multistep", milestones=[0.6, 0.8], gamma=0.1, poly_power=0.9)
    f = [lr_factor(ms, s, 100) for s in range(100)]
    assert f[:60] == [1.0] * 60 and all(abs(v - 0.1) < 1e-12 for v in f[60:80])
    assert all(abs(v - 0.01) < 1e-12 for v in f[80:])
    poly = SimpleNamespace(schedule="poly", poly_power=0.9)
    assert lr_factor(poly, 0, 10) == 1.0 and lr_factor(poly, 5, 10) == 0.5 ** 0.9 and lr_factor(poly, 10, 10) == 0.0
    run = dict(iterations=0, epochs=3, max_steps_per_epoch=0, curriculum_epochs=0)
    assert epoch_steps(SimpleNamespace(**run), lambda e: 4) == [4, 4, 4]
    assert epoch_steps(SimpleNamespace(**{**run, "max_steps_per_epoch": 3}), lambda e: 4) == [3, 3, 3]
    calls = []

    def batches(e):
        calls.append(e)
        return 2 if e < 1 else 4

    assert epoch_steps(SimpleNamespace(**{**run, "iterations": 11, "curriculum_epochs": 1}), batches) == [2, 4, 4, 1]
    assert calls == [0, 1]  # after the curriculum every epoch is the same data: counted once
    with pytest.raises(InputError, match=r"\[train\] iterations"):
        epoch_steps(SimpleNamespace(**{**run, "iterations": 5}), lambda e: 0)


def test_fisheye_one_step_with_the_papers_optimiser_trains_the_dpt_head():
    from orchardgen.train import daa, losses, schedule
    from orchardgen.train.config import load
    from orchardgen.train.loop import param_groups

    cfg = load(ROOT / "configs" / "fisheye_daa_paper.toml")
    cfg.lr = 1e-3  # a random tiny base: the paper's 1e-5 would hardly move it in one step
    torch.manual_seed(0)
    base = daa.tiny_base("relative", 0, cfg.max_depth, hidden=16)
    m = daa.DAADepth(base, head="scaleformer", rank=4, max_depth=cfg.max_depth, tune_dpt=cfg.daa_tune_dpt)
    assert "DPT neck and head" in daa.describe(m) and "%" in daa.describe(m)
    opt = schedule.make_optimizer(param_groups(m, cfg), cfg)
    assert type(opt) is torch.optim.Adam
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: schedule.lr_factor(cfg, s, 10))
    x = torch.rand(1, 3, 42, 42)
    cam = torch.randn(1, 16, 3, 3)
    out = m(x, camera=cam)
    assert out.predicted_depth.shape == (1, 42, 42) and float(out.predicted_depth.max()) <= cfg.max_depth + 1e-4
    gt = torch.full((1, 42, 42), 3.0)
    mask = torch.ones_like(gt, dtype=torch.bool)
    loss = cfg.silog_weight * losses.silog(out.predicted_depth, gt, mask) + losses.masked_l1(out.predicted_depth, gt,
                                                                                          mask)
    before = m.head.conv3.weight.detach().clone()
    enc = m.backbone.embeddings.patch_embeddings.projection.weight.detach().clone()
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    assert not torch.equal(before, m.head.conv3.weight)  # the DPT head trains
    assert torch.equal(enc, m.backbone.embeddings.patch_embeddings.projection.weight)  # the encoder stays frozen
