"""The user-facing reader: len, ds[i], iteration, selection by split (HF names too), tree, camera set, material and
view, writable float32 depth; and a reader-only install: the read, export, view and import commands with bpy,
torch and the extras' packages made unimportable."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen.errors import InputError
from tests.helpers import ROOT

pytestmark = pytest.mark.blender  # the shared tiny dataset


def test_sequence_protocol_and_frame_contents(ref):
    ds = dataset.open(ref)
    frames = list(ds)
    assert len(ds) == len(frames) == 12
    assert [f["frame_id"] for f in frames] == [f["frame_id"] for f in ds.frames()]
    assert ds[0]["frame_id"] == frames[0]["frame_id"] and ds[-1]["frame_id"] == frames[-1]["frame_id"]
    for i in (0, 5, 11, 3):  # random access, across row groups and shards
        f = ds[i]
        assert f["frame_id"] == frames[i]["frame_id"] and np.array_equal(f["depth"], frames[i]["depth"])
    f = ds[7]
    assert f["rgb"].shape == (120, 160, 3) and f["rgb"].dtype == np.uint8
    assert f["depth"].dtype == np.float32 and f["depth"].flags.writeable and (f["depth"] > 0).any()
    assert f["labels"].dtype == np.uint8 and f["K"].shape == (3, 3) and f["cam2world"].shape == (4, 4)
    assert f["part_ids"].shape == (120, 160) and f["radius"].dtype == np.float32 and isinstance(f["parts"], list)
    assert f["meta"]["frame_id"] == f["frame_id"] and f.depth is f["depth"]
    f["depth"][f["depth"] == 0] = np.nan  # writable: no copy needed, the shard is untouched
    assert not np.isnan(ds[7]["depth"]).any()
    assert ds.get(f["frame_id"])["depth"].flags.writeable
    with pytest.raises(IndexError):
        ds[12]
    with pytest.raises(TypeError):
        ds["0"]


def test_selection_by_split_tree_set_material_and_view(ref):
    ds = dataset.open(ref)
    val = ds.where(split="validation")
    assert len(val) == 4 and [f["frame_id"] for f in val] == [f["frame_id"] for f in ds.where(split="val")]
    assert {f["split"] for f in val} == {"val"} and list(ds.frames(split="validation"))  # select() knows it too
    tree = ds.splits["train"][1]
    t = ds.where(tree=tree, camera_set="box_stereo", material="bark_brown")
    assert len(t) == 2 and {(f["tree_id"], f["camera_set"]) for f in t} == {(tree, "box_stereo")}
    left = ds.where(camera_set="box_stereo", view="l")
    assert len(left) == 3 and {f["view"] for f in left} == {"l"}
    assert left.frame_ids() == [f["frame_id"] for f in left] and left[2]["view"] == "l"
    both = ds.where(view=["l", "r"], split="train")
    assert len(both) == 4 and "4 frames" in repr(both)
    assert len(ds.where(split="val", tree=ds.splits["train"][0])) == 0  # known names, no common frame: empty


@pytest.mark.parametrize("kw, needle", [
    ({"split": "test"}, "split: 'test' matches nothing in "),
    ({"split": ["train", "vall"]}, "'vall' matches nothing"),
    ({"camera_set": "arcs"}, "camera_set: 'arcs' matches nothing"),
    ({"camera_set": "arcs[0:2]"}, "camera_set: 'arcs' matches nothing"),
    ({"material": "oak"}, "material: 'oak' matches nothing"),
    ({"tree": "nope"}, "tree: 'nope' matches nothing"),
    ({"view": "x"}, "view: 'x' matches nothing"),
])
def test_a_name_that_matches_nothing_is_refused_with_the_known_ones(ref, kw, needle):
    ds = dataset.open(ref)
    with pytest.raises(InputError, match=needle.replace("[", r"\[")) as err:
        len(ds.where(**kw))
    field = next(iter(kw))
    known = {"split": "train, val", "camera_set": ", ".join(ds.known("camera_set")),
             "material": "bark_brown", "tree": ds.trees[0], "view": "c"}[field]
    assert known in str(err.value) and "\n" not in str(err.value)
    if field != "view":
        with pytest.raises(InputError, match=field):
            list(ds.frames(**kw))


def test_bad_depth_kind_is_refused(ref):
    with pytest.raises(InputError, match="depth_kind"):
        dataset.open(ref).where(depth_kind="metric")


BLOCKED = ("bpy", "torch", "transformers", "peft", "matplotlib", "submitit", "trimesh")

READER_ONLY = textwrap.dedent("""
    import importlib.abc, sys
    BLOCKED = {blocked!r}

    class Absent(importlib.abc.MetaPathFinder):  # as if the render and train extras were not installed
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None

    sys.meta_path.insert(0, Absent())
    import numpy as np
    import orchardgen.dataset
    from click.testing import CliRunner
    from orchardgen.cli import cli

    data, out = sys.argv[1], sys.argv[2]
    ds = orchardgen.dataset.open(data)
    assert len(ds) == 12 and ds[3]["depth"].dtype == np.float32
    np.save(out + "/p.npy", ds[0]["depth"])
    runs = [["dataset", "info", data], ["dataset", "validate", data],
            ["dataset", "export", data, "--out", out + "/files"],
            ["dataset", "export", data, "--out", out + "/hf", "--format", "hf"],
            ["dataset", "export", data, "--out", out + "/wds", "--format", "webdataset"],
            ["dataset", "export", data, "--out", out + "/coco", "--format", "coco"],
            ["dataset", "view", data, "--out", out + "/v.rrd", "--max-frames", "2"],
            ["dataset", "preview", data, "--out", out + "/pv", "--per-shard", "1"],
            ["predictions", "import", data, "--name", "one", "--from", out, "--pattern", "p.npy"]]
    for args in runs:
        r = CliRunner().invoke(cli, args, catch_exceptions=False)
        assert r.exit_code == 0, (args, r.output)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    print("LOADED", loaded)
""")


def test_reader_only_install_reads_exports_views_and_imports(ref, tmp_path):
    code = READER_ONLY.format(blocked=BLOCKED)
    res = subprocess.run([sys.executable, "-c", code, str(ref), str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "LOADED []" in res.stdout
    assert (tmp_path / "hf" / "README.md").is_file() and (tmp_path / "v.rrd").is_file()
