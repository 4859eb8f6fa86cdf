"""Data integrity (issue 15, first wave): ids that become file names are checked, outputs never replace their
inputs, prediction sets are complete or absent (SIGKILL, failed imports, overlapping writers), job scripts
run what was tested.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_integrity.py.
"""

import json
from pathlib import Path

import pytest

from orchardgen import ids
from orchardgen.errors import InputError


# ------------------------------------------------------------------------------------------------ ids

BAD_IDS = ["", ".", "..", "../x", "a/b", "/abs", "a\\b", "a\0b", "a\nb", "tab\there", "x" * 201, "é" * 101, 7, None]


@pytest.mark.parametrize("value", BAD_IDS, ids=repr)
def test_ids_refuse_what_could_leave_the_folder(value):
    for kind in ("tree", "task", "frame", "set", "run"):
        with pytest.raises(InputError, match=r"^here: must"):
            ids.check(kind, value, "here")
        with pytest.raises(InputError):
            ids.join("/data", kind, value, ".parquet")


def test_ids_accept_documented_patterns_and_join_stays_inside():
    assert ids.check("frame", "envy_s7_000.bark_brown.arc.0003.c", "f") == "envy_s7_000.bark_brown.arc.0003.c"
    assert ids.check("tree", "x" * 200, "t")  # 200 bytes is the limit
    assert ids.join("/data/shards", "tree", "a..b", ".json") == Path("/data/shards/a..b.json")
    assert ids.join("d", "task", "t.m.s", ".parquet") == Path("d/t.m.s.parquet")
    for kind, bad in (("split", "Train"), ("split", "1x"), ("camera_set", "a.b")):
        assert not ids.valid(kind, bad)
    with pytest.raises(ValueError):
        ids.join("d", "task", "ok", "/../x")


def _tree_doc(tree_id):
    return {"schema": "orchardgen.tree/1", "tree_id": tree_id, "architecture": "other", "units": "m", "frame": {},
            "source": {}, "cylinders": [{"id": 0, "kind": "trunk", "part": "t", "parent": None, "start": [0, 0, 0],
                                         "end": [0, 0, 1], "radius_start": 0.01, "radius_end": 0.01}]}


@pytest.mark.parametrize("tree_id", [".", "..", "../up", "ok\n"])
def test_trees_validate_refuses_dot_ids(cli, tmp_path, tree_id):
    p = tmp_path / "t.json"
    p.write_text(json.dumps(_tree_doc(tree_id)))
    res = cli("trees", "validate", p)
    assert res.exit_code == 2 and "tree_id: must" in res.stderr, res.stderr


# ------------------------------------------------------------------------------- output == input

def _lpy_doc():
    trunk = [([0, 0, 0.1 * i], [0, 0, 0.1 * (i + 1)]) for i in range(3)]
    cyl = {f"(0, 1, {i})": {"part_name": "trunk_1", "centroid": [0, 0, 0.1 * i + 0.05], "radius": 0.01,
                            "length": 0.1, "orientation": [0, 0, 1]} for i in range(3)}
    return {"hierarchy": {"root": ["trunk_1"], "trunk_1": []},
            "branch_locations": {"trunk_1": {"start": trunk[0][0], "end": trunk[-1][1]}},
            "color_mapping": {}, "cylinder_data": cyl}


def test_import_lpy_refuses_to_overwrite_its_input(cli, tmp_path):
    src = tmp_path / "tree.json"  # imports as tree_id "tree" → tree.json in the same folder
    src.write_text(json.dumps(_lpy_doc()))
    before = src.read_bytes()
    res = cli("trees", "import-lpy", src, "--out", tmp_path)
    assert res.exit_code == 2 and "would replace its own input" in res.stderr, res.stderr
    assert src.read_bytes() == before
    res = cli("trees", "import-lpy", src, "--out", tmp_path / "out")  # elsewhere it imports
    assert res.exit_code == 0, res.stderr
    assert json.loads((tmp_path / "out" / "tree.json").read_text())["tree_id"] == "tree"


def test_import_qsm_refuses_to_overwrite_its_input(cli, tmp_path):
    rows = ["0.05,0.5,0,0,0,0,0,1,0,2,1,0,1,0.001,0.9,0,0.05", "0.04,0.5,0,0,0.5,0,0,1,1,0,1,0,2,0.001,0.9,0,0.04"]
    src = tmp_path / "scan.json"
    src.write_text("\n".join(rows) + "\n")
    res = cli("trees", "import-qsm", src, "--out", tmp_path)
    assert res.exit_code == 2 and "would replace its own input" in res.stderr, res.stderr
    assert src.read_text().startswith("0.05,")


def test_importers_never_make_dot_ids(tmp_path):
    from orchardgen.trees.lpy import import_lpy

    p = tmp_path / "..json"
    p.write_text(json.dumps(_lpy_doc()))
    assert import_lpy(p).tree.tree_id == "lpy_tree"


# ------------------------------------------------------------------------------- prediction sets


# ------------------------------------------------------------------------------- cluster jobs


