"""Sensor depth (orchardgen.sensors): presets, passive stereo (SGBM) and time of flight.

Here: the tests of it that render with Blender or need a rendered dataset (some through the CLI in a
process); the rest is in tests/unit/test_sensors.py.
"""

import json
import shutil

import cv2
import numpy as np
import pytest

from orchardgen import camera, frames
from tests.helpers import TINY, run_process
from tests.helpers.render import render_jobs
from tests.helpers.stereo import noise_texture, plane_view


# ------------------------------------------------------------------------------------------ synthetic views

@pytest.fixture(scope="module")
def tex():
    """Multi-octave noise on a 4 mm grid over 4 m (tests/helpers/stereo.py)."""
    return noise_texture()


# ------------------------------------------------------------------------------------------ presets


# ------------------------------------------------------------------------------------------ stereo


# ------------------------------------------------------------------------------------------ time of flight


# ------------------------------------------------------------------------------------------ the tiny tree

RIG_SCENE = """schema = "orchardgen.scene/1"
name = "sensor_rig"

[render]
resolution = [960, 540]
samples = 8

[ground]
enabled = false

[trellis]
enabled = false

[camera_sets.rig]
[[camera_sets.rig.shots]]
type = "fixed"
positions = [[0.0, -2.5, 0.62]]
targets = [[0.0, 0.0, 0.62]]
stereo_baseline = 0.12
"""
BACKDROP_Z = 4.0  # planar depth of the backdrop (the tree's trunk is at 2.5 m)


@pytest.fixture(scope="module")
def tree_dataset(tmp_path_factory, tex):
    """A rendered 0.12 m stereo pair of the tiny tree at 2.5 m, a textured backdrop composited behind it, as a
    dataset (one shard, split val)."""
    from orchardgen.dataset import manifest, shard

    root = tmp_path_factory.mktemp("sensor_tree")
    (root / "rig.toml").write_text(RIG_SCENE)
    src = render_jobs(root / "frames", root / "rig.toml", gt_only=False)
    ids = frames.list_ids(src)
    assert [i.rsplit(".", 1)[1] for i in ids] == ["l", "r"]
    comp = root / "composited"
    shutil.copytree(src, comp)
    Kf = frames.read(src, ids[0])["K"]
    for fid, x in zip(ids, (0.0, 0.12)):
        f = frames.read(src, fid)
        back, _ = plane_view(tex, [0, 0, -1.0], BACKDROP_Z, [x, 0, 0], Kf, (f["rgb"].shape[1], f["rgb"].shape[0]))
        back = 60 + 0.5 * (back - 128)  # a darker, lower-contrast row behind
        img = f["rgb"].astype(np.float32)
        sky = f["depth"] <= 0
        img[sky] = back[sky][:, None]
        cv2.imwrite(str(comp / f"{fid}.rgb.png"), np.clip(np.rint(img), 0, 255).astype(np.uint8)[:, :, ::-1])
    data = root / "data"
    task = "tiny_s0_000.bark_brown.rig"
    path = data / "shards" / "val" / "tiny_s0_000" / f"{task}.parquet"
    shard.write(path, (shard.frame_row(comp, fid, "val") for fid in ids), len(ids),
                {"schema": shard.SHARD_SCHEMA, "task": {"task_id": task}})
    shard.write_sidecar(data, {"task_id": task, "index": 0, "split": "val", "tree_id": "tiny_s0_000",
                               "config_hash": "0" * 64, "seed": 0}, len(ids), {})
    entry = {"path": str(path.relative_to(data)), "task_id": task, "tree_id": "tiny_s0_000", "split": "val",
             "material": "bark_brown", "camera_set": "rig", "rows": len(ids), "bytes": path.stat().st_size,
             "sha256": shard.sha256_file(path)}
    (data / "dataset.json").write_text(json.dumps({
        "schema": manifest.MANIFEST_SCHEMA, "name": "sensor_tree", "splits": {"val": ["tiny_s0_000"]},
        "shards": [entry], "totals": {"frames": len(ids), "shards": 1, "trees": 1, "bytes": entry["bytes"]}}))
    return data, ids


def _surface_distance(points, tree, to_world):
    a = tree.start @ to_world[:3, :3].T + to_world[:3, 3]
    b = tree.end @ to_world[:3, :3].T + to_world[:3, 3]
    ab = b - a
    out = []
    for chunk in np.array_split(points, max(1, len(points) // 2000)):
        t = np.clip(np.einsum("nmk,mk->nm", chunk[:, None, :] - a[None], ab) / (ab * ab).sum(1), 0, 1)
        d = np.linalg.norm(chunk[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2)
        out.append(np.abs(d - (tree.radius_start + t * (tree.radius_end - tree.radius_start))).min(axis=1))
    return np.concatenate(out)


def test_tree_stereo_through_the_cli(tree_dataset, cli):
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet
    from orchardgen.trees import model

    data, ids = tree_dataset
    res = cli("predictions", "sensor", data, "--sensor", "zed2i")
    assert res.exit_code == 0, res.output
    assert "wrote prediction set zed2i" in res.stdout and "baseline 0.12 m" in res.stdout
    ps = PredictionSet(data, "zed2i")
    rec = ps.manifest["sensor"]
    assert ps.kind == "metric" and rec["type"] == "stereo" and rec["params"]["block_size"] == 5
    assert rec["frames_measured"] == 1 and ps.manifest["missing"] == [ids[1]]
    assert rec["rigs"][0]["baseline_m"] == pytest.approx(0.12, abs=1e-6) and rec["baseline_differs"] is None
    f = dataset.open(data).get(ids[0])
    [(fid, z)] = list(ps.iter_task("tiny_s0_000.bark_brown.rig"))
    assert fid == ids[0] and z.shape == f["depth"].shape

    tree = model.load(TINY)
    lab, ok = f["labels"], np.isfinite(z)
    valid = {c: float(ok[lab == code].mean()) for c, code in (("trunk", 1), ("branch", 2), ("spur", 3))}
    tree_px = ok & (lab >= 1) & (lab <= 3)
    err = _surface_distance(camera.backproject(f["K"], f["cam2world"], np.where(tree_px, z, 0), tree_px), tree,
                            np.asarray(f["meta"]["tree_to_world"]))
    per = {c: 1000 * np.median(err[lab[tree_px] == code]) for c, code in (("trunk", 1), ("branch", 2), ("spur", 3))}
    print(f"\nzed2i on the tiny tree at 2.5 m (960x540, f {f['K'][0, 0]:.0f} px, backdrop at {BACKDROP_Z} m):"
          f" valid trunk {valid['trunk']:.3f} branch {valid['branch']:.3f} spur {valid['spur']:.3f};"
          f" valid tree pixels {tree_px.sum()}, distance to the cylinders median {1000 * np.median(err):.1f} mm"
          f" (trunk {per['trunk']:.1f}, branch {per['branch']:.1f}, spur {per['spur']:.1f} mm)")
    assert valid["spur"] < valid["trunk"]
    assert np.median(err) <= 0.01

    # eval reports coverage and the RMSE over measured pixels beside the all-pixel figures.
    out = data / "eval_zed2i.json"
    res = cli("predictions", "eval", data, "--pred", "zed2i", "--mask", "tree", "--no-plots", "--out", out)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())["sensor"]
    assert doc["coverage_by_class"]["spur"]["coverage"] == pytest.approx(valid["spur"])
    assert doc["coverage"] == pytest.approx(tree_px.sum() / np.isin(lab, (1, 2, 3)).sum())
    assert doc["measured"]["rmse_pooled"] < json.loads(out.read_text())["pooled"]["rmse"]
    assert "sensor zed2i: coverage" in res.stdout and "spur" in res.stdout

    # The same sensor as a named prediction set (seeded: identical), ToF beside it, compared on shared frames.
    assert cli("predictions", "sensor", data, "--sensor", "zed2i", "--name", "zed2i_b").exit_code == 0
    [(_, z2)] = list(PredictionSet(data, "zed2i_b").iter_task("tiny_s0_000.bark_brown.rig"))
    assert np.array_equal(z, z2, equal_nan=True)
    assert cli("predictions", "sensor", data, "--sensor", "azure_kinect_nfov", "--name", "tof").exit_code == 0
    tof_set = PredictionSet(data, "tof")
    assert tof_set.manifest["sensor"]["frames_measured"] == 2 and tof_set.manifest["missing"] == []
    out = data / "eval_vs.json"
    res = cli("predictions", "eval", data, "--pred", "zed2i", "--against", "tof", "--mask", "trunk", "--no-plots", "--out", out)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["shared"]["frames_compared"] == 1 and "sensor" in doc["against"]
    assert res.stdout.count("sensor ") >= 2


def test_sensor_cli_errors(tree_dataset):
    data, _ = tree_dataset
    res = run_process("predictions", "sensor", data, "--sensor", "kinect")
    assert res.returncode == 2 and "--sensor: must be one of zed2i" in res.stderr
    res = run_process("predictions", "sensor", data, "--sensor", "zed2i", "--param", "block_size=4")
    assert res.returncode == 2 and res.stderr.strip().endswith("block_size: must be odd, got 4")
    res = run_process("predictions", "sensor", data, "--sensor", "zed2i", "--split", "train")
    assert res.returncode == 2 and "no shards match" in res.stderr
