"""A study checks every value, path, predictor and camera set it will use, and its OUT, before its first step
writes anything (orchardgen.study.checks): one line naming the recipe key or the option, exit status 2."""

import pytest

from orchardgen.errors import InputError
from tests.helpers import ROOT

STUDIES = ROOT / "studies"


@pytest.fixture
def recipe(tmp_path):
    """studies/small.toml in a folder of its own (its files named by absolute paths), edited by the test."""
    text = (STUDIES / "small.toml").read_text().replace('"../configs/', f'"{ROOT}/configs/')
    for name in ("small_trunk_data.toml", "small_spur_data.toml"):
        text = text.replace(f'"{name}"', f'"{STUDIES / name}"')

    def make(*edits, name="s.toml"):
        t = text
        for old, new in edits:
            assert old in t, old
            t = t.replace(old, new)
        (tmp_path / name).write_text(t)
        return tmp_path / name
    return make


def refused(path, out, needle, **kw):
    from orchardgen.study import recipe as recipes
    from orchardgen.study.checks import check_inputs

    with pytest.raises(InputError) as e:
        check_inputs(recipes.load(path, **kw), out, path)
    assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert not out.exists()


_ANCHOR = 'box_depth = "gt"\n[anchor.select]\nmaterials = ["bark_brown_02"]\ncamera_sets = ["box_cam"]'


@pytest.mark.parametrize("edit, needle", [
    ((_ANCHOR, _ANCHOR.replace('["box_cam"]', '["nope"]')),
     "anchor.select.camera_sets: 'nope' is not a camera set of dataset TRUNK (it has: box_cam, box_ref, cam)"),
    ((_ANCHOR, _ANCHOR.replace('["bark_brown_02"]', '["oak"]')),
     "anchor.select.materials: 'oak' is not a material of dataset TRUNK (it has: bark_brown_02)"),
    (('camera_sets = ["box_ref", "cam[0:8]"]', 'camera_sets = ["box_ref", "cams[0:8]"]'),
     "finetune.compositions.cam_only.camera_sets: 'cams' is not a camera set"),
    (('weights = "tiny"', 'predictor = "nope"'), "models.tiny.predictor: 'nope' is not a predictor"),
    (('weights = "tiny"', 'weights = "no_such_dir"'), "models.tiny.weights: no_such_dir: no such file or directory"),
    ((f'"{ROOT}/configs/paper/refine.toml"', '"nope.toml"'), "refine.config: nope.toml: no such file"),
    (('dino = "tiny"', 'dino = "no_dinov2"'), "refine.dino: no_dinov2: no such file"),
    (('recipe = "/', 'recipe = "gone.toml"\n# "/'), "datasets.TRUNK.recipe: gone.toml: no such file"),
])
def test_recipe_paths_predictors_and_camera_sets(recipe, tmp_path, edit, needle):
    refused(recipe(edit), tmp_path / "out", needle)


def test_overrides_are_checked_like_the_recipe(recipe, tmp_path):
    from orchardgen.study import recipe as recipes

    p = recipe()
    for seeds in ([0, 0], []):
        with pytest.raises(InputError, match="--seeds: must be distinct"):
            recipes.load(p, seeds=seeds)
    with pytest.raises(InputError, match="--weights: /no/such/dir: no such file"):
        recipes.load(p, weights="/no/such/dir")


def test_out_must_not_be_hold_or_lie_inside_an_input_dataset(recipe, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "dataset.json").write_text("{}")
    p = recipe((f'recipe = "{STUDIES / "small_trunk_data.toml"}"', f'path = "{data}"'))
    for out, how in ((data, "is"), (data / "study", "lies inside"), (tmp_path, "holds")):
        from orchardgen.study import recipe as recipes
        from orchardgen.study.checks import check_out

        with pytest.raises(InputError, match=f"--out: .* {how} the input dataset TRUNK"):
            check_out(recipes.load(p), out)


def test_the_cli_refuses_before_writing(recipe, tmp_path, cli):
    res = cli("study", "run", recipe(('weights = "tiny"', 'predictor = "nope"')), "--out", tmp_path / "out")
    assert res.exit_code == 2 and "models.tiny.predictor" in res.stderr and not (tmp_path / "out").exists()
    res = cli("study", "run", recipe(), "--out", tmp_path / "out", "--seeds", "0,0")
    assert res.exit_code == 2 and "--seeds" in res.stderr and not (tmp_path / "out").exists()
