"""The paper's scene and protocol (issue 16): the lean, offsets, box, camera-set families, trunk-only renders,
camera-set selectors with position ranges, seeded tree splits, one view per rig, the paper's recipes.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_paper_protocol.py.
"""

import json
import tomllib

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.dataset import select
from orchardgen.errors import InputError
from orchardgen.scene import recipe as recipes
from tests.helpers import ROOT, run_process
from tests.helpers.scenes import _scene


# ---------------------------------------------------------------------- the scene, without Blender


# ---------------------------------------------------------------------- selectors and seeded splits


# ---------------------------------------------------------------------- the paper's recipes


def test_paper_recipes_plan_with_a_tree_folder(tmp_path):
    res = run_process("dataset", "plan", ROOT / "datasets" / "paper_spur.toml", "--trees", ROOT / "trees",
                      "--out", tmp_path / "spur", "--no-estimate")
    assert res.returncode == 0, res.stderr
    assert "84 tasks, 9576 frames, 7 trees" in res.stdout and "1368 frames per tree" in res.stdout
    plan = json.loads((tmp_path / "spur" / "plan.json").read_text())
    assert {t["camera_set"] for t in plan["tasks"]} == {"cam", "box_cam", "box_ref"}
    assert {t["material"] for t in plan["tasks"]} == set(recipes.BARK_MATERIALS)
    info = plan["scene_info"]
    assert info["tree_kinds"] == ["trunk", "branch", "spur"]
    assert info["camera_sets"]["cam"]["positions"] == [p for _h in range(6) for p in range(10)]
    assert info["camera_sets"]["box_ref"] == {"positions": [0] * 6, "views": [3] * 6,
                                              "view_names": [["c", "l", "r"]] * 6}
    spur = tomllib.loads((ROOT / "datasets" / "paper_spur.toml").read_text())
    assert spur["resolution"] == [1920, 1080] and spur["trees"]["generate"][0]["count"] == 100
    res = run_process("dataset", "plan", ROOT / "datasets" / "paper_trunk.toml", "--trees", tmp_path / "nowhere",
                      "--out", tmp_path / "trunk", "--no-estimate")
    assert res.returncode == 2 and "--trees:" in res.stderr and "no such directory" in res.stderr
    assert not (tmp_path / "trunk").exists()


# ---------------------------------------------------------------------- real renders (Blender)


DATASET = """schema = "orchardgen.dataset/1"
name = "paper_tiny"
scene = "trunk.toml"
camera_sets = ["oblique", "front"]
materials = ["bark_brown"]
gt_only = true
resolution = [48, 36]
seed = 1
[trees]
generate = [{arch = "tiny", count = 3, seed = 2}]
"""


@pytest.mark.blender
def test_selecting_positions_views_and_seeded_splits(tmp_path):
    _scene(tmp_path, "trunk", ["trunk"])
    recipe = tmp_path / "paper_tiny.toml"
    recipe.write_text(DATASET)
    data = tmp_path / "data"
    res = run_process("dataset", "build", recipe, "--out", data)
    assert res.returncode == 0, res.stderr
    ds = dataset.open(data)
    assert ds.manifest["tree_kinds"] == ["trunk"]
    assert ds.manifest["camera_sets"]["oblique"] == {"positions": [0, 1, 2] * 2, "views": [3] * 6,
                                                     "view_names": [["c", "l", "r"]] * 6}
    for f in ds.frames(columns=["labels"]):
        assert not np.isin(f["labels"], [2, 3]).any()
    # cam[0:2]-style ranges: exactly the shots of those positions, every height and view
    got = ds.frame_ids(camera_set="oblique[0:2]")
    want = [i for i in ds.frame_ids(camera_set="oblique") if int(i.split(".")[3]) % 3 in (0, 1)]
    assert got == want and len(got) == 3 * 2 * 2 * 3
    entries = ds.select(camera_set=["oblique[0:2]", "front"])
    assert sum(e["rows"] for e in entries) == len(got) + 3
    assert [f["frame_id"] for e in entries for f in ds.rows(e, columns=["frame_id"])] == \
        ds.frame_ids(camera_set=["oblique[0:2]", "front"])
    assert {f["shot"] % 3 for f in ds.frames(camera_set="oblique[2]", columns=["shot"])} == {2}
    with pytest.raises(InputError, match="has positions 0-2"):
        ds.select(camera_set="oblique[1:5]")
    # one view per rig, seeded per (tree, set, shot): the same every time and for each material
    one = ds.frame_ids(camera_set="oblique", views="one-per-rig", view_seed=4)
    assert len(one) == 3 * 6 and one == ds.frame_ids(camera_set="oblique", views="one-per-rig", view_seed=4)
    rigs = {i.rsplit(".", 1)[0] for i in one}
    assert len(rigs) == len(one)
    e = ds.select(camera_set="oblique", views="one-per-rig", view_seed=4)
    assert [x["rows"] for x in e] == [6, 6, 6]
    others = {tuple(ds.frame_ids(camera_set="oblique", views="one-per-rig", view_seed=s)) for s in range(6)}
    assert len(others) > 1
    # named rig views (the paper's l and r, no centre): counted from the manifest as the files read them
    lr = ds.select(camera_set="oblique", view=["l", "r"])
    assert [x["rows"] for x in lr] == [12, 12, 12]
    kept = [f for x in lr for f in ds.rows(x, columns=["frame_id", "view"], decode=False)]
    assert len(kept) == 36 and {f["view"] for f in kept} == {"l", "r"}
    for s_ in range(6):
        picks = ds.select(camera_set="oblique", views="one-per-rig", view_seed=s_, view=["l", "r"])
        got_views = [f["view"] for x in picks for f in ds.rows(x, columns=["view"], decode=False)]
        assert [x["rows"] for x in picks] == [6, 6, 6] and len(got_views) == 18 and "c" not in got_views
    assert ds.select(camera_set="oblique", view="c")[0]["rows"] == 6
    # seeded re-splits of the dataset's trees
    for seed in (0, 1, 2, 3, 4):
        a = select.resolve_splits(ds, split_seed=seed, split_trees=3, val_fraction=0.34, camera_set="oblique[0:1]")
        b = select.resolve_splits(ds, split_seed=seed, split_trees=3, val_fraction=0.34, camera_set="oblique[0:1]")
        assert a.trees == b.trees and a.record == b.record and len(a.trees["val"]) == 1
        assert not set(a.trees["train"]) & set(a.trees["val"])
        assert {x["tree_id"] for x in a.entries["val"]} == set(a.trees["val"])
        assert a.record["split_seed"] == seed and a.record["trees"] == a.trees
        assert all(x["rows"] == 6 for s in a.entries.values() for x in s)
    plain = select.resolve_splits(ds)
    assert plain.trees == {s: sorted(ds.splits[s]) for s in ("train", "val")} and plain.record["split_seed"] is None
    with pytest.raises(InputError, match="--split-trees: only with --split-seed"):
        select.resolve_splits(ds, split_trees=2)
    # ... and the training loader reads the same selection (torch)
    pytest.importorskip("torch")
    from orchardgen.train.data import ShardFrames

    sf = ShardFrames(data, "val", size=28, train=False, camera_sets=["oblique[0:2]"], split_seed=1, split_trees=3,
                     val_fraction=0.34, views="one-per-rig", view_seed=0)
    val = select.split_seed(ds.trees, 1, 3, 0.34)[1]
    ids = [s["frame_id"] for s in sf]
    assert len(sf) == len(ids) == 4 * len(val) and {i.split(".")[0] for i in ids} == set(val)
    assert len({i.rsplit(".", 1)[0] for i in ids}) == len(ids) and {int(i.split(".")[3]) % 3 for i in ids} == {0, 1}
    assert sf.split_record["trees"]["val"] == val
    s = next(iter(ShardFrames(data, "train", size=28, train=False, all_mask=True)))  # target "all"
    d = s["depth"].numpy()
    assert s["masks"].shape[0] == 5 and np.array_equal(s["masks"][4].numpy(), (d >= 0.05) & (d <= 20.0))
    assert s["masks"][4].sum() > s["masks"][1].sum() > 0


