"""Multi-view refiners and the view-group loader."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from orchardgen.refine.models import DinoRGBDRefiner, StereoUNet, tiny_dino  # noqa: E402


def _inputs(B, V, H=56, W=84, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, V, 3, H, W, generator=g), torch.rand(B, V, 1, H, W, generator=g) * 3 + 1


@pytest.mark.parametrize("pairs", [1, 2, 3, 4])
@pytest.mark.parametrize("kind", ["cnn", "dino"])
def test_shapes_and_gradients(pairs, kind):
    V = 2 * pairs
    H, W = (56, 84) if kind == "cnn" else (56, 112)
    m = StereoUNet(V, base=8, levels=2) if kind == "cnn" else DinoRGBDRefiner(tiny_dino(), V, base=8, levels=2)
    rgb, d = _inputs(2, V, H, W)
    out = m(rgb, d)
    assert out.shape == (2, V, H, W) and torch.all(out > 0)
    out.mean().backward()
    trainable = [p for p in m.parameters() if p.requires_grad]
    assert trainable and all(p.grad is not None for p in trainable)
    if kind == "dino":
        assert all(p.grad is None for p in m.dino.parameters())  # frozen encoder


@pytest.mark.parametrize("kind", ["cnn", "dino"])
@pytest.mark.parametrize("inputs", ["rgbd", "rgb", "depth"])
def test_fusion_off_decodes_views_independently(kind, inputs):
    V = 4
    H, W = 56, 112

    def make(fusion):
        torch.manual_seed(1)
        if kind == "cnn":
            return StereoUNet(V, inputs=inputs, base=8, levels=2, fusion=fusion).eval()
        return DinoRGBDRefiner(tiny_dino(), V, inputs=inputs, base=8, levels=2, fusion=fusion).eval()

    rgb, d = _inputs(1, V, H, W)
    rgb2, d2 = rgb.clone(), d.clone()
    rgb2[:, 3] = torch.randn_like(rgb2[:, 3])
    d2[:, 3] = d2[:, 3] * 1.7
    for fusion, independent in ((False, True), (True, False)):
        m = make(fusion)
        with torch.no_grad():
            a, b = m(rgb, d), m(rgb2, d2)
        same = torch.allclose(a[:, :3], b[:, :3], atol=1e-6)
        assert same is independent, (kind, inputs, fusion)
        assert not torch.allclose(a[:, 3], b[:, 3])


def test_bounded_residual():
    m = StereoUNet(2, base=8, levels=2, residual=0.25)
    rgb, d = _inputs(1, 2)
    with torch.no_grad():
        out = m(rgb, d)
    assert torch.all((out - d[:, :, 0]).abs() <= 0.25 + 1e-6)


@pytest.mark.blender
def test_group_loader_never_mixes_trees_or_splits(ref):
    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer
    from orchardgen.refine.data import view_groups

    ds = dataset.open(ref)
    import shutil

    shutil.rmtree(ref / "predictions" / "refine_in", ignore_errors=True)
    w = Writer(ref, "refine_in", "metric", {"test": True})
    for e in ds.shards:
        w.write_task(e["task_id"], ((f["frame_id"], f["depth"] * 1.1 + 0.05) for f in ds.frames(
            split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"], material=e["material"])))
    w.finish([], [])
    seen = 0
    for split in ("train", "val"):
        for g in view_groups(ref, split, "refine_in", pairs=1, size=(84, 56)):
            seen += 1
            assert g["rgb"].shape == (2, 3, 56, 84) and g["gt"].shape == (2, 56, 84)
            trees = {fid.split(".")[0] for fid in g["frame_ids"]}
            assert trees == {g["tree_id"]} and g["split"] == split
            assert set(ds.splits[split]) >= trees
            # GT resized by nearest neighbour: every value exists in the full-resolution ground truth.
            full = ds.get(g["frame_ids"][0])["depth"]
            assert set(np.unique(g["gt"][0]).tolist()) <= set(np.unique(full).tolist())
            # The input depth is the prediction set's, resized bilinearly (not the ground truth).
            import cv2

            want = cv2.resize((full * 1.1 + 0.05).astype(np.float32), (84, 56), interpolation=cv2.INTER_LINEAR)
            assert np.allclose(g["depth_in"][0, 0], want, atol=1e-5)
            # The target's stereo partner comes second; baseline along camera-right.
            base = g["cam2world"][1, :3, 3] - g["cam2world"][0, :3, 3]
            assert np.linalg.norm(base) == pytest.approx(0.24, abs=1e-6)
    assert seen == 6  # 3 trees x one stereo pair x 2 targets
    shutil.rmtree(ref / "predictions" / "refine_in")


def _input_set(ref, name="refine_in2"):
    import shutil

    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer

    ds = dataset.open(ref)
    shutil.rmtree(ref / "predictions" / name, ignore_errors=True)
    w = Writer(ref, name, "metric", {"test": True})
    rng = np.random.default_rng(0)
    for e in ds.shards:
        w.write_task(e["task_id"], ((f["frame_id"], np.where(f["depth"] > 0, f["depth"] * 1.3, 5.0)
                                     + rng.normal(0, 0.05, f["depth"].shape)) for f in ds.frames(
            split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"], material=e["material"])))
    w.finish([], [])
    return name


@pytest.mark.blender
def test_refine_learns_then_predict_and_eval(ref, tmp_path):
    import json

    from tests.helpers import run_process

    name = _input_set(ref)
    run = tmp_path / "run"
    res = run_process("refine", "train", "--data", ref, "--pred", name, "--out", run, "--epochs", "8", "--size", "80x56",
                      "--lr", "3e-3")
    assert res.returncode == 0, res.stderr
    hist = json.loads((run / "summary.json").read_text())["history"]
    assert hist[-1]["train_loss"] < 0.8 * hist[0]["train_loss"], hist
    res = run_process("refine", "predict", "--run", run, "--data", ref, "--name", "refined", "--split", "val")
    assert res.returncode == 0, res.stderr
    res = run_process("eval", ref, "--pred", "refined", "--mask", "tree", "--no-plots", "--out", tmp_path / "e.json")
    assert res.returncode == 0, res.stderr
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["frames"] == 2 and e["frames_missing_prediction"] == 2  # the mono front frames have no group
    import shutil

    shutil.rmtree(ref / "predictions" / name)
    shutil.rmtree(ref / "predictions" / "refined")


@pytest.mark.blender
def test_sweep_writes_the_ablation_table(ref, tmp_path):
    from tests.helpers import run_process

    name = _input_set(ref, "refine_in3")
    res = run_process("refine", "sweep", "--data", ref, "--pred", name, "--out", tmp_path / "sw", "--fusion", "on,off",
                      "--inputs", "rgbd,depth", "--seeds", "0,1", "--epochs", "1", "--size", "80x56")
    assert res.returncode == 0, res.stderr
    table = (tmp_path / "sw" / "table.md").read_text()
    assert table.count("\n") == 2 + 4 and "± " in table
    rows = (tmp_path / "sw" / "sweep.csv").read_text().splitlines()
    assert len(rows) == 5
    assert "per view" in table and "pooled" in table and "working size" in table
    assert {"val_rmse_per_view_mean", "val_rmse_pooled_mean", "score_at"} <= set(rows[0].split(","))
    # A rerun over the finished sweep is refused; --resume keeps the runs (nothing left to train).
    args = ("refine", "sweep", "--data", ref, "--pred", name, "--out", tmp_path / "sw", "--fusion", "on,off",
            "--inputs", "rgbd,depth", "--seeds", "0,1", "--epochs", "1", "--size", "80x56")
    res = run_process(*args)
    assert res.returncode == 2 and "already holds a refinement run" in res.stderr, res.stderr
    res = run_process(*args, "--resume")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "sw" / "table.md").read_text() == table
    res = run_process("refine", "train", "--data", ref, "--pred", name, "--out", tmp_path / "x", "--pairs", "2")
    assert res.returncode == 2 and "no stereo groups of 2 pair(s)" in res.stderr
    import shutil

    for p in (ref / "predictions").glob(f"{name}*"):
        shutil.rmtree(p)


@pytest.mark.blender
def test_refine_resume_and_calibrated_input(ref, tmp_path):
    import json

    from safetensors.torch import load_file

    from orchardgen.refine.data import view_groups
    from orchardgen.refine.train import RefineConfig, train

    name = _input_set(ref, "refine_in4")
    cfg = RefineConfig(pred=name, width=80, height=56, epochs=2)
    train(ref, cfg, tmp_path / "a", max_steps=3)
    train(ref, cfg, tmp_path / "b", max_steps=1)
    train(ref, cfg, tmp_path / "b", max_steps=2, resume=True)
    a = load_file(str(tmp_path / "a" / "latest" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "latest" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    calib = tmp_path / "c.json"
    calib.write_text(json.dumps({"space": "depth", "global": {"alpha": 0.5, "beta": 0.0}, "kind": "metric"}))
    g0 = next(view_groups(ref, "train", name, 1, (80, 56)))
    g1 = next(view_groups(ref, "train", name, 1, (80, 56), {"alpha": 0.5, "beta": 0.0, "space": "depth"}))
    assert np.allclose(g1["depth_in"], 0.5 * g0["depth_in"], atol=1e-5)
    import shutil

    shutil.rmtree(ref / "predictions" / name)


def test_refiners_refuse_fisheye_and_range_frames():
    from orchardgen.errors import InputError
    from orchardgen.refine.data import shard_plan

    class PS:
        def frame_ids(self, task_id):
            return ["a.l", "a.r"]

    class DS:
        def __init__(self, kind, model):
            self.kind, self.model = kind, model

        def rows(self, entry, columns):
            return [{"frame_id": f"a.{v}", "view": v, "group_id": "g", "cam2world": np.eye(4),
                     "depth_kind": self.kind, "camera_model": self.model} for v in ("l", "r")]

    assert shard_plan(DS("planar", "pinhole"), PS(), {"task_id": "t"}, 1)  # a pinhole stereo pair: one group per view
    for kind, model in (("range", "fisheye_equidistant"), ("range", "pinhole"), ("planar", "fisheye_equisolid")):
        with pytest.raises(InputError, match="refiners, self-supervised depth. take planar pinhole frames"):
            shard_plan(DS(kind, model), PS(), {"task_id": "t"}, 1)
