"""The L-Py importer on a hand-made file with every quirk of DESIGN §4, and on the real lab files."""

import json

import numpy as np
import pytest

from orchardgen.errors import InputError
from orchardgen.trees.lpy import import_lpy
from tests.helpers import LAB_TREES

RADIAL = np.array([1.0, 0.0, 0.0])


def _record(part, start, end, radius, *, flip=False, radial=False):
    """What the lab's PCA would have recorded for a true cylinder start→end of this radius."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = (end - start) / np.linalg.norm(end - start)
    c = (start + end) / 2
    if radial:  # wider than long: PCA's main direction is radial, length is the diameter
        perp = np.cross(axis, [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return {"part_name": part, "centroid": c.tolist(), "radius": 0.8 * radius, "length": 2 * radius,
                "orientation": perp.tolist()}
    o = -axis if flip else axis
    return {"part_name": part, "centroid": c.tolist(), "radius": radius, "length": float(np.linalg.norm(end - start)),
            "orientation": o.tolist()}


def _chain(p0, direction, n, step):
    p0, d = np.asarray(p0, float), np.asarray(direction, float)
    d /= np.linalg.norm(d)
    return [(p0 + d * step * i, p0 + d * step * (i + 1)) for i in range(n)]


@pytest.fixture
def quirky_file(tmp_path):
    """Trunk named trunk_85 (wide, short cylinders with radial PCA axes, as in every UFO trunk), a root
    collar at (0, 0, 0), flipped orientations, nontrunk_ and tertiarybranch_ parts, a hierarchy part
    without cylinders whose child has cylinders, and a spur."""
    trunk = _chain([0, 0, 0.03], [0, 0, 1], 10, 0.03)  # radius 0.02, length 0.03: wider than long
    branch = _chain(trunk[4][1], [1, 0, 0.3], 6, 0.05)
    nontrunk = _chain(branch[2][1], [0, 0.1, 1], 4, 0.05)
    tert = _chain(trunk[7][1], [-1, 0, 0.5], 3, 0.05)  # child of an empty part: hangs from the trunk
    spur = _chain(branch[4][1], [0, -0.3, 1], 2, 0.04)
    cyl = {"(0, 0, 0)": {"part_name": "trunk_85", "centroid": [0.0, 0.0, 0.012], "radius": 0.05, "length": 0.19,
                         "orientation": [0.95, 0.1, 0.05]}}
    truth = []
    k = 1
    for part, chain, r, kw in (("trunk_85", trunk, 0.02, {"radial": True}),
                               ("branch_3", branch, 0.01, {}),
                               ("nontrunk_7", nontrunk, 0.006, {"flip": True}),
                               ("tertiarybranch_2", tert, 0.005, {}),
                               ("spur_9", spur, 0.004, {})):
        for i, (s, e) in enumerate(chain):
            flip = kw.get("flip", False) and i % 2 == 0
            cyl[f"(0, 1, {k})"] = _record(part, s, e, r, flip=flip, radial=kw.get("radial", False))
            truth.append((part, s, e, r))
            k += 1
    doc = {
        "seed_value": 1234, "semantic_label": False, "instance_label": False, "per_cylinder_label": True,
        "axiom_pitch": 0.0, "axiom_yaw": 0.0,
        "hierarchy": {"root": ["trunk_85"], "trunk_85": ["branch_3", "branch_empty"],
                      "branch_3": ["nontrunk_7", "spur_9"], "branch_empty": ["tertiarybranch_2"]},
        "branch_locations": {
            "trunk_85": {"start": [0, 0, 0], "end": trunk[-1][1].tolist()},
            "branch_3": {"start": branch[0][0].tolist(), "end": branch[-1][1].tolist()},
            "nontrunk_7": {"start": nontrunk[0][0].tolist(), "end": nontrunk[-1][1].tolist()},
            "tertiarybranch_2": {"start": tert[0][0].tolist(), "end": tert[-1][1].tolist()},
            "spur_9": {"start": spur[0][0].tolist(), "end": spur[-1][1].tolist()},
            "branch_empty": {"start": trunk[7][1].tolist(), "end": trunk[7][1].tolist()},
        },
        "color_mapping": {},
        "cylinder_data": cyl,
    }
    path = tmp_path / "lpy_test_00001_metadata.json"
    path.write_text(json.dumps(doc))
    return path, truth


def test_every_quirk(quirky_file):
    path, truth = quirky_file
    res = import_lpy(path)
    t = res.tree
    assert t.tree_id == "lpy_test_00001"
    # One cylinder per record except the collar, which becomes an upright trunk piece from the base.
    assert len(t) == len(truth) + 1
    assert t.part[0] == "trunk_85" and t.parent[0] == -1
    assert np.allclose(t.start[0], 0) and np.allclose(t.end[0], [0, 0, 0.03])
    assert "replaced" in res.collar
    # Kinds from prefixes; original part names kept.
    kinds = {p: k for p, k in zip(t.part, t.kind)}
    assert kinds == {"trunk_85": 1, "branch_3": 2, "nontrunk_7": 2, "tertiarybranch_2": 2, "spur_9": 3}
    # Every recorded cylinder recovered: radial PCA axes repaired, flipped ones oriented parent → child.
    rows_by_part = {}
    for i in range(1, len(t)):
        rows_by_part.setdefault(t.part[i], []).append(i)
    order = [i for part in dict.fromkeys(p for p, *_ in truth) for i in rows_by_part[part]]
    for (part, s, e, r), i in zip(truth, order, strict=True):
        assert t.part[i] == part
        assert np.allclose(t.start[i], s, atol=1e-6), (part, i)
        assert np.allclose(t.end[i], e, atol=1e-6), (part, i)
        assert t.radius_start[i] == pytest.approx(r) and t.radius_end[i] == pytest.approx(r)
    assert res.repaired_axes == 10
    # Parents: chains within parts; first cylinders hang from the parent part's nearest cylinder.
    rows = {p: [i for i in range(len(t)) if t.part[i] == p] for p in kinds}
    for p, rs in rows.items():
        assert all(t.parent[b] == a for a, b in zip(rs, rs[1:]))
    assert rows["trunk_85"][0] == 0 and t.parent[rows["trunk_85"][1]] == 0
    assert t.parent[rows["branch_3"][0]] in rows["trunk_85"]
    assert np.allclose(t.end[t.parent[rows["branch_3"][0]]], t.start[rows["branch_3"][0]], atol=1e-6)
    assert t.parent[rows["nontrunk_7"][0]] in rows["branch_3"]
    assert t.parent[rows["spur_9"][0]] in rows["branch_3"]
    # tertiarybranch_2's parent part has no cylinders: it hangs from the grandparent (the trunk).
    assert t.parent[rows["tertiarybranch_2"][0]] in rows["trunk_85"]
    assert res.warnings == [f"{path}: part 'branch_empty' is in the hierarchy but has no cylinders"]
    assert t.source["seed"] == 1234


def test_unknown_prefix_is_an_error(quirky_file, tmp_path):
    path, _ = quirky_file
    doc = json.loads(path.read_text())
    doc["cylinder_data"]["(0, 1, 1)"]["part_name"] = "leaf_3"
    doc["hierarchy"]["trunk_85"].append("leaf_3")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"bad.json: cylinder_data: part 'leaf_3': unknown part prefix 'leaf'"):
        import_lpy(bad)


def test_cli_import_writes_nothing_when_one_input_is_bad(cli, quirky_file, tmp_path):
    path, _ = quirky_file
    bad = tmp_path / "broken_metadata.json"
    bad.write_text('{"hierarchy": {}}')
    out = tmp_path / "out"
    res = cli("trees", "import-lpy", path, bad, "--out", out)
    assert res.exit_code == 2 and "broken_metadata.json: branch_locations: missing" in res.stderr
    assert not out.exists()
    res = cli("trees", "import-lpy", path, "--out", out)
    assert res.exit_code == 0, res.output
    assert [p.name for p in out.iterdir()] == ["lpy_test_00001.json"]
    assert "branch_empty" in res.stderr  # the warning


LAB = sorted(LAB_TREES.glob("*_metadata.json")) if LAB_TREES.is_dir() else []
# Counts from shared/lab-trees/README.md: (trunk records, branch+nontrunk+tertiary, spur)
EXPECTED = {"lpy_envy_00000": (80, 444 + 240, 1034), "lpy_envy_00042": (80, 442 + 258, 1124),
            "lpy_ufo_00000": (150, 905 + 375, 1530), "lpy_ufo_00016": (150, 1035 + 600, 1680)}


@pytest.mark.skipif(not LAB, reason="../shared/lab-trees/ is absent")
@pytest.mark.parametrize("path", LAB, ids=[p.name for p in LAB])
def test_real_lab_file(path):
    res = import_lpy(path)
    t = res.tree
    trunk, branch, spur = EXPECTED[t.tree_id]
    # The collar record is replaced by one upright cylinder, so the trunk count is unchanged.
    assert (np.count_nonzero(t.kind == 1), np.count_nonzero(t.kind == 2), np.count_nonzero(t.kind == 3)) == \
        (trunk, branch, spur)
    assert t.part.count(t.part[0]) == trunk and t.part[0].startswith("trunk_")
    axis = (t.end - t.start) / t.lengths[:, None]
    tr = np.flatnonzero(t.kind == 1)
    # No fat horizontal log at the trunk base: the first trunk cylinders are upright and trunk-thin.
    assert axis[tr[0], 2] > 0.8 and t.radius_start[tr[0]] < 0.025
    # Consecutive trunk cylinders point the same way (orientation made consistent, parent → child).
    assert np.all((axis[tr[1:]] * axis[tr[:-1]]).sum(1) > 0.5)
    # Every cylinder starts on (or inside) its parent cylinder.
    has = t.parent >= 0
    p = t.parent[has]
    a, b = t.start[p], t.end[p]
    ab = b - a
    u = np.clip(((t.start[has] - a) * ab).sum(1) / (ab * ab).sum(1), 0, 1)
    gap = np.linalg.norm(a + u[:, None] * ab - t.start[has], axis=1)
    assert np.percentile(gap, 99) < 0.005 and gap.max() < 0.03
    if "ufo" in t.tree_id:
        # Every UFO trunk cylinder had a radial PCA axis: repaired to ~2 cm radius, ~2 cm long, along the chain.
        assert res.repaired_axes >= trunk - 1
        assert np.median(t.radius_start[tr]) == pytest.approx(0.019, abs=0.002)
        assert np.median(t.lengths[tr]) == pytest.approx(0.020, abs=0.001)
        assert np.all((axis[tr[1:]] * axis[tr[:-1]]).sum(1) > 0.9)


def test_kind_is_the_known_prefix_the_name_starts_with(tmp_path):
    from orchardgen.trees import lpy

    for part, kind in (("spur_1_2", "spur"), ("spur_n3", "spur"), ("spur_7", "spur"), ("nontrunk_4_1", "branch"),
                       ("tertiarybranch_2_9", "branch"), ("branch_x", "branch"), ("trunk_85", "trunk")):
        assert lpy._kind_of(tmp_path / "t.json", part) == kind, part
    for bad in ("spurious_1", "leaf_3", "trunkish", "xspur_1"):
        with pytest.raises(InputError, match="unknown part prefix"):
            lpy._kind_of(tmp_path / "t.json", bad)
