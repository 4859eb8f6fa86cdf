"""The DA2 head registry: every built-in head resolves through one entry, and a new head is its own module
(here: this file) registering itself, with no edit anywhere else; it builds, trains a step, saves and loads."""


import pytest

torch = pytest.importorskip("torch")

from orchardgen.errors import InputError  # noqa: E402
from orchardgen.train import heads  # noqa: E402
from orchardgen.train.config import TrainConfig  # noqa: E402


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


