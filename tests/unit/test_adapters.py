"""Seed 000's adapter settings (issue 17): LoRA alpha = rank by default and its attention targets, the Lite-FPN
head's finest-level smoothing block (and older models loading as before), and bench/decoder_cost.py."""

import importlib.util
import json

import pytest
import torch
from torch import nn

from orchardgen.errors import InputError
from tests.helpers import ROOT

HIDDEN, LAYERS = 32, 4  # the tiny model (da2.tiny_config)


def _tiny():
    from orchardgen.train.da2 import build_model

    return build_model("tiny")[0]


def _write(tmp_path, body: str):
    p = tmp_path / "t.toml"
    p.write_text('schema = "orchardgen.train/1"\n' + body)
    return p


def test_alpha_defaults_to_the_rank_and_explicit_values_stay(tmp_path):
    from orchardgen.train import config

    cfg = config.load(_write(tmp_path, "[lora]\nenabled = true\nrank = 6\n"))
    assert cfg.lora_alpha is None and cfg.lora_alpha_effective == 6 and cfg.to_dict()["lora_alpha"] == 6
    assert cfg.lora_targets == "qkv"
    cfg = config.load(_write(tmp_path, "[lora]\nenabled = true\nrank = 6\nalpha = 12\ntargets = \"qv\"\n"))
    assert cfg.lora_alpha_effective == 12 and cfg.to_dict()["lora_alpha"] == 12 and cfg.lora_targets == "qv"
    assert config.load(_write(tmp_path, "")).to_dict()["lora_alpha"] == 4  # neither given: the default rank
    with pytest.raises(InputError, match="lora.targets"):
        config.load(_write(tmp_path, "[lora]\ntargets = \"qk\"\n"))
    with pytest.raises(InputError, match="lora.alpha"):
        config.load(_write(tmp_path, "[lora]\nalpha = 0\n"))


def test_alpha_reaches_peft():
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.loop import make_model

    for alpha, want in ((None, 4.0), (8, 8.0)):
        model, _ = make_model(TrainConfig(lora=True, lora_rank=4, lora_alpha=alpha), None)
        lora = [m for m in model.modules() if hasattr(m, "lora_A")]
        assert lora and all(m.scaling["default"] == want / 4 for m in lora)


@pytest.mark.parametrize("targets, names", [("qv", {"q_proj", "v_proj"}), ("qkv", {"q_proj", "k_proj", "v_proj"}),
                                            ("qkvo", {"q_proj", "k_proj", "v_proj", "o_proj"})])
def test_adapted_modules_and_trainable_count(targets, names):
    from orchardgen.train.loop import apply_lora, trainable_parameters

    base = _tiny()
    head_neck = sum(p.numel() for n, p in base.named_parameters() if not n.startswith("backbone."))
    r = 3
    lm = apply_lora(base, rank=r, targets=targets)
    adapted = {n.removeprefix("base_model.model.") for n, m in lm.named_modules() if hasattr(m, "lora_A")}
    want = {f"backbone.encoder.layer.{i}.attention.{p}" for i in range(LAYERS) for p in names}
    assert adapted == want  # no MLP (fc1/fc2), no neck or head layer
    trainable, _ = trainable_parameters(lm)
    assert trainable == head_neck + len(want) * 2 * r * HIDDEN  # 2 r d per adapted d x d projection
    assert all(m.scaling["default"] == 1.0 for n, m in lm.named_modules() if hasattr(m, "lora_A"))


class _OldBlock(nn.Module):
    """The layout of older transformers' DINOv2/ViT blocks: attention.attention.{query,key,value},
    attention.output.dense, and an MLP whose output layer is also called output.dense."""

    def __init__(self, d=8):
        super().__init__()
        self.attention = nn.Module()
        self.attention.attention = nn.Module()
        for k in ("query", "key", "value"):
            setattr(self.attention.attention, k, nn.Linear(d, d))
        self.attention.output = nn.Module()
        self.attention.output.dense = nn.Linear(d, d)
        self.intermediate = nn.Module()
        self.intermediate.dense = nn.Linear(d, 2 * d)
        self.output = nn.Module()
        self.output.dense = nn.Linear(2 * d, d)


def test_targets_on_the_older_module_names_never_match_the_mlp():
    from orchardgen.train.loop import lora_target_names

    m = nn.Module()
    m.backbone = nn.Module()
    m.backbone.encoder = nn.Module()
    m.backbone.encoder.layer = nn.ModuleList([_OldBlock(), _OldBlock()])
    m.head = nn.Module()
    m.head.dense = nn.Linear(8, 8)
    got = lora_target_names(m, "qkvo")
    want = [f"backbone.encoder.layer.{i}.attention.{p}" for i in range(2)
            for p in ("attention.query", "attention.key", "attention.value", "output.dense")]
    assert got == want
    assert lora_target_names(m, "qv") == [n for n in want if n.endswith(("query", "value"))]
    with pytest.raises(InputError, match="targets"):
        lora_target_names(nn.Linear(2, 2), "qkv")


def test_lite_fpn_finest_block_structure_shape_and_parameters():
    from orchardgen.train.litefpn import LiteFPNDepth, SmoothBlock, head_parameters

    w = 32
    m = LiteFPNDepth(_tiny(), width=w)
    assert m.smoothing == "finest" and isinstance(m.head.smooth, SmoothBlock)
    s = m.head.smooth
    assert [type(c) for c in s.children()] == [nn.Conv2d, nn.GroupNorm, nn.Conv2d, nn.GroupNorm, nn.ReLU]
    assert s.dw.groups == w and s.dw.kernel_size == (3, 3) and s.dw.bias is None
    assert s.pw.kernel_size == (1, 1) and s.pw.groups == 1 and s.pw.bias is None
    assert s.dw_norm.num_groups == 8 and s.pw_norm.num_channels == w
    order = []  # dw -> norm -> ReLU -> pw -> norm -> ReLU, and only once per forward (the finest level)
    for name in ("dw", "dw_norm", "pw", "pw_norm", "act"):
        getattr(s, name).register_forward_hook(lambda mod, i, o, name=name: order.append(name))
    x = torch.randn(2, 3, 56, 84)
    d = m(pixel_values=x).predicted_depth
    assert order == ["dw", "dw_norm", "act", "pw", "pw_norm", "act"]
    assert d.shape == (2, 56, 84) and torch.all((d > 0) & (d < 20))
    assert sum(p.numel() for p in m.head.parameters()) == head_parameters(HIDDEN, w, "finest")
    old = LiteFPNDepth(_tiny(), width=w, smoothing="each")
    assert sum(p.numel() for p in old.head.parameters()) == head_parameters(HIDDEN, w, "each")
    with pytest.raises(ValueError, match="lite_fpn_smoothing"):
        LiteFPNDepth(_tiny(), width=w, smoothing="last")


def test_lite_fpn_head_at_image_is_000s_order_and_saved_models_keep_it(tmp_path):
    """000's order: p1 upsampled to the input size, then the output head (the default runs the head on the x4
    grid and upsamples the depth); the same parameters; a saved model loads with the place it was trained with,
    one saved before the option as "grid"."""
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.da2 import build_model
    from orchardgen.train.litefpn import LiteFPNDepth
    from orchardgen.train.loop import save_best

    x = torch.randn(1, 3, 56, 84)  # a 4 x 6 patch grid: the x4 level is 16 x 24
    seen = {}
    for head_at in ("grid", "image"):
        torch.manual_seed(1)
        m = LiteFPNDepth(_tiny(), width=16, head_at=head_at).eval()
        m.head.out[0].register_forward_hook(lambda mod, i, o, k=head_at: seen.__setitem__(k, tuple(i[0].shape[-2:])))
        with torch.no_grad():
            d = m(pixel_values=x).predicted_depth
        assert d.shape == (1, 56, 84) and torch.all((d > 0) & (d < 20))
        run = tmp_path / head_at
        (run / "best").mkdir(parents=True)
        save_best(run / "best", m, {"source": "tiny", "pretrained": False},
                  TrainConfig(head="lite_fpn", lite_fpn_width=16, lite_fpn_head_at=head_at), 0, {"val_rmse_per_image": 1.0})
        meta = run / "best" / "orchardgen.json"
        assert json.loads(meta.read_text())["model_info"]["lite_fpn_head_at"] == head_at
        if head_at == "grid":  # a file from before the option: no key
            doc = json.loads(meta.read_text())
            del doc["model_info"]["lite_fpn_head_at"]
            meta.write_text(json.dumps(doc))
        loaded, _ = build_model(str(run))
        assert loaded.head_at == head_at
        with torch.no_grad():
            assert torch.equal(loaded.eval()(pixel_values=x).predicted_depth, d)
    assert seen == {"grid": (16, 24), "image": (56, 84)}
    grid, image = (LiteFPNDepth(_tiny(), width=16, head_at=h) for h in ("grid", "image"))
    assert sum(p.numel() for p in grid.parameters()) == sum(p.numel() for p in image.parameters())
    with pytest.raises(ValueError, match="lite_fpn_head_at"):
        LiteFPNDepth(_tiny(), width=16, head_at="patch")


def test_saved_models_load_with_their_smoothing_and_old_files_as_each(tmp_path):
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.da2 import build_model
    from orchardgen.train.litefpn import LiteFPNDepth
    from orchardgen.train.loop import save_best

    x = torch.randn(1, 3, 42, 56)
    for smoothing in ("finest", "each"):
        torch.manual_seed(1)
        m = LiteFPNDepth(_tiny(), width=16, smoothing=smoothing).eval()
        run = tmp_path / smoothing
        (run / "best").mkdir(parents=True)
        save_best(run / "best", m, {"source": "tiny", "pretrained": False}, TrainConfig(head="lite_fpn", lite_fpn_width=16,
                  lite_fpn_smoothing=smoothing), 0, {"val_rmse_per_image": 1.0})
        meta = run / "best" / "orchardgen.json"
        info = json.loads(meta.read_text())["model_info"]
        assert info["lite_fpn_smoothing"] == smoothing and info["lite_fpn_width"] == 16
        with torch.no_grad():
            want = m(pixel_values=x).predicted_depth
        if smoothing == "each":  # a file from before the option: no key
            doc = json.loads(meta.read_text())
            del doc["model_info"]["lite_fpn_smoothing"]
            meta.write_text(json.dumps(doc))
        loaded, info = build_model(str(run))
        assert isinstance(loaded, LiteFPNDepth) and loaded.smoothing == smoothing
        with torch.no_grad():
            assert torch.equal(loaded.eval()(pixel_values=x).predicted_depth, want)


def test_resume_refuses_another_adapter_shape_and_older_runs(tmp_path):
    """The recorded adapter settings are not adopted any more: a resume that changes one is refused, naming it;
    a run folder from before the run-config schema is refused as an older release."""
    from orchardgen.errors import InputError
    from orchardgen.learn import run as runs
    from orchardgen.train.config import TrainConfig
    from orchardgen.train.loop import DA2Learner

    was = TrainConfig(head="lite_fpn", lora=True)
    runs.RunConfig(stage="da2", config=runs.finite(was.to_dict()), data="d").write(tmp_path / "run_config.json")
    runs.check_resume(tmp_path, "da2", TrainConfig(head="lite_fpn", lora=True, patience=9).to_dict(),
                      DA2Learner.resumable)
    for change, key in ((dict(lora_targets="qkvo"), "lora_targets"), (dict(lora_alpha=2), "lora_alpha"),
                        (dict(lite_fpn_smoothing="each"), "lite_fpn_smoothing"), (dict(epochs=9), "epochs")):
        with pytest.raises(InputError, match=f"was started with {key} = "):
            runs.check_resume(tmp_path, "da2", TrainConfig(head="lite_fpn", lora=True, **change).to_dict(),
                              DA2Learner.resumable)
    (tmp_path / "run_config.json").write_text(json.dumps({"config": was.to_dict()}))  # an older release's
    with pytest.raises(InputError, match="older release"):
        runs.check_resume(tmp_path, "da2", was.to_dict(), DA2Learner.resumable)


def _bench():
    spec = importlib.util.spec_from_file_location("decoder_cost", ROOT / "bench" / "decoder_cost.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_decoder_cost_bench_numbers():
    from orchardgen.train.litefpn import head_parameters

    r = _bench().compare(size=56, width=16, hidden=48, layers=4, heads=2)
    assert r["lite_fpn"]["decoder_params"] == head_parameters(48, 16, "finest")
    assert r["lite_fpn_each"]["decoder_params"] == head_parameters(48, 16, "each")
    for k in ("dpt", "lite_fpn", "lite_fpn_image", "lite_fpn_each"):
        assert r[k]["decoder_flops"] > 0 and r[k]["encoder_flops"] == r["dpt"]["encoder_flops"] > 0
    assert 0 < r["param_reduction"] < 1 and 0 < r["flop_reduction"] < 1
    assert r["lite_fpn_image"]["decoder_params"] == r["lite_fpn"]["decoder_params"]
    # 000's order: the output head's 3 x 3 and 1 x 1 convolutions at the input size (2 FLOPs per multiply-add)
    h = max(8, 16 // 2)
    extra = 2 * 56 * 56 * (9 * 16 * h + h) - 2 * 16 * 16 * (9 * 16 * h + h)  # against the x4 grid (16 x 16)
    assert r["lite_fpn_image"]["decoder_flops"] - r["lite_fpn"]["decoder_flops"] == extra
    assert r["flop_reduction_image"] < r["flop_reduction"]
    # the 1x1 projections alone: 4 levels on the 4 x 4 patch grid, 2 FLOPs per multiply-add
    assert r["lite_fpn"]["decoder_flops"] > 4 * 2 * 16 * 48 * 16


def test_the_seed_000_config():
    from orchardgen.train import config

    cfg = config.load(ROOT / "configs" / "paper" / "train_agrilora_000.toml")
    assert (cfg.head, cfg.lite_fpn_width, cfg.lite_fpn_smoothing) == ("lite_fpn", 64, "finest")
    assert (cfg.lora, cfg.lora_rank, cfg.lora_alpha_effective, cfg.lora_targets) == (True, 4, 4, "qkv")
    assert (cfg.size, cfg.batch_size, cfg.lr, cfg.head_lr_mult, cfg.epochs, cfg.patience) == (518, 8, 1e-3, 1.0,
                                                                                               120, 10)
