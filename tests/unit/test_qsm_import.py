import numpy as np
import pytest

from orchardgen.errors import InputError
from orchardgen.trees.qsm import import_qsm

HEADER = ("radius,length,start_x,start_y,start_z,axis_x,axis_y,axis_z,parent,extension,branch,branch_order,"
          "position_in_branch,mad,SurfCov,added,UnmodRadius")


def _row(r, L, s, a, parent, ext, branch, order, pos):
    return [r, L, *s, *a, parent, ext, branch, order, pos, 0.001, 0.9, 0, r]


def _table():
    base = np.array([10.0, 20.0, 5.0])  # scanner coordinates: the importer moves the trunk base to the origin
    rows = [
        _row(0.05, 0.5, base, [0, 0, 1], 0, 2, 1, 0, 1),                        # 1 trunk
        _row(0.045, 0.5, base + [0, 0, 0.5], [0, 0, 1], 1, 3, 1, 0, 2),         # 2 trunk
        _row(0.04, 0.5, base + [0, 0, 1.0], [0, 0, 1], 2, 0, 1, 0, 3),          # 3 trunk
        _row(0.02, 0.4, base + [0, 0, 0.6], [1, 0, 0], 2, 5, 2, 1, 1),          # 4 long branch
        _row(0.015, 0.4, base + [0.4, 0, 0.6], [1, 0, 0], 4, 0, 2, 1, 2),       # 5
        _row(0.005, 0.06, base + [0.3, 0, 0.6], [0, 0, 1], 4, 7, 3, 2, 1),      # 6 short thin end shoot: spur
        _row(0.004, 0.06, base + [0.3, 0, 0.66], [0, 0, 1], 6, 0, 3, 2, 2),     # 7
        _row(0.02, 0.1, base + [0, 0, 1.2], [-1, 0, 0], 3, 0, 4, 1, 1),         # 8 short but thick: branch
        _row(0.005, 0.3, base + [0, 0, 1.4], [0, 1, 0], 3, 0, 5, 1, 1),         # 9 thin but long: branch
        _row(0.005, 0.05, base + [0.2, 0, 0.6], [0, 1, 0], 4, 0, 6, 2, 1),      # 10 thin and short, but branch 7 grows from it: branch
        _row(0.004, 0.05, base + [0.2, 0.05, 0.6], [0, 0, 1], 10, 0, 7, 3, 1),  # 11 child of 10's branch
    ]
    return rows


def _write(path, rows, header=True, sep=","):
    lines = ([HEADER] if header else []) + [sep.join(f"{v:g}" for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_import_kinds_geometry_parents(tmp_path):
    t = import_qsm(_write(tmp_path / "scan_07.csv", _table()))
    assert t.tree_id == "scan_07" and t.architecture == "qsm"
    names = {1: "trunk", 2: "branch", 3: "spur"}
    assert [names[int(k)] for k in t.kind] == ["trunk"] * 3 + ["branch", "branch", "spur", "spur", "branch",
                                                                "branch", "branch", "spur"]
    # Branch 6 has a child branch (7), so it is not a spur even though it is short and thin.
    assert t.part[9] == "branch_6" and t.part[10] == "spur_7"
    assert np.allclose(t.start[0], 0) and np.allclose(t.end[0], [0, 0, 0.5])
    assert np.allclose(t.end[4], [0.8, 0, 0.6])
    assert t.parent.tolist() == [-1, 0, 1, 1, 3, 3, 5, 2, 2, 3, 9]
    assert np.array_equal(t.radius_start, t.radius_end)
    assert t.source["origin_offset"] == [10.0, 20.0, 5.0]


def test_headerless_whitespace_table(tmp_path):
    t = import_qsm(_write(tmp_path / "t.txt", _table(), header=False, sep="\t"))
    assert len(t) == 11


def test_spur_rule_thresholds(tmp_path):
    path = _write(tmp_path / "t.csv", _table())
    t = import_qsm(path, spur_max_length=0.05, spur_max_radius=0.008)
    assert np.count_nonzero(t.kind == 3) == 1  # only branch 7 (0.05 m) is short enough


@pytest.mark.parametrize("edit,fragment", [
    (lambda rows: rows[3].pop(), "line 5: expected 17 columns, got 16"),
    (lambda rows: rows.__setitem__(2, [*rows[2][:1], -0.1, *rows[2][2:]]), "line 4: length: must be > 0"),
    (lambda rows: rows[1].__setitem__(0, 0.0), "line 3: radius: must be > 0"),
    (lambda rows: rows[1].__setitem__(8, 40), "line 3: parent: must be a row number 0..11"),
    (lambda rows: rows[1].__setitem__(5, float("nan")), "line 3: axis_x: must be finite"),
    (lambda rows: [r.__setitem__(11, 1) for r in rows], "no cylinder has order 0"),
])
def test_bad_tables(tmp_path, edit, fragment):
    rows = _table()
    edit(rows)
    path = _write(tmp_path / "bad.csv", rows)
    with pytest.raises(InputError, match=fragment):
        import_qsm(path)


def test_not_a_number_and_cli(cli, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text(HEADER + "\n" + ",".join(["0.1"] * 16 + ["abc"]) + "\n")
    res = cli("trees", "import-qsm", path, "--out", tmp_path / "out")
    assert res.exit_code == 2 and "bad.csv: line 2: not a number: 'abc'" in res.stderr
    assert not (tmp_path / "out").exists()
    good = _write(tmp_path / "good.csv", _table())
    res = cli("trees", "import-qsm", good, "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "out" / "good.json").is_file()
