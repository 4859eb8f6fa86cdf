"""The DA2 head registry: every built-in head resolves through one entry, and a new head is its own module
(here: this file) registering itself, with no edit anywhere else; it builds, trains a step, saves and loads."""

import json

import pytest

torch = pytest.importorskip("torch")

from orchardgen.errors import InputError  # noqa: E402
from orchardgen.train import heads  # noqa: E402
from orchardgen.train.config import TrainConfig  # noqa: E402


class ToyDepth(torch.nn.Module):
    """A toy head: the DA2 model's depth times a learnt per-image-independent scale and offset."""

    def __init__(self, da2):
        super().__init__()
        self.da2 = da2
        self.scale = torch.nn.Parameter(torch.ones(1))
        self.shift = torch.nn.Parameter(torch.zeros(1))

    @property
    def config(self):
        return self.da2.config

    def forward(self, pixel_values, **_):
        d = self.da2(pixel_values=pixel_values).predicted_depth
        return type("Out", (), {"predicted_depth": torch.nn.functional.softplus(d * self.scale + self.shift)})()


def _load_toy(directory, info):
    from safetensors.torch import load_file
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    m = ToyDepth(DepthAnythingForDepthEstimation(DepthAnythingConfig.from_pretrained(str(directory))))
    m.load_state_dict(load_file(str(directory / "model.safetensors")))
    return m


TOY = heads.register(heads.Head("toy", make=heads.wrapping("toy", lambda m, cfg: ToyDepth(m), lambda m: {}),
                                save=heads.save_config_and_weights, load=_load_toy,
                                info=lambda m: {"toy_scale": float(m.scale.detach())}, config_names=("toy",)))


def test_every_built_in_head_resolves_through_the_registry():
    assert heads.for_config(TrainConfig()).name == "dpt"
    assert heads.for_config(TrainConfig(head="lite_fpn")).name == "lite_fpn"
    assert heads.for_config(TrainConfig(head="bins")).name == "bins"
    assert heads.for_config(TrainConfig(head="scaleformer", adapter="daa")).name == "daa"
    assert heads.for_config(TrainConfig(head="dpt", adapter="daa")).name == "daa"
    assert heads.for_info({}).name == "dpt" and heads.for_info({"head": "scaleformer", "adapter": "daa"}).name == "daa"
    assert {"dpt", "lite_fpn", "bins", "scaleformer", "toy"} <= set(heads.names())
    with pytest.raises(InputError, match="no head 'nope'"):
        heads.get("nope")


def test_a_registered_head_is_a_valid_config_choice(tmp_path):
    from orchardgen.train import config as configs

    p = tmp_path / "t.toml"
    p.write_text('schema = "orchardgen.train/1"\n[model]\nhead = "toy"\n')
    assert configs.load(p).head == "toy"
    p.write_text('schema = "orchardgen.train/1"\n[model]\nhead = "nope"\n')
    with pytest.raises(InputError, match="model.head"):
        configs.load(p)


@pytest.mark.blender
def test_a_toy_head_trains_a_step_saves_and_loads(ref, tmp_path):
    from safetensors.torch import load_file

    from orchardgen.train.da2 import build_model
    from orchardgen.train.loop import make_model, train

    cfg = TrainConfig(init="tiny", head="toy", size=28, batch_size=2, shuffle_buffer=4, epochs=1,
                      max_steps_per_epoch=1, lr=1e-2)
    model, info = make_model(cfg, None)
    assert isinstance(model, ToyDepth) and info["head"] == "toy"
    s = train(ref, cfg, tmp_path / "run", device="cpu", progress=False)
    assert s["step"] == 1 and s["best_epoch"] == 0
    latest = load_file(str(tmp_path / "run" / "latest" / "model.safetensors"))
    assert float(latest["scale"]) != 1.0  # the step moved the toy head's own parameter
    loaded, got = build_model(str(tmp_path / "run"))
    assert isinstance(loaded, ToyDepth) and got["head"] == "toy" and got["toy_scale"] == float(latest["scale"])
    assert all(torch.equal(v, latest[k]) for k, v in loaded.state_dict().items())
    meta = json.loads((tmp_path / "run" / "best" / "orchardgen.json").read_text())
    assert meta["model_info"]["epoch"] == 0 and meta["val"]["select"] == "rmse"
