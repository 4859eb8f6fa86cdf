import json
import math

import numpy as np
import pytest

from orchardgen.errors import InputError
from orchardgen.trees import model
from tests.helpers import ROOT
from tests.helpers.trees import _doc, _reference_dumps, _set, _write_case


def test_round_trip_preserves_everything(tmp_path):
    tree = model.from_document(_doc())
    path = tmp_path / "t1.json"
    model.save(tree, path)
    again = model.load(path)
    assert again.tree_id == "t1" and again.architecture == "other"
    assert again.ids.tolist() == [10, 11, 12, 13]
    assert again.parent.tolist() == [-1, 0, 1, 2]
    assert again.part == tree.part
    assert np.array_equal(again.kind, tree.kind)
    for name in ("start", "end", "radius_start", "radius_end"):
        assert np.array_equal(getattr(again, name), getattr(tree, name))
    assert again.source == {"made_by": "hand"}
    # The document written is canonical: writing it again gives the same bytes.
    assert model.dumps(again) == path.read_text()
    assert json.loads(path.read_text())["cylinders"][1]["parent"] == 10


def test_info_figures():
    s = model.from_document(_doc()).info()
    assert s["counts"] == {"trunk": 2, "branch": 1, "spur": 1}
    assert s["height_m"] == pytest.approx(1.0 + 0.015, abs=1e-4)  # top end plus its radius
    assert s["total_length_m"] == pytest.approx(0.5 + 0.5 + math.hypot(0.4, 0.2) + math.hypot(0.05, 0.05), abs=1e-4)
    assert s["bbox_min_m"][0] == pytest.approx(-0.02, abs=1e-4)


def _cyclic(doc):
    doc["cylinders"][0]["parent"] = 12
    return doc


def _drop(key):
    def edit(doc):
        del doc[key]
        return doc
    return edit


def _no_trunk(doc):
    for c in doc["cylinders"]:
        c["kind"] = "branch"
    return doc


# (name, file text or document editor, expected message fragment)
MALFORMED = [
    ("not_json", "{ this is not json", "not valid JSON: line 1"),
    ("empty_file", "", "not valid JSON"),
    ("array_document", "[1, 2, 3]", "document must be a JSON object, got an array"),
    ("number_document", "42", "document must be a JSON object"),
    ("wrong_schema", _set(["schema"], "orchardgen.tree/0"), "schema: expected 'orchardgen.tree/1'"),
    ("missing_cylinders", _drop("cylinders"), "cylinders: missing"),
    ("empty_cylinders", _set(["cylinders"], []), "cylinders: must not be empty"),
    ("bad_tree_id", _set(["tree_id"], "a/b"), "tree_id: must be"),
    ("bad_units", _set(["units"], "cm"), "units: must be \"m\""),
    ("bad_architecture", _set(["architecture"], "spindle"), "architecture: must be one of"),
    ("nan_coordinate", _set(["cylinders", 1, "end", 2], float("nan")), "cylinders[1].end[2]: must be finite, got nan"),
    ("inf_radius", _set(["cylinders", 2, "radius_end"], float("inf")), "cylinders[2].radius_end: must be finite"),
    ("negative_radius", _set(["cylinders", 3, "radius_start"], -0.01),
     "cylinders[3].radius_start: must be > 0, got -0.01"),
    ("zero_radius", _set(["cylinders", 0, "radius_end"], 0), "cylinders[0].radius_end: must be > 0, got 0"),
    ("zero_length", _set(["cylinders", 2, "end"], [0, 0, 0.7]), "cylinders[2]: zero length"),
    ("unknown_kind", _set(["cylinders", 3, "kind"], "leaf"), "cylinders[3].kind: must be one of"),
    ("dangling_parent", _set(["cylinders", 3, "parent"], 99), "cylinders[3].parent: no cylinder has id 99"),
    ("self_parent", _set(["cylinders", 1, "parent"], 11), "cylinders[1].parent: a cylinder cannot be its own parent"),
    ("cyclic_parents", _cyclic, "parent chain forms a cycle"),
    ("duplicate_ids", _set(["cylinders", 2, "id"], 11), "cylinders[2].id: duplicate id 11"),
    ("no_trunk", _no_trunk, "the tree has no trunk"),
    ("string_number", _set(["cylinders", 1, "radius_start"], "0.02"),
     "cylinders[1].radius_start: must be a number, got \"0.02\""),
    ("bool_number", _set(["cylinders", 1, "start", 0], True), "cylinders[1].start[0]: must be a number"),
    ("short_vector", _set(["cylinders", 0, "start"], [0, 0]), "cylinders[0].start: must have 3 components, got 2"),
    ("vector_not_array", _set(["cylinders", 0, "end"], 1.0), "cylinders[0].end: must be an array of 3 numbers"),
    ("cylinder_not_object", _set(["cylinders", 1], [0, 1]), "cylinders[1]: must be an object"),
    ("missing_field", lambda d: (d["cylinders"][2].pop("radius_end"), d)[1], "cylinders[2].radius_end: missing"),
    ("string_parent", _set(["cylinders", 1, "parent"], "10"), "cylinders[1].parent: must be a cylinder id or null"),
    ("float_id", _set(["cylinders", 1, "id"], 11.5), "cylinders[1].id: must be an integer"),
]


@pytest.mark.parametrize("name,case,fragment", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_rejected_by_loader(tmp_path, name, case, fragment):
    path = _write_case(tmp_path, name, case)
    with pytest.raises(InputError) as exc:
        model.load(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: ")
    assert fragment in msg
    assert "\n" not in msg


@pytest.mark.parametrize("name,case,fragment", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_rejected_by_cli_with_exit_2_and_nothing_written(cli, tmp_path, name, case, fragment):
    path = _write_case(tmp_path, name, case)
    out = tmp_path / "out" / "mesh.ply"
    for args in (["trees", "validate", path], ["trees", "info", path], ["trees", "mesh", path, "--out", out]):
        res = cli(*args)
        assert res.exit_code == 2, (args, res.output)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("orchardgen: error: ") and fragment in lines[0]
        assert "Traceback" not in res.output
    assert not (tmp_path / "out").exists()


def test_missing_path_and_directory(cli, tmp_path):
    res = cli("trees", "info", tmp_path / "nope.json")
    assert res.exit_code == 2 and "nope.json: no such file" in res.stderr
    res = cli("trees", "info", tmp_path)
    assert res.exit_code == 2 and "is a directory" in res.stderr


def test_validate_reports_every_bad_file(cli, tmp_path):
    good = ROOT / "trees" / "tiny_s0_000.json"
    bad1 = _write_case(tmp_path, "a", "[]")
    bad2 = _write_case(tmp_path, "b", _no_trunk)
    res = cli("trees", "validate", good, bad1, bad2)
    assert res.exit_code == 2
    assert f"ok {good}" in res.stdout
    assert len(res.stderr.strip().splitlines()) == 2


def test_info_cli_text_and_json(cli):
    path = ROOT / "trees" / "tiny_s0_000.json"
    res = cli("trees", "info", path)
    assert res.exit_code == 0 and "cylinders" in res.stdout and "height" in res.stdout
    res = cli("trees", "info", path, "--json")
    s = json.loads(res.stdout)
    assert s["tree_id"] == "tiny_s0_000" and sum(s["counts"].values()) == s["cylinders"]


BUNDLED_TREES = sorted((ROOT / "trees").glob("*.json"))


@pytest.mark.parametrize("path", BUNDLED_TREES, ids=[p.name for p in BUNDLED_TREES])
def test_dumps_is_the_documents_encoding_and_loads_checks_columns_as_records(path, monkeypatch):
    tree = model.load(path)
    assert model.dumps(tree) == _reference_dumps(tree) == path.read_text()
    monkeypatch.setattr(model, "_cylinders_checked", lambda cyls: None)  # the one-by-one checks
    slow = model.load(path)
    for f in ("ids", "kind", "parent", "start", "end", "radius_start", "radius_end"):
        a, b = getattr(tree, f), getattr(slow, f)
        assert a.dtype == b.dtype and np.array_equal(a, b), f
    assert (tree.part, tree.source, tree.tree_id, tree.architecture) == \
        (slow.part, slow.source, slow.tree_id, slow.architecture)


def test_unusual_values_take_the_one_by_one_checks():
    """A bool where a number goes, an int subclass, a duplicate id: the column checks step aside and the
    record checks name the problem as before."""
    doc = json.loads((ROOT / "trees" / "tiny_s0_000.json").read_text())
    bad = json.loads(json.dumps(doc))
    bad["cylinders"][3]["start"][1] = True
    with pytest.raises(InputError, match=r"cylinders\[3\]\.start\[1\]: must be a number, got true"):
        model.from_document(bad, "t.json")
    bad = json.loads(json.dumps(doc))
    bad["cylinders"][2]["id"] = bad["cylinders"][1]["id"]
    with pytest.raises(InputError, match=r"cylinders\[2\]\.id: duplicate id"):
        model.from_document(bad, "t.json")

    class Int(int):
        pass

    odd = json.loads(json.dumps(doc))
    odd["cylinders"][0]["id"] = Int(odd["cylinders"][0]["id"])
    assert model.dumps(model.from_document(odd)) == model.dumps(model.from_document(doc))
