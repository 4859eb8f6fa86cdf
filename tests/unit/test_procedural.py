import hashlib

import numpy as np
import pytest

from orchardgen.trees import model
from orchardgen.trees.procedural import generate
from tests.helpers import ROOT


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_generate_is_deterministic_and_depends_only_on_arch_seed_index(cli, tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b" / "deeper", tmp_path / "c"
    assert cli("trees", "generate", "--arch", "envy", "--count", "3", "--seed", "11", "--out", a).exit_code == 0
    assert cli("trees", "generate", "--arch", "envy", "--count", "3", "--seed", "11", "--out", b).exit_code == 0
    assert cli("trees", "generate", "--arch", "envy", "--count", "1", "--seed", "11", "--start-index", "2",
               "--out", c).exit_code == 0
    names = sorted(p.name for p in a.iterdir())
    assert names == ["envy_s11_000.json", "envy_s11_001.json", "envy_s11_002.json"]  # and nothing else
    assert sorted(p.name for p in b.iterdir()) == names
    for n in names:
        assert _sha(a / n) == _sha(b / n)
    assert [p.name for p in c.iterdir()] == ["envy_s11_002.json"]
    assert _sha(c / "envy_s11_002.json") == _sha(a / "envy_s11_002.json")
    assert _sha(a / names[0]) != _sha(a / names[1])


BUNDLED = sorted((ROOT / "trees").glob("*.json"))


@pytest.mark.parametrize("path", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_trees_regenerate_from_their_seeds(path):
    tree = model.load(path)
    src = tree.source
    assert src["generator"] == "orchardgen.trees.procedural"
    again = generate(src["arch"], src["seed"], src["index"])
    assert model.dumps(again) == path.read_text()


def test_bundled_set():
    names = [p.stem for p in BUNDLED]
    assert sum(n.startswith("envy") for n in names) >= 4
    assert sum(n.startswith("ufo") for n in names) >= 2
    assert "tiny_s0_000" in names


@pytest.mark.parametrize("index", range(3))
def test_envy_dimensions(index):
    t = generate("envy", 3, index)
    s = t.info()
    assert 1500 <= len(t) <= 2100
    assert 3.6 <= s["height_m"] <= 4.3
    assert s["counts"]["trunk"] >= 70 and s["counts"]["spur"] > s["counts"]["branch"]
    pts = np.concatenate([t.start, t.end])
    assert np.abs(pts[:, 0]).max() <= 2.05 and np.abs(pts[:, 0]).max() >= 1.5  # about ±2 m in the trellis plane
    assert np.abs(pts[:, 1]).max() <= 0.35  # ±0.35 m out of it
    assert np.median(t.lengths) == pytest.approx(0.05, abs=0.005)
    trunk = t.kind == 1
    assert 0.013 <= t.radius_start[trunk][0] <= 0.017
    assert t.radius_end[trunk][-1] < t.radius_start[trunk][0]
    spur = t.kind == 3
    r = np.concatenate([t.radius_start[spur], t.radius_end[spur]])
    assert r.min() >= 0.003 - 1e-9 and r.max() <= 0.0065 + 1e-9
    assert t.architecture == "envy"


@pytest.mark.parametrize("index", range(2))
def test_ufo_dimensions(index):
    t = generate("ufo", 3, index)
    assert 2500 <= len(t) <= 3600
    trunk = np.flatnonzero(t.kind == 1)
    mid = (t.start[trunk] + t.end[trunk]) / 2
    flat = mid[mid[:, 0] > 0.3]
    assert np.all(np.abs(flat[:, 2] - 0.35) < 0.05)  # near-horizontal trunk at about 0.35 m
    assert flat[:, 0].max() > 2.4
    # Evenly spaced upright shoots: the shoot bases along x are evenly spaced and the shoots rise.
    shoot_parts = sorted({p for p, k in zip(t.part, t.kind) if p.startswith("branch_")})
    bases = np.array([t.start[t.part.index(p)] for p in shoot_parts])
    tops = np.array([t.end[len(t.part) - 1 - t.part[::-1].index(p)] for p in shoot_parts])
    assert len(shoot_parts) >= 8
    gaps = np.diff(np.sort(bases[:, 0]))
    assert gaps.std() < 0.25 * gaps.mean()
    assert np.all(tops[:, 2] - bases[:, 2] > 1.5)
    assert np.median(t.lengths) == pytest.approx(0.01, abs=0.003)
    assert t.architecture == "ufo"


def test_tiny_tree(tiny_tree):
    t = tiny_tree
    assert len(t) <= 40
    counts = t.info()["counts"]
    assert counts["trunk"] >= 1 and counts["spur"] >= 2
    assert len({p for p, k in zip(t.part, t.kind) if k == 2}) == 2  # two branches


def test_generate_bad_arguments(cli, tmp_path):
    res = cli("trees", "generate", "--arch", "pear", "--out", tmp_path)
    assert res.exit_code == 2
    res = cli("trees", "generate", "--arch", "envy", "--count", "0", "--out", tmp_path)
    assert res.exit_code == 2
    assert list(tmp_path.iterdir()) == []


def test_lengths_do_not_depend_on_the_blas_kernel():
    """The generator's vector lengths are summed in order in plain floats. Through the BLAS dot product
    (np.linalg.norm) they depended on the CPU: for this vector a kernel that fuses the multiply-adds gives
    1.173155573655941 and one that does not 1.1731555736559411, and the tiny trees of seed 5
    (tests/data/tiny_dataset.toml) came out different on the two kinds of machine."""
    import math

    from orchardgen.camera import norm3

    v = [0.903, 0.094, -0.743]
    assert norm3(np.array(v)) == norm3(v) == math.sqrt(0.903 * 0.903 + 0.094 * 0.094 + 0.743 * 0.743)
    assert norm3(v) == 1.1731555736559411
    d = np.array([3.0, -4.0, 12.0])
    assert norm3(d) == float(np.linalg.norm(d)) == 13.0


def test_generated_trees_read_back_as_the_same_tree():
    """The builders keep np.cross's operations (camera.cross3) and numpy's row norms; every tree of a
    sample regenerates its canonical text, and through the document check (a file read back) it is the same
    tree."""
    for arch, seed, index in (("envy", 3, 1), ("ufo", 3, 2), ("tiny", 5, 0)):
        t = generate(arch, seed, index)
        text = model.dumps(t)
        back = model.loads(text)
        assert model.dumps(back) == text
        for f in ("ids", "kind", "parent", "start", "end", "radius_start", "radius_end"):
            np.testing.assert_array_equal(getattr(back, f), getattr(t, f))
        assert back.part == t.part and back.source == t.source
