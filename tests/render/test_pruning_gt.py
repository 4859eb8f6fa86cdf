"""Pruning ground truth (issue 18), proven on real Cycles renders of the tiny tree: per-pixel part ids, cylinder ids
and radii back-project onto their own cylinders; cut points project onto their pixels and lie on their parent's
surface; an occluded cut point is flagged invisible; shards (schema /3) carry it all, /2 shards still read; the
COCO export round-trips through pycocotools; eval by part / diameter and the cut-point error; previews.

One Blender process renders the scene once per session: the geometry scene's seven views, plus a copy of the
first view with a small box between the camera and one spur's cut point."""

import json

import numpy as np
import pytest

from orchardgen import camera, frames, vocab
from orchardgen.trees import model
from orchardgen.trees import parts as pruning
from tests.helpers import DATA, TINY
from tests.helpers.render import render_jobs

pytestmark = pytest.mark.blender

BLOCKER = 0.03  # edge of the box put in front of a cut point (m)


def _pick_spur(tree, t2w, c2w):
    """The spur whose cut point best faces the camera (on the near side of its parent, the spur across the
    view): the one to hide behind a blocker."""
    ps = pruning.parts_of(tree)
    cam = c2w[:3, 3]
    best, best_score = None, -np.inf
    for p in range(len(ps)):
        if ps.kinds[p] != "spur":
            continue
        r = ps.root[p]
        q = tree.parent[r]
        a, b = tree.start[q], tree.end[q]
        foot = a + np.clip(np.dot(ps.cut[p] - a, b - a) / np.dot(b - a, b - a), 0, 1) * (b - a)
        normal = (ps.cut[p] - foot) @ t2w[:3, :3].T
        normal /= np.linalg.norm(normal)
        axis = (tree.end[r] - tree.start[r]) @ t2w[:3, :3].T
        axis /= np.linalg.norm(axis)
        cw = ps.cut[p] @ t2w[:3, :3].T + t2w[:3, 3]
        view = (cw - cam) / np.linalg.norm(cw - cam)
        score = -np.dot(normal, view) + (1 - abs(np.dot(axis, view)))
        if score > best_score:
            best, best_score = p, score
    return best, ps.cut[best] @ t2w[:3, :3].T + t2w[:3, 3]


@pytest.fixture(scope="session")
def pruning_render(tmp_path_factory):
    out = tmp_path_factory.mktemp("pruning") / "frames"
    tree = model.load(TINY)
    info = {}

    def edit(job):
        fr = job["frames"][0]
        if fr["meta"]["camera_set"] != "close":
            return job
        c2w, t2w = np.asarray(fr["cam2world"]), np.asarray(fr["meta"]["tree_to_world"])
        p, cut = _pick_spur(tree, t2w, c2w)
        pose = np.eye(4)
        pose[:3, :3] = c2w[:3, :3]
        pose[:3, 3] = c2w[:3, 3] + 0.3 * (cut - c2w[:3, 3])
        blocked = json.loads(json.dumps(fr))
        blocked["frame_id"] = fr["frame_id"][:-1] + "b"
        blocked["meta"].update(frame_id=blocked["frame_id"], view="b", box_present=True, box_size=[BLOCKER] * 3)
        blocked["box_to_world"] = pose.tolist()
        job["frames"].append(blocked)
        job["box"] = {"size": [BLOCKER] * 3, "class_id": vocab.LABELS["box"]}
        info.update(part_id=p + 1, clear=fr["frame_id"], blocked=blocked["frame_id"])
        return job

    render_jobs(out, DATA / "geometry_scene.toml", edit=edit)
    got = {fid: frames.read(out, fid) for fid in frames.list_ids(out)}
    return out, got, info


def _closed_distance(points, a, b, r0, r1):
    """Distance of each point to the closed surface (side and caps) of its own frustum (a, b, r0, r1 row-wise),
    and the frustum's radius at the point's axial position."""
    ab = b - a
    L = np.linalg.norm(ab, axis=1)
    u = ab / L[:, None]
    s = np.einsum("nk,nk->n", points - a, u)
    radial = np.linalg.norm(points - a - s[:, None] * u, axis=1)
    t = np.clip(s / L, 0, 1)
    r = r0 + t * (r1 - r0)
    side = np.hypot(radial - r, np.maximum(0, np.maximum(-s, s - L)))  # to the side (beyond the ends: its rim)
    cap = np.where(radial <= r, np.minimum(np.abs(s), np.abs(s - L)), np.inf)  # to the end discs
    return np.minimum(side, cap), r


def test_instances_back_project_onto_their_own_cylinders(pruning_render):
    _, got, _ = pruning_render
    tree = model.load(TINY)
    kind_code = {"trunk": 1, "branch": 2, "spur": 3}
    errors, radius_err, seen = [], [], set()
    for fid, f in got.items():
        labels, pid, cid, rad = f["labels"], f["part_ids"], f["cylinder_ids"], f["radius"]
        assert pid.dtype == np.int32 and cid.dtype == np.int32 and rad.dtype == np.float32
        tree_px = np.isin(labels, (1, 2, 3))
        # Every tree pixel has a part, a cylinder and a radius; nothing else has.
        assert np.array_equal(pid > 0, tree_px) and np.array_equal(cid > 0, tree_px) and np.array_equal(rad > 0, tree_px)
        # Kinds agree with labels on 100 % of the tree pixels; cylinder and part ids agree with the tree file.
        table = f["parts"]
        assert [p["id"] for p in table] == list(range(1, len(table) + 1))
        kinds = np.array([0] + [kind_code[p["kind"]] for p in table])
        assert np.array_equal(kinds[pid[tree_px]], labels[tree_px]), fid
        rows = cid[tree_px] - 1
        names = np.array([""] + [p["part"] for p in table])
        assert np.array_equal(np.array(tree.part)[rows], names[pid[tree_px]])
        assert np.array_equal(tree.kind[rows], labels[tree_px])
        assert [p["pixels"] for p in table] == np.bincount(pid.ravel(), minlength=len(table) + 1)[1:].tolist()
        pts = camera.backproject(f["K"], f["cam2world"], f["depth"], tree_px)  # row-major, as rows
        t2w = np.asarray(f["meta"]["tree_to_world"])
        local = (pts - t2w[:3, 3]) @ t2w[:3, :3]
        d, r = _closed_distance(local, tree.start[rows], tree.end[rows], tree.radius_start[rows], tree.radius_end[rows])
        errors.append(d)
        radius_err.append(np.abs(rad[tree_px] - r))
        seen.update(labels[tree_px].tolist())
    err = np.concatenate(errors)
    assert seen == {1, 2, 3} and len(err) > 15000
    assert np.median(err) <= 0.5e-3, np.median(err)
    assert np.percentile(err, 99) <= 3e-3, np.percentile(err, 99)
    assert np.concatenate(radius_err).max() <= 1e-4


def test_visible_cut_points_project_and_lie_on_their_parent(pruning_render):
    _, got, _ = pruning_render
    tree = model.load(TINY)
    ps = pruning.parts_of(tree)
    n_visible = 0
    for fid, f in got.items():
        H, W = f["depth"].shape
        t2w = np.asarray(f["meta"]["tree_to_world"])
        for p in f["parts"]:
            if p["parent"] is None:
                assert p["kind"] == "trunk" and p["cut_point_world"] is None and not p["cut_visible"]
                continue
            assert p["kind"] in ("branch", "spur") and p["base_diameter"] > 0 and p["length"] > 0
            if not p["cut_visible"]:
                continue
            n_visible += 1
            cw = np.array(p["cut_point_world"])
            uv = camera.project(f["K"], f["cam2world"], cw[None])[0]
            assert np.hypot(*(uv - p["cut_point_px"])) <= 0.5, (fid, p)
            assert -0.5 <= uv[0] < W - 0.5 and -0.5 <= uv[1] < H - 0.5
            z = camera.world_to_camera(f["cam2world"], cw[None])[0, 2]
            assert abs(z - p["cut_point_depth"]) < 1e-5
            # On the surface of its parent cylinder (the root's parent, or its neighbour at a joint).
            local = (cw - t2w[:3, 3]) @ t2w[:3, :3]
            root = ps.root[p["id"] - 1]
            q = tree.parent[root]
            cand = [q] + [int(c) for c in np.flatnonzero(tree.parent == q) if ps.of_row[c] == ps.of_row[q]]
            cand += [int(tree.parent[q])] if tree.parent[q] >= 0 and ps.of_row[tree.parent[q]] == ps.of_row[q] else []
            d, _ = _closed_distance(np.repeat(local[None], len(cand), 0), tree.start[cand], tree.end[cand],
                                    tree.radius_start[cand], tree.radius_end[cand])
            assert d.min() <= 1e-3, (fid, p, d)
            assert np.hypot(*(np.array(p["cut_point_px"]) - uv)) <= 0.5
            # Its pixel shows the part or its parent at about its depth.
            u, v = (int(np.floor(x + 0.5)) for x in p["cut_point_px"])
            assert f["part_ids"][v, u] in (p["id"], p["parent"])
            assert abs(f["depth"][v, u] - z) <= 2 * p["base_diameter"] + 0.01
    assert n_visible >= 15, n_visible


def test_an_occluded_cut_point_is_flagged_invisible(pruning_render):
    _, got, info = pruning_render
    clear, blocked = got[info["clear"]], got[info["blocked"]]
    pc, pb = clear["parts"][info["part_id"] - 1], blocked["parts"][info["part_id"] - 1]
    assert pc["kind"] == "spur" and pc["cut_visible"], pc  # seen without the blocker
    assert pb["cut_point_px"] == pc["cut_point_px"] and not pb["cut_visible"]  # same camera, box in front
    u, v = (int(np.floor(x + 0.5)) for x in pb["cut_point_px"])
    assert blocked["labels"][v, u] == vocab.LABELS["box"] and blocked["part_ids"][v, u] == 0
    assert blocked["depth"][v, u] < pb["cut_point_depth"] * 0.5
    # The other cut points keep their visibility unless the box hides them too.
    for a, b in zip(clear["parts"], blocked["parts"]):
        if a["cut_visible"] and not b["cut_visible"]:
            u, v = (int(np.floor(x + 0.5)) for x in b["cut_point_px"])
            assert blocked["labels"][v, u] == vocab.LABELS["box"]


# ----------------------------------------------------------------------------- shards, export, eval, previews


@pytest.fixture(scope="session")
def pruning_dataset(pruning_render, tmp_path_factory):
    """The rendered frames as a finished dataset: one shard per camera set (split val)."""
    from orchardgen.dataset import manifest, shard

    src, got, _ = pruning_render
    root = tmp_path_factory.mktemp("pruning_ds") / "data"
    entries = []
    for cs in ("close", "portrait"):
        ids = sorted(fid for fid in got if f".{cs}." in fid)
        task = f"tiny_s0_000.bark_brown.{cs}"
        path = root / "shards" / "val" / "tiny_s0_000" / f"{task}.parquet"
        shard.write(path, (shard.frame_row(src, fid, "val") for fid in ids), len(ids),
                    {"schema": shard.SHARD_SCHEMA, "task": {"task_id": task}})
        shard.write_sidecar(root, {"task_id": task, "index": len(entries), "split": "val", "tree_id": "tiny_s0_000",
                                   "config_hash": "0" * 64, "seed": 0}, len(ids), {})
        entries.append({"path": str(path.relative_to(root)), "task_id": task, "tree_id": "tiny_s0_000",
                        "split": "val", "material": "bark_brown", "camera_set": cs, "rows": len(ids),
                        "bytes": path.stat().st_size, "sha256": shard.sha256_file(path)})
    n = sum(e["rows"] for e in entries)
    doc = {"schema": manifest.MANIFEST_SCHEMA, "name": "pruning", "splits": {"val": ["tiny_s0_000"]},
           "shards": entries, "totals": {"frames": n, "shards": len(entries), "trees": 1,
                                         "bytes": sum(e["bytes"] for e in entries)}}
    (root / "dataset.json").write_text(json.dumps(doc))
    return root


def test_shards_carry_the_pruning_ground_truth(pruning_render, pruning_dataset):
    from orchardgen import dataset
    from orchardgen.dataset import columns, shard
    from orchardgen.dataset.validate import validate

    _, got, _ = pruning_render
    assert columns.SCHEMA_VERSION >= 3 and shard.SHARD_SCHEMA == f"orchardgen.shard/{columns.SCHEMA_VERSION}"  # /3 added them
    assert validate(pruning_dataset) == []
    ds = dataset.open(pruning_dataset)
    n = 0
    for f in ds.frames():
        g = got[f["frame_id"]]
        for k in ("part_ids", "cylinder_ids", "radius"):
            assert f[k].dtype == g[k].dtype and np.array_equal(f[k], g[k]), k
        assert f["parts"] == g["parts"]
        assert "parts" not in f["meta"] and "timings" not in f["meta"]  # its own column, not repeated
        n += 1
    assert n == len(got)
    # Projection by decoded name reads just those columns (and what they need).
    f = next(ds.rows(ds.shards[0], columns=["part_ids", "parts"]))
    assert set(f) >= {"part_ids", "parts", "width", "height"} and "rgb" not in f


def test_schema_2_shards_still_read(tmp_path):
    from orchardgen import dataset
    from orchardgen.dataset import export
    from orchardgen.dataset.validate import validate
    from orchardgen.errors import InputError
    from tests.helpers.shards import make_dataset

    d = make_dataset(tmp_path / "v2", version=2)
    assert [p for p in validate(d) if "sidecar" not in p] == []  # no columns asked of /2 shards
    f = next(dataset.open(d).frames())
    assert "depth" in f and "part_ids" not in f and "parts" not in f
    with pytest.raises(InputError, match="no frames with pruning ground truth"):
        export.export(d, tmp_path / "coco", "coco")


def test_coco_export_round_trips_through_pycocotools(pruning_render, pruning_dataset, tmp_path, cli):
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO

    _, got, _ = pruning_render
    res = cli("dataset", "export", pruning_dataset, "--out", tmp_path / "coco", "--format", "coco")
    assert res.exit_code == 0, res.output
    coco = COCO(str(tmp_path / "coco" / "annotations.json"))
    assert {c["name"]: c["id"] for c in coco.loadCats(coco.getCatIds())} == {"trunk": 1, "branch": 2, "spur": 3}
    assert len(coco.getImgIds()) == len(got)
    n_kp = 0
    for img in coco.loadImgs(coco.getImgIds()):
        f = got[img["frame_id"]]
        assert (tmp_path / "coco" / img["file_name"]).is_file()
        anns = coco.loadAnns(coco.getAnnIds(imgIds=img["id"]))
        seen = {p["id"]: p for p in f["parts"] if p["pixels"] > 0}
        assert sorted(a["part_id"] for a in anns) == sorted(seen)  # one annotation per visible part
        for a in anns:
            p = seen[a["part_id"]]
            m = coco.annToMask(a)
            assert m.sum() == a["area"] == p["pixels"] == mask_utils.area(a["segmentation"])
            assert np.array_equal(m.astype(bool), f["part_ids"] == p["id"])
            assert coco.loadCats(a["category_id"])[0]["name"] == p["kind"]
            x, y, w, h = a["bbox"]
            v, u = np.nonzero(m)
            assert (x, y, x + w, y + h) == (u.min(), v.min(), u.max() + 1, v.max() + 1)
            if p["cut_visible"]:
                assert a["keypoints"][2] == 2 and a["keypoints"][:2] == pytest.approx(p["cut_point_px"])
                n_kp += 1
            elif p["cut_point_world"] is None:
                assert a["keypoints"] == [0, 0, 0]
    assert n_kp > 5


def test_eval_by_part_diameter_and_cut_points(pruning_render, pruning_dataset, tmp_path, cli):
    from orchardgen.depth import by_part
    from orchardgen.depth.importers import import_dir

    _, got, _ = pruning_render
    offsets = {1: 0.02, 2: 0.01, 3: 0.005}  # trunk, branch, spur
    src = tmp_path / "pred"
    src.mkdir()
    for fid, f in got.items():
        pred = np.where(f["depth"] > 0, f["depth"], 5.0).astype(np.float32)
        for c, off in offsets.items():
            pred[f["labels"] == c] += off
        np.save(src / f"{fid}.npy", pred)
    import_dir(pruning_dataset, "shifted", src, "{frame_id}.npy", kind="metric")
    doc = by_part.score(pruning_dataset, "shifted", split="val")
    for k, c in by_part.CLASSES.items():
        assert doc["by_part"][k]["rmse_pooled"] == pytest.approx(offsets[c], abs=1e-6)
        assert doc["by_part"][k]["pixels"] == sum(int(((f["labels"] == c) & (f["depth"] > 0)).sum()) for f in got.values())
    bins = doc["by_diameter_mm"]
    assert list(bins) == ["<5", "5-10", "10-20", ">20"]
    assert sum(b["pixels"] for b in bins.values()) == sum(int((f["part_ids"] > 0).sum()) for f in got.values())
    thick = np.concatenate([2000 * f["radius"][f["part_ids"] > 0] for f in got.values()])
    off = np.concatenate([np.vectorize(offsets.get)(f["labels"][f["part_ids"] > 0]) for f in got.values()])
    assert bins["<5"]["pixels"] == 0 and bins["<5"]["rmse_pooled"] is None  # the tiny tree's spurs end at 6 mm
    for name, sel in (("5-10", thick < 10), ("10-20", (thick >= 10) & (thick <= 20)), (">20", thick > 20)):
        assert bins[name]["pixels"] == int(sel.sum()) > 0
        assert bins[name]["rmse_pooled"] == pytest.approx(np.sqrt(np.mean(off[sel] ** 2)), abs=1e-6)
    cut = doc["cut_point_depth_error"]
    want = sum(1 for f in got.values() for p in f["parts"] if p["kind"] == "spur" and p["cut_visible"])
    assert cut["count"] == want > 0
    # A visible spur cut point's pixel shows the spur (+5 mm) or its parent (+10 or +20 mm).
    assert 0.005 - 1e-6 <= cut["mean"] <= 0.02 + 1e-6 and cut["rmse"] <= 0.02 + 1e-6
    assert doc["frames"] == len(got) and doc["frames_without_parts"] == 0
    # The CLI hook.
    res = cli("predictions", "eval", pruning_dataset, "--pred", "shifted", "--mask", "tree", "--by", "part", "--by", "diameter",
              "--out", tmp_path / "eval.json")
    assert res.exit_code == 0, res.output
    written = json.loads((tmp_path / "eval.json").read_text())
    assert written["pruning"]["by_part"]["spur"]["rmse_pooled"] == pytest.approx(0.005, abs=1e-6)
    assert written["pruning"]["cut_point_depth_error"]["count"] == want
    assert "cut points (visible spurs)" in res.output


def test_previews_show_part_instances_and_cut_points(pruning_render, pruning_dataset, tmp_path):
    from orchardgen.dataset.gallery import write_gallery
    from orchardgen.preview import contact_sheet, instances_panel

    _, got, info = pruning_render
    f = got[info["clear"]]
    H, W = f["depth"].shape
    plain = contact_sheet(f["rgb"], f["depth"], f["labels"])
    sheet = contact_sheet(f["rgb"], f["depth"], f["labels"], f["part_ids"], f["parts"])
    assert sheet.shape[0] == H and sheet.shape[1] == plain.shape[1] + 4 + W
    panel = instances_panel(f["rgb"], f["part_ids"], f["parts"])
    # Each part in one colour of its own.
    colour = {}
    for i in np.unique(f["part_ids"][f["part_ids"] > 0]):
        c = {tuple(x) for x in panel[f["part_ids"] == i].tolist()}
        colour[int(i)] = c
    assert len(set.union(*colour.values())) >= len(colour) >= 5
    p = f["parts"][info["part_id"] - 1]
    u, v = (int(round(x)) for x in p["cut_point_px"])
    ring = panel[max(v - 8, 0):v + 9, max(u - 8, 0):u + 9]
    assert (ring == 255).all(axis=2).any()  # the white ring of a visible cut point
    assert write_gallery(pruning_dataset, tmp_path / "gallery", per_shard=1) == 2
    from orchardgen.dataset.gallery import PANEL_WIDTH

    png = sorted((tmp_path / "gallery").glob("*.close.*.parts.png"))[0]  # the parts panel is there
    shown = frames.decode_png(png.read_bytes(), rgb=True)
    assert shown.shape[1] == min(W, PANEL_WIDTH)
