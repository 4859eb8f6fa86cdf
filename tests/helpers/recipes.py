"""Recipe copies for the build tests: the tiny dataset recipe and its scene recipe, copied (and edited)
elsewhere, and the hashes of a recipe's plan."""

import hashlib
import json
import shutil
from pathlib import Path

from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from tests.helpers import DATA, ROOT, TINY

RECIPE = DATA / "tiny_dataset.toml"
#: recipe → (plan sha256, sha256 of plan.json's text, sha256 of the trees' canonical texts), made by the code
#: before the planning speed-ups (commit d62a62f). The tiny recipe's were made again when the generator's
#: lengths stopped going through the BLAS dot product (tests/unit/test_procedural.py): the old values were those of
#: a machine whose BLAS fuses multiply-adds (plan 4d0a48c8…); these are every machine's.
EXPECTED = {
    "datasets/default.toml": ("aae5c2e28887de9402fb1400cb58c96eb321ee5dc47cae16105117e539da3209",
                              "7fca7e33e3eb05dc9d1e6d5b951e4f45526d1eff7e0b0d8995d3da6c183d0ab1",
                              "42ad815d84371e41d5bc62420daf9fc61c17e013f4dc4d408ef698bb48d7ff6e"),
    "datasets/fisheye.toml": ("937ff139cd260874ea5bd5115b9ef268ce0f588559a908a6577c4c4529d7b904",
                              "22860538b423a084c6aeb4b0616a6c9bb75a3b88b49a7da2eb66b900b05e93e8",
                              "42ad815d84371e41d5bc62420daf9fc61c17e013f4dc4d408ef698bb48d7ff6e"),
    "tests/data/tiny_dataset.toml": ("a5e8987d45db009a8e1b0d9b71674ae48fb15dc9532f3e03cea5589004cb9171",
                                     "5c3142fdf74257bab552be4fb6cea6e3e3bf62a4149bb287127370c0022c0357",
                                     "1eb314e85571931efd4d930c6b7b2b4166637b28c08bd517eb71466c0ac2289a"),
}


def _recipes(dest: Path, dataset_edit=None, scene_edit=None) -> Path:
    """The tiny dataset recipe and its scene recipe copied to dest (the neighbour tree by absolute path),
    optionally edited. Returns the dataset recipe's path."""
    dest.mkdir(parents=True, exist_ok=True)
    scene = (DATA / "small_scene.toml").read_text().replace('"../../trees/tiny_s0_000.json"', json.dumps(str(TINY)))
    (dest / "small_scene.toml").write_text(scene_edit(scene) if scene_edit else scene)
    text = RECIPE.read_text()
    (dest / "tiny_dataset.toml").write_text(dataset_edit(text) if dataset_edit else text)
    return dest / "tiny_dataset.toml"


def _copy_recipe(dest: Path) -> Path:
    """The tiny dataset recipe and its scene recipe in dest/a/b/, the neighbour tree where the scene
    recipe expects it (../../trees/). Returns the dataset recipe's path."""
    (dest / "a" / "b").mkdir(parents=True)
    (dest / "trees").mkdir()
    for name in ("tiny_dataset.toml", "small_scene.toml"):
        shutil.copy(DATA / name, dest / "a" / "b" / name)
    shutil.copy(TINY, dest / "trees" / TINY.name)
    return dest / "a" / "b" / "tiny_dataset.toml"


def _hashes(recipe_path) -> tuple[str, str, str]:
    doc, trees = plans.resolve(drecipes.load(ROOT / recipe_path))
    # scene_info's view names per shot came later (the study's view selections, issue 30): the rest of the
    # text is the text of before; the names agree with the view counts recorded before them
    for info in doc["scene_info"]["camera_sets"].values():
        assert [len(n) for n in info.pop("view_names")] == info["views"]
    text = json.dumps(doc, indent=1) + "\n"
    return (doc["sha256"], hashlib.sha256(text.encode()).hexdigest(),
            hashlib.sha256(json.dumps(trees, sort_keys=True).encode()).hexdigest())


def _neighbour_case(tmp_path, tree_index: int, rename: str | None = None, split=None):
    """Recipes (in tmp_path/r) whose scene has, as its neighbour, the tiny tree of seed 5 number ``tree_index``
    (renamed ``rename``), and whose dataset splits are ``split``."""
    from orchardgen.trees import model
    from orchardgen.trees.procedural import generate

    tree = generate("tiny", 5, tree_index)
    doc = json.loads(model.dumps(tree))
    if rename:
        doc["tree_id"] = rename
    nb = tmp_path / "nb" / "neighbour.json"
    nb.parent.mkdir(parents=True, exist_ok=True)
    nb.write_text(json.dumps(doc))
    split = split or '[split]\ntrain = ["tiny_s5_000", "tiny_s5_001"]\nval = ["tiny_s5_002"]\n'
    return _recipes(tmp_path / "r", lambda s: s.split("[split]")[0] + split,
                    lambda s: s.replace(json.dumps(str(TINY)), json.dumps(str(nb))))
