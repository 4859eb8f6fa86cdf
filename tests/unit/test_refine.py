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
