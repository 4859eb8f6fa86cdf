"""`dataset view`: the Rerun recording, loaded back with Rerun's own dataframe API, entity by entity."""

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen import frames as frames_lib

pytestmark = pytest.mark.blender  # the shared tiny dataset


def _cell(table, column, row):
    """One cell of a Rerun dataframe column as a flat numpy array (None where nothing was logged)."""
    v = table.column(column)[row].values
    while v is not None and hasattr(v, "flatten"):  # lists of fixed-size lists down to the numbers
        v = v.flatten()
    return None if v is None else np.asarray(v)


def test_recording_holds_images_depth_labels_cameras_trees_and_a_prediction(ref, tmp_path, cli):
    import rerun as rr

    from orchardgen.trees import model

    frames = list(dataset.open(ref).where(split="val"))
    src = tmp_path / "pred"
    src.mkdir()
    for f in frames:
        np.save(src / f"{f['frame_id']}.npy", (f["depth"] * 2).astype(np.float32))
    assert cli("predictions", "import", ref, "--name", "twice", "--from", src).exit_code == 0
    out = tmp_path / "val.rrd"
    res = cli("dataset", "view", ref, "--out", out, "--split", "validation", "--pred", "twice")
    assert res.exit_code == 0 and "wrote 4 frames of 1 trees" in res.output, res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred", "val.rrd"]  # no temp file left
    rec = rr.dataframe.load_recording(str(out))
    entities = {c.entity_path for c in rec.schema().component_columns()}
    assert {"/world", "/world/camera", "/world/camera/rgb", "/world/camera/depth", "/world/camera/labels",
            "/world/camera/pred/twice", "/world/tree", "/world/tree/trunk", "/world/tree/branch",
            "/world/tree/spur", "/frame_id"} <= entities
    t = rec.view(index="frame", contents="/**").select().read_all()
    assert t.num_rows == 4 and t.column("frame").to_pylist() == [0, 1, 2, 3]
    for i, f in enumerate(frames):
        assert t.column("/frame_id:Text")[i].as_py() == [f["frame_id"]]
        H, W = f["depth"].shape
        rgb = _cell(t, "/world/camera/rgb:ImageBuffer", i).view(np.uint8).reshape(H, W, 3)
        assert np.array_equal(rgb, f["rgb"])
        depth = _cell(t, "/world/camera/depth:ImageBuffer", i).view(np.float32).reshape(H, W)
        assert np.array_equal(depth, f["depth"])
        assert _cell(t, "/world/camera/depth:DepthMeter", i).tolist() == [1.0]
        pred = _cell(t, "/world/camera/pred/twice:ImageBuffer", i).view(np.float32).reshape(H, W)
        assert np.allclose(pred, 2 * f["depth"])
        labels = _cell(t, "/world/camera/labels:ImageBuffer", i).view(np.uint8).reshape(H, W)
        assert np.array_equal(labels, f["labels"])
        # Rerun stores 3x3 matrices column-major
        K = _cell(t, "/world/camera:PinholeProjection", i).reshape(3, 3).T
        assert np.allclose(K, f["K"], rtol=1e-6)
        assert _cell(t, "/world/camera:Resolution", i).tolist() == [W, H]
        assert np.allclose(_cell(t, "/world/camera:Translation3D", i), f["cam2world"][:3, 3], atol=1e-6)
        R = _cell(t, "/world/camera:TransformMat3x3", i).reshape(3, 3).T
        assert np.allclose(R, f["cam2world"][:3, :3], atol=1e-6)
        assert np.allclose(_cell(t, "/world/tree:Translation3D", i), f["tree_to_world"][:3, 3], atol=1e-6)
    tree = model.load(ref / "trees" / f"{frames[0]['tree_id']}.json")
    lengths = np.linalg.norm(tree.end - tree.start, axis=1)
    for name, kind in model.KINDS.items():
        m = tree.kind == kind
        got = _cell(t, f"/world/tree/{name}:Length", 0)
        assert np.allclose(got, lengths[m], rtol=1e-6), name
        assert np.allclose(_cell(t, f"/world/tree/{name}:PoseTranslation3D", 0).reshape(-1, 3), tree.start[m], atol=1e-6)
        # the quaternion turns +z onto the cylinder's axis
        q = _cell(t, f"/world/tree/{name}:PoseRotationQuat", 0).reshape(-1, 4)
        x, y, z, w = q.T
        axis = np.column_stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        want = (tree.end - tree.start)[m] / lengths[m][:, None]
        assert np.allclose(axis, want, atol=1e-5), name
    ctx = t.column("/world/camera:AnnotationContext")[0].as_py()[0]
    classes = {c["class_id"]: c["class_description"]["info"] for c in ctx}
    from orchardgen.preview import LABEL_COLOURS

    assert {i: c["label"] for i, c in classes.items()} == {i: n for n, i in frames_lib.LABELS.items()}
    r, g, b = (int(x) for x in LABEL_COLOURS[3])
    assert classes[3]["color"] == (r << 24) | (g << 16) | (b << 8) | 255  # RGBA packed


def test_bad_output_and_selection_are_one_line(ref, tmp_path, cli):
    res = cli("dataset", "view", ref, "--out", tmp_path / "x.mp4")
    assert res.exit_code == 2 and "a Rerun recording file ends in .rrd" in res.output
    res = cli("dataset", "view", ref, "--out", tmp_path / "nope" / "x.rrd")
    assert res.exit_code == 2 and "no such folder" in res.output
    res = cli("dataset", "view", ref, "--out", tmp_path / "x.rrd", "--tree", "no_such_tree")
    assert res.exit_code == 2 and "tree: 'no_such_tree' matches nothing" in res.output and "its trees are" in res.output
    assert list(tmp_path.iterdir()) == []


def test_spawn_starts_the_viewer_on_the_file_or_says_there_is_none(ref, tmp_path, cli, monkeypatch):
    import subprocess

    from orchardgen import view

    started = []

    class FakePopen:  # the viewer needs a display: record what would be started
        def __init__(self, args, **kw):
            started.append(args)

    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    monkeypatch.setattr(view.shutil, "which", lambda name: "/opt/rerun/bin/rerun" if name == "rerun" else None)
    out = tmp_path / "a.rrd"
    res = cli("dataset", "view", ref, "--out", out, "--max-frames", "1", "--spawn")
    assert res.exit_code == 0 and "viewer started" in res.output and started == [["/opt/rerun/bin/rerun", str(out)]]
    monkeypatch.setattr(view.shutil, "which", lambda name: None)
    res = cli("dataset", "view", ref, "--out", tmp_path / "b.rrd", "--max-frames", "1", "--spawn")
    assert res.exit_code == 0 and "no Rerun viewer" in res.output and (tmp_path / "b.rrd").is_file()
