"""The calibration study's numbers (issue 14): invalid pixels scored at the floor and counted in calibrate
fit/sweep/apply, anchor and eval; RMSE per image and pooled; depth kinds and lenses checked; provenance
checked; eval of two sets on the frames they share. Rendered data (the session's tiny dataset) where the
numbers matter, synthetic shards (tests/unit/test_columns.py) for the checks."""

import json
import math
import shutil

import numpy as np
import pytest

from orchardgen import dataset, fisheye
from orchardgen.calib import anchor
from orchardgen.depth import pairs as dpairs
from orchardgen.depth.predictions import PredictionSet, Writer
from orchardgen.errors import InputError
from tests.helpers.shards import make_dataset

ALPHA, BETA = 1.5, 0.1


def _one_line_error(res, *needles):
    assert res.exit_code == 2, (res.exit_code, res.output, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("orchardgen: error: ")]
    assert len(lines) == 1, res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# ------------------------------------------------------------------ rendered data: the numbers themselves


# ------------------------------------------------------------------ synthetic shards: the checks

def _mixed(root):
    """Pinhole shards t0 (train), t2 (val) and fisheye (range depth) shards t1 (train), t3 (val)."""
    d = make_dataset(root / "d", (("t0", "train", "box"), ("t2", "val", "box")), n=4)
    fish = make_dataset(root / "f", (("t1", "train", "fish"), ("t3", "val", "fish")), n=4, fish=True, seed=1)
    man = json.loads((d / "dataset.json").read_text())
    fman = json.loads((fish / "dataset.json").read_text())
    for e in fman["shards"]:
        (d / e["path"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(fish / e["path"], d / e["path"])
        man["shards"].append(e)
    for k, v in fman["splits"].items():
        man["splits"].setdefault(k, []).extend(v)
    man["totals"]["frames"] += fman["totals"]["frames"]
    (d / "dataset.json").write_text(json.dumps(man, indent=1))
    return d


def _write(d, name, value=lambda f: 2.0 * f["depth"] + 1.0, kind="metric", depth_kind=None, keep=None):
    ds = dataset.open(d)
    w = Writer(d, name, kind, {"test": True})
    for e in ds.shards:
        cols = ["frame_id", "depth", "labels", "depth_kind", "camera_model", "K", "camera_params"]
        fs = [f for f in ds.rows(e, columns=cols, depth_kind=depth_kind)
              if keep is None or keep(e, f)]
        w.write_task(e["task_id"], ((f["frame_id"], value(f).astype(np.float32)) for f in fs))
    w.finish([], [])
    return PredictionSet(d, name)


@pytest.fixture
def mixed(tmp_path):
    return _mixed(tmp_path)


def test_range_and_fisheye_frames_are_refused_unless_told(mixed, cli, tmp_path):
    d = mixed
    _write(d, "as_stored")
    for args in (("calibrate", "fit", d, "--pred", "as_stored", "--out", tmp_path / "c.json"),
                 ("calibrate", "sweep", d, "--pred", "as_stored", "--out", tmp_path / "sw"),
                 ("calibrate", "anchors", d, "--pred", "as_stored", "--out", tmp_path / "a.json"),
                 ("predictions", "eval", d, "--pred", "as_stored", "--no-plots", "--out", tmp_path / "e.json")):
        _one_line_error(cli(*args), "range depth from a fisheye_equisolid camera", "mixes planar and range",
                        "--depth-kind planar")
    assert not (tmp_path / "c.json").exists()
    # Told how: range becomes planar z through the reader, and predictions of planar depth fit exactly.
    _write(d, "planar", depth_kind="planar")
    res = cli("calibrate", "fit", d, "--pred", "planar", "--depth-kind", "planar", "--out", tmp_path / "c.json")
    assert res.exit_code == 0, res.stderr
    doc = json.loads((tmp_path / "c.json").read_text())
    assert doc["depth_kind"] == "planar" and doc["frames"]["depth_converted"] == 8
    assert doc["global"]["alpha"] == pytest.approx(0.5, rel=1e-6) and doc["global"]["beta"] == pytest.approx(-0.5, abs=1e-5)
    assert doc["global"]["val_rmse_per_image"] < 1e-5 and doc["provenance"]["depth_kind"] == "planar"
    # ... or planar z becomes range.
    _write(d, "range", depth_kind="range")
    fit = cli("calibrate", "fit", d, "--pred", "range", "--depth-kind", "range", "--out", tmp_path / "r.json")
    assert fit.exit_code == 0 and json.loads((tmp_path / "r.json").read_text())["global"]["val_rmse_pooled"] < 1e-5
    _write(d, "planar_m", value=lambda f: f["depth"], depth_kind="planar")
    res = cli("predictions", "eval", d, "--pred", "planar_m", "--depth-kind", "planar", "--mask", "tree", "--no-plots",
              "--out", tmp_path / "e.json")
    assert res.exit_code == 0, res.stderr
    assert json.loads((tmp_path / "e.json").read_text())["pooled"]["rmse"] < 1e-6
    res = cli("calibrate", "anchors", d, "--pred", "planar", "--depth-kind", "planar", "--out", tmp_path / "a.json")
    assert res.exit_code == 0, res.stderr
    # Box geometry of a fisheye frame goes through its own lens, in the depth kind compared.
    n = 0
    for f in dpairs.iter_pairs(d, PredictionSet(d, "planar"), dataset.open(d).select(camera_set="fish"),
                              with_geometry=True, depth_kind="planar"):
        if f.box_to_world is None:
            continue
        assert isinstance(f.lens, fisheye.FisheyeLens) and f.depth_kind == "planar"
        m, depth = anchor._box_pixels(f, "geometry")
        want = anchor.box_depth_map(f.K, f.cam2world, f.box_to_world, f.box_size, *f.gt.shape, lens=f.lens)
        assert np.array_equal(depth, want)
        n += 1
    assert n == 4
    # Only the frames with a prediction count: a set without the fisheye frames needs no option.
    _write(d, "pinhole_only", keep=lambda e, f: e["camera_set"] == "box")
    assert cli("calibrate", "fit", d, "--pred", "pinhole_only", "--out", tmp_path / "p.json").exit_code == 0


def test_fisheye_box_depth_map_follows_the_lens():
    lens = fisheye.FisheyeLens("fisheye_equisolid", 120, 90, math.radians(170), lens_mm=9.0)
    cam2world = np.eye(4)
    box_to_world = np.eye(4)
    box_to_world[:3, :3] = fisheye.look_along(np.array([0.6, 0.3, 0.5]))
    box_to_world[:3, 3] = [0.6, 0.3, 0.5]  # far off axis: where a fisheye and its linearised K differ
    size = (0.2, 0.2, 0.1)
    K = fisheye.linear_K(lens)
    rng = anchor.box_depth_map(K, cam2world, box_to_world, size, 90, 120, lens=lens, depth_kind="range")
    hit = rng > 0
    assert hit.sum() > 20
    rays, _ = fisheye.pixel_rays(lens)
    pts = rays[hit] * rng[hit][:, None].astype(np.float64)  # camera = world here
    local = (pts - box_to_world[:3, 3]) @ box_to_world[:3, :3]
    assert np.allclose(np.max(np.abs(local) / (np.array(size) / 2), axis=1), 1.0, atol=1e-4)  # on its surface
    centre, _ = fisheye.project(lens, (box_to_world[:3, 3] - box_to_world[:3, 2] * size[2] / 2)[None])
    assert hit[int(round(centre[0, 1])), int(round(centre[0, 0]))]
    planar = anchor.box_depth_map(K, cam2world, box_to_world, size, 90, 120, lens=lens)
    assert np.allclose(planar[hit], rng[hit] * rays[hit][:, 2], rtol=1e-5)
    pinhole = anchor.box_depth_map(K, cam2world, box_to_world, size, 90, 120)
    assert ((pinhole > 0) != hit).sum() > 0.2 * hit.sum()


def test_provenance_is_recorded_and_checked(tmp_path, cli):
    from orchardgen.depth import provenance

    d = make_dataset(tmp_path / "d", (("t0", "train", "box"), ("t1", "train", "box"), ("t2", "val", "box")), n=6)
    ps = _write(d, "a")
    _write(d, "b")
    out = tmp_path / "calib.json"
    assert cli("calibrate", "fit", d, "--pred", "a", "--out", out).exit_code == 0
    doc = json.loads(out.read_text())
    prov = doc["provenance"]
    import hashlib

    assert prov["dataset"]["manifest_sha256"] == hashlib.sha256((d / "dataset.json").read_bytes()).hexdigest()
    assert prov["pred"]["name"] == "a" and prov["pred"]["generation"] == ps.generation
    assert (prov["mask"], prov["space"], prov["config"]) == ("trunk", "depth", doc["config"])
    from orchardgen.documents.calibration import Calibration

    cal = Calibration.read(out)
    assert provenance.check_provenance(cal, d, "a") == []
    # Another prediction set: an error, or with --force a warning.
    _one_line_error(cli("predictions", "calibrate", d, "--calib", out, "--pred", "b", "--name", "b_cal"),
                    "calib.json", "made from prediction set 'a', not 'b'", "--force")
    res = cli("predictions", "calibrate", d, "--calib", out, "--pred", "b", "--name", "b_cal", "--force")
    assert res.exit_code == 0 and "warning" in res.stderr and "made from prediction set 'a'" in res.stderr
    # The same set rewritten since.
    _write(d, "a", value=lambda f: 3.0 * f["depth"])
    _one_line_error(cli("predictions", "calibrate", d, "--calib", out, "--pred", "a", "--name", "a_cal"),
                    "prediction set 'a' was rewritten since")
    with pytest.raises(InputError, match="rewritten since"):
        provenance.check_provenance(cal, d, "a")
    # Another dataset (a copy whose manifest differs).
    other = tmp_path / "other"
    shutil.copytree(d, other)
    man = json.loads((other / "dataset.json").read_text())
    man["name"] = "another"
    (other / "dataset.json").write_text(json.dumps(man))
    with pytest.raises(InputError, match="made from dataset 'synthetic'"):
        provenance.check_provenance(cal, other, "a", where="--calib")
    assert len(provenance.check_provenance(cal, other, "b", force=True)) == 2
    # A hand-written calibration with an empty record: used, with a warning that it was not checked; one
    # without the record is refused (the document requires it).
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({**doc, "provenance": {}}))
    res = cli("predictions", "calibrate", d, "--calib", bare, "--pred", "a", "--name", "a_cal")
    assert res.exit_code == 0 and "records no provenance" in res.stderr
    bare.write_text(json.dumps({k: v for k, v in doc.items() if k != "provenance"}))
    _one_line_error(cli("predictions", "calibrate", d, "--calib", bare, "--pred", "a", "--name", "a_cal"),
                    "bare.json", "provenance: missing")


def test_anchor_best_uses_the_sweep_mask_and_checks_its_provenance(tmp_path, cli):
    d = make_dataset(tmp_path / "d", (("t0", "train", "box"), ("t1", "train", "box"), ("t2", "val", "box")), n=6)
    _write(d, "a")
    _write(d, "b")
    res = cli("calibrate", "sweep", d, "--pred", "a", "--mask", "tree", "--winsor", "0,100", "--erosion", "0",
              "--min-gt-std", "0", "--out", tmp_path / "sw")
    assert res.exit_code == 0, res.stderr
    best = tmp_path / "sw" / "best.json"
    b = json.loads(best.read_text())
    assert b["mask"] == "tree" and b["provenance"]["pred"]["name"] == "a"
    assert b["best"]["val_rmse_per_image"] == b["best_preprocessing_val_rmse_per_image"]
    res = cli("calibrate", "anchors", d, "--pred", "a", "--best", best, "--out", tmp_path / "a1.json")
    assert res.exit_code == 0, res.stderr
    assert json.loads((tmp_path / "a1.json").read_text())["mask"] == "tree"
    res = cli("calibrate", "anchors", d, "--pred", "a", "--best", best, "--mask", "trunk", "--out", tmp_path / "a2.json")
    assert res.exit_code == 0 and json.loads((tmp_path / "a2.json").read_text())["mask"] == "trunk"
    _one_line_error(cli("calibrate", "anchors", d, "--pred", "b", "--best", best, "--out", tmp_path / "a3.json"),
                    "--best", "made from prediction set 'a', not 'b'")
    res = cli("calibrate", "anchors", d, "--pred", "b", "--best", best, "--force", "--out", tmp_path / "a3.json")
    assert res.exit_code == 0 and "warning" in res.stderr
    s = json.loads((tmp_path / "a3.json").read_text())["strategies"]["base"]
    assert {"val_rmse_per_image", "val_rmse_pooled", "val_invalid_pixels", "val_invalid_fraction"} <= set(s)


def test_eval_of_two_sets_on_the_frames_they_share(tmp_path, cli):
    d = make_dataset(tmp_path / "d", (("t0", "train", "box"), ("t1", "val", "box"), ("t2", "val", "box")), n=6)
    _write(d, "a", value=lambda f: f["depth"] + 0.1)
    shared = lambda e, f: e["tree_id"] == "t1" or f["frame_id"].endswith(".l")  # noqa: E731
    _write(d, "b", value=lambda f: f["depth"] + 0.3, keep=shared)
    _write(d, "a_shared", value=lambda f: f["depth"] + 0.1, keep=shared)
    res = cli("predictions", "eval", d, "--pred", "a", "--against", "b", "--mask", "tree", "--no-plots")
    assert res.exit_code == 0, res.stderr
    path = d / "predictions" / "a" / "eval_val_tree_vs_b.json"
    doc = json.loads(path.read_text())
    assert doc["shared"]["frames_compared"] == 9 and doc["shared"]["frames_only_in_a"] == 3
    assert doc["shared"]["frames_only_in_b"] == 0 and "compared on the 9 frames both sets have" in res.output
    assert doc["frames"] == 9 and doc["against"]["frames"] == 9 and doc["against"]["pred"] == "b"
    assert doc["pooled"]["rmse"] == pytest.approx(0.1, rel=1e-5) and doc["against"]["pooled"]["rmse"] == pytest.approx(0.3, rel=1e-5)
    # The same numbers as a set that holds only those frames.
    assert cli("predictions", "eval", d, "--pred", "a_shared", "--mask", "tree", "--no-plots", "--out", tmp_path / "s.json").exit_code == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert doc["pooled"] == s["pooled"] and doc["per_image"] == s["per_image"] and doc["pixels"] == s["pixels"]
    # One set: unchanged (all its frames, no comparison keys).
    assert cli("predictions", "eval", d, "--pred", "a", "--mask", "tree", "--no-plots").exit_code == 0
    one = json.loads((d / "predictions" / "a" / "eval_val_tree.json").read_text())
    assert one["frames"] == 12 and "shared" not in one and "against" not in one
    _one_line_error(cli("predictions", "eval", d, "--pred", "a", "--against", "a", "--no-plots"), "--against")
