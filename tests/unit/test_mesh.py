import numpy as np
import pytest

from orchardgen.trees import mesh as meshing
from orchardgen.trees import model
from tests.helpers import ROOT


def _signed_volumes(m: meshing.Mesh, n_cyl: int) -> np.ndarray:
    v = m.vertices[m.faces]
    tet = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) / 6.0
    return np.bincount(m.cylinder, weights=tet, minlength=n_cyl)


def test_every_cylinder_closed_and_volume_within_1_percent():
    tree = model.load(ROOT / "trees" / "envy_s7_000.json")
    for name, m in meshing.tree_meshes(tree, segments=32).items():
        rows = np.unique(m.cylinder)
        # Closed: every directed edge of a cylinder's faces is matched by its reverse exactly once.
        f = m.faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = int(f.max()) + 1
        fwd = edges[:, 0].astype(np.int64) * n + edges[:, 1]  # one integer per directed edge
        assert len(np.unique(fwd)) == len(edges)  # no directed edge twice (consistent winding)
        assert np.isin(edges[:, 1].astype(np.int64) * n + edges[:, 0], fwd).all()
        vol = _signed_volumes(m, len(tree))[rows]
        exact = meshing.frustum_volume(tree.lengths[rows], tree.radius_start[rows], tree.radius_end[rows])
        rel = vol / exact - 1
        assert np.all(vol > 0), name  # outward normals
        assert np.abs(rel).max() < 0.01, (name, np.abs(rel).max())


def test_each_cylinder_is_watertight_per_trimesh(tiny_tree):
    import trimesh

    m = meshing.frusta(tiny_tree.start, tiny_tree.end, tiny_tree.radius_start, tiny_tree.radius_end, 32)
    for i in range(len(tiny_tree)):
        faces = m.faces[m.cylinder == i]
        tm = trimesh.Trimesh(m.vertices, faces, process=False)
        tm.remove_unreferenced_vertices()
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0


def test_ring_vertices_lie_on_the_surface(tiny_tree):
    t = tiny_tree
    m = meshing.frusta(t.start, t.end, t.radius_start, t.radius_end, 12)
    per = 2 * 12 + 2
    v = m.vertices.reshape(len(t), per, 3)
    axis = (t.end - t.start) / t.lengths[:, None]
    for ring, origin, r in ((slice(0, 12), t.start, t.radius_start), (slice(12, 24), t.end, t.radius_end)):
        d = v[:, ring] - origin[:, None]
        assert np.allclose(np.einsum("nij,nj->ni", d, axis), 0, atol=1e-12)
        assert np.allclose(np.linalg.norm(d, axis=2), r[:, None], rtol=1e-12)


def test_one_mesh_per_kind_keeps_tree_rows(tiny_tree):
    ms = meshing.tree_meshes(tiny_tree)
    assert set(ms) == {"trunk", "branch", "spur"}
    for name, m in ms.items():
        assert np.all(tiny_tree.kind[m.cylinder] == model.KINDS[name])


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_mesh_cli_exports(cli, tmp_path, suffix):
    import trimesh

    out = tmp_path / f"tiny{suffix}"
    res = cli("trees", "mesh", ROOT / "trees" / "tiny_s0_000.json", "--out", out, "--segments", "8")
    assert res.exit_code == 0, res.output
    loaded = trimesh.load(out)
    n_faces = sum(len(g.faces) for g in loaded.geometry.values()) if hasattr(loaded, "geometry") else len(loaded.faces)
    assert n_faces == 28 * 4 * 8
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no temp files left behind


def test_mesh_cli_rejects_bad_suffix_and_segments(cli, tmp_path):
    tree = ROOT / "trees" / "tiny_s0_000.json"
    res = cli("trees", "mesh", tree, "--out", tmp_path / "x.obj")
    assert res.exit_code == 2 and "must end in .ply or .glb" in res.stderr
    res = cli("trees", "mesh", tree, "--out", tmp_path / "x.ply", "--segments", "2")
    assert res.exit_code == 2 and "--segments" in res.stderr
    assert list(tmp_path.iterdir()) == []
