"""The command line is one grammar (issue 29, item 2): `orchardgen NOUN VERB [DATA] [options]`. Walks the click
tree itself, so a command added later is held to the same rules."""

import click
import pytest

from orchardgen.cli import cli
from orchardgen.commands.types import TORCH_DEVICE_DEFAULT, TorchDevice
from orchardgen.vocab import RENDER_DEVICES
from tests.helpers import ROOT
from tools import cli_doc

GROUPS = ["trees", "scene", "dataset", "predictions", "calibrate", "da2", "refine", "selfsup", "study", "cluster"]
#: Commands that make a dataset (from a recipe, into --out); every other command of these groups reads one.
MAKERS = {("dataset", "plan"), ("dataset", "build"), ("dataset", "submit")}
READERS = ("dataset", "predictions", "calibrate", "da2", "refine", "selfsup")
#: The torch stages: each takes the one --device.
TORCH = {("predictions", "infer"), ("predictions", "tile"), ("da2", "train"), ("da2", "predict"),
         ("refine", "train"), ("refine", "predict"), ("refine", "sweep"), ("selfsup", "train"),
         ("selfsup", "predict")}
#: The Blender renders: each takes --render-device.
RENDERS = {("scene", "render"), ("dataset", "build")}


def commands():
    """(path, command) of every command of the CLI: the walk docs/cli.md is made with."""
    return cli_doc.commands(cli)


def option(cmd, name):
    return next((p for p in cmd.params if isinstance(p, click.Option) and name in p.opts), None)


def test_the_top_level_is_the_groups_in_pipeline_order():
    assert cli.list_commands(None) == GROUPS
    assert all(isinstance(cli.get_command(None, g), click.Group) for g in GROUPS)
    for path, _ in commands():
        assert len(path) == 2, f"orchardgen {' '.join(path)}: one noun, one verb"


def test_no_command_takes_the_dataset_as_an_option():
    assert [" ".join(p) for p, cmd in commands() if option(cmd, "--data")] == []


def test_every_command_that_reads_a_dataset_takes_DATA_first():
    wrong = []
    for path, cmd in commands():
        args = [p for p in cmd.params if isinstance(p, click.Argument)]
        reads = path[0] in READERS and path not in MAKERS
        first = args[0].name if args else None
        if reads and (first != "data" or args[0].human_readable_name != "DATA"):
            wrong.append(f"{' '.join(path)}: first argument {first!r}")
        if not reads and any(a.name == "data" for a in args):
            wrong.append(f"{' '.join(path)}: takes DATA but is not listed as reading a dataset")
    assert wrong == []


def test_every_device_option_is_the_one_torch_type_and_renders_say_render_device():
    found = {}
    for path, cmd in commands():
        d = option(cmd, "--device")
        if d is not None:
            found[path] = d
            assert isinstance(d.type, TorchDevice) and d.default == TORCH_DEVICE_DEFAULT, " ".join(path)
        r = option(cmd, "--render-device")
        assert (r is not None) == (path in RENDERS), " ".join(path)
        if r is not None:
            assert isinstance(r.type, click.Choice) and tuple(r.type.choices) == RENDER_DEVICES
    assert set(found) == TORCH


def test_each_shared_option_name_has_one_meaning():
    jobs = {" ".join(p): o.help for p, c in commands() if (o := option(c, "--jobs"))}
    assert jobs and all(h.startswith("Parallel worker processes (") for h in jobs.values()), jobs
    names = {" ".join(p): o.help for p, c in commands() if (o := option(c, "--name"))}
    assert names and all("prediction set" in h for h in names.values()), names
    assert option(cli.get_command(None, "cluster").get_command(None, "submit"), "--job-name") is not None
    targets = [" ".join(p) for p, c in commands() if p[0] == "refine" and option(c, "--mask")]
    assert targets == []  # a refiner's training mask is --target, as in refine train


@pytest.mark.parametrize("value, want", [("auto", "auto"), ("CPU", "cpu"), ("cuda", "cuda"), ("cuda:3", "cuda:3"),
                                         ("mps", "mps")])
def test_the_device_type_accepts_the_torch_spellings(value, want):
    assert TorchDevice().convert(value, None, None) == want


@pytest.mark.parametrize("value", ["meta", "cud", "cuda:", "cuda:x", "gpu", ""])
def test_the_device_type_refuses_anything_else(value):
    with pytest.raises(click.BadParameter, match="must be auto, cpu, cuda, cuda:N or mps"):
        TorchDevice().convert(value, None, None)


def test_a_bad_device_is_one_line_naming_the_option():
    from click.testing import CliRunner

    res = CliRunner().invoke(cli, ["predictions", "infer", "D", "--predictor", "test-luma", "--name", "x",
                                   "--device", "gpu"])
    assert res.exit_code == 2
    assert "orchardgen: error: --device: must be auto, cpu, cuda, cuda:N or mps, got 'gpu'" in res.output


def test_da2_train_needs_no_config_file_in_the_working_folder(tmp_path, monkeypatch):
    """The built-in training defaults are the values configs/train_default.toml documents, so `da2 train`
    without --config works from any folder."""
    from orchardgen.train import config as configs

    shipped = configs.load(ROOT / "configs" / "train_default.toml")
    monkeypatch.chdir(tmp_path)
    assert configs.TrainConfig() == shipped
    train = cli.get_command(None, "da2").get_command(None, "train")
    assert not isinstance(option(train, "--config").default, str)  # no path to look for


def test_group_help_reads_as_the_grammar():
    from click.testing import CliRunner

    out = CliRunner().invoke(cli, ["--help"]).output
    assert "orchardgen NOUN VERB [DATA]" in out and "--render-device" in out
    for g in GROUPS:
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(g + " "))
        assert not line.rstrip().endswith("..."), line  # a one-line description, whole
