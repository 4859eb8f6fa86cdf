"""Self-supervised depth from sequences: view synthesis, losses, networks, sequences, a short training run
on rendered tiny-tree sequences (predicted and ground-truth poses), predict → eval, the CLI."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from orchardgen.camera import look_at  # noqa: E402
from orchardgen.selfsup import data, losses, poses, warp  # noqa: E402
from orchardgen.selfsup.config import SelfsupConfig  # noqa: E402
from orchardgen.selfsup.models import CMOGA, DepthNet, PoseNet, disp_to_depth  # noqa: E402
from tests.helpers import ROOT  # noqa: E402

W, H = 64, 48
K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])


def _t(a):
    return torch.tensor(np.asarray(a), dtype=torch.float32)  # (a copy: depth views are read-only)


# ---------------------------------------------------------------------- view synthesis


def test_identity_warp_reproduces_the_target():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, H, W, generator=g)
    depth = torch.rand(2, 1, H, W, generator=g) * 5 + 0.5
    Ks = _t(K)[None].repeat(2, 1, 1)
    out, valid = warp.synthesize(img, depth, Ks, torch.eye(4)[None].repeat(2, 1, 1))
    assert valid.all()
    assert (out - img).abs().max() < 1e-5


def _plane_view(c2w, K=K, size=(W, H)):
    """A textured wall (the plane y = 0, texture in x and z) seen by an OpenCV camera: RGB and planar depth."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # camera frame, z = 1
    d = c2w[:3, :3] @ rays
    c = c2w[:3, 3:4]
    t = -c[1] / d[1]  # ray parameter = planar depth, since rays have z = 1
    p = c + t * d
    x, z = p[0], p[2]
    rgb = np.stack([0.5 + 0.25 * np.sin(2 * np.pi * x / 0.37) * np.cos(2 * np.pi * z / 0.29),
                    0.5 + 0.2 * np.sin(2 * np.pi * (x + z) / 0.31 + 1.0),
                    0.5 + 0.2 * np.cos(2 * np.pi * (x - 0.5 * z) / 0.43)])
    return rgb.reshape(3, h, w), t.reshape(h, w)


def test_textured_plane_true_depth_and_pose_reconstruct_a_wrong_depth_does_not():
    a = look_at(np.array([0.0, -2.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    b = look_at(np.array([0.12, -1.9, 1.06]), np.array([0.05, 0.0, 0.95]))
    rgb_a, depth_a = _plane_view(a)
    rgb_b, _ = _plane_view(b)
    T = np.linalg.inv(b) @ a  # target camera (a) → source camera (b)

    def error(depth):
        out, valid = warp.synthesize(_t(rgb_b)[None], _t(depth)[None, None], _t(K)[None], _t(T)[None])
        e = losses.photometric(out, _t(rgb_a)[None])[0, 0]
        m = valid[0, 0].clone()
        m[:3], m[-3:], m[:, :3], m[:, -3:] = False, False, False, False  # away from the borders
        assert m.float().mean() > 0.5
        return float(e[m].mean())

    true = error(depth_a)
    assert true < 0.01
    assert error(depth_a * 1.25) > 5 * true and error(depth_a * 0.8) > 5 * true


def test_a_flipped_sample_warps_like_the_original():
    a = look_at(np.array([0.0, -2.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    b = look_at(np.array([0.15, -1.95, 1.0]), np.array([0.1, 0.0, 1.0]))
    rgb_a, depth_a = _plane_view(a)
    rgb_b, _ = _plane_view(b)
    K2 = K.copy()
    K2[0, 2] = 30.0  # off-centre, so the flip has to move cx
    rgb_a, depth_a = _plane_view(a, K2)
    rgb_b, _ = _plane_view(b, K2)
    s = {"target": rgb_a.astype(np.float32), "sources": rgb_b[None].astype(np.float32), "K": K2,
         "T_gt": (np.linalg.inv(b) @ a)[None], "gt": depth_a.astype(np.float32), "labels": np.zeros((H, W), np.uint8)}
    f = data.flipped(s)
    out, _ = warp.synthesize(_t(s["sources"]), _t(s["gt"])[None, None], _t(s["K"])[None], _t(s["T_gt"]))
    out_f, _ = warp.synthesize(_t(f["sources"]), _t(f["gt"])[None, None], _t(f["K"])[None], _t(f["T_gt"]))
    assert torch.allclose(out_f, out.flip(-1), atol=1e-4)


def test_axis_angle_and_pose_matrix():
    v = torch.tensor([[0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])
    R = warp.axis_angle_to_matrix(v)
    assert torch.allclose(R[0], torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6)
    assert torch.equal(R[1], torch.eye(3))
    T = warp.pose_matrix(v, torch.tensor([[1.0, 2, 3], [0, 0, 0]]))
    assert torch.equal(T[1], torch.eye(4)) and torch.allclose(T[0, :3, 3], torch.tensor([1.0, 2, 3]))


# ---------------------------------------------------------------------- losses and networks


def test_ssim_of_an_image_with_itself_is_one_and_smoothness_of_a_constant_is_zero():
    x = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(losses.ssim(x, x), torch.ones_like(x), atol=1e-6)
    assert float(losses.photometric(x, x).abs().max()) < 1e-6
    assert float(losses.ssim(x, 1 - x).mean()) < 0.5
    assert float(losses.smoothness(torch.full((2, 1, H, W), 0.3), x)) == 0.0
    assert float(losses.smoothness(torch.rand(2, 1, H, W), x)) > 0


def test_automask_keeps_what_a_warp_explains_and_drops_what_identity_explains():
    g = torch.Generator().manual_seed(2)
    target = torch.rand(1, 3, H, W, generator=g)
    source = torch.rand(1, 3, H, W, generator=g)
    good = target.clone()
    err, mask = losses.reprojection([good], [source], target)
    assert mask.all() and float(err.max()) < 1e-6
    err, mask = losses.reprojection([source.roll(3, -1)], [target.clone()], target)  # a static source
    assert not mask.any()


def test_zero_initialised_pose_network_returns_the_identity():
    net = PoseNet(8)
    g = torch.Generator().manual_seed(3)
    T = net(torch.rand(2, 3, H, W, generator=g), torch.rand(2, 3, H, W, generator=g))
    assert torch.equal(T, torch.eye(4).expand(2, 4, 4))
    T.sum().backward()  # yet it learns: the last layer has gradients
    assert net.out.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("cmoga", [True, False])
def test_depth_network_scales_and_range(cmoga):
    net = DepthNet(base=6, cmoga=cmoga)
    out = net(torch.rand(2, 3, H, W))
    assert [o.shape for o in out] == [(2, 1, H, W), (2, 1, H // 2, W // 2), (2, 1, H // 4, W // 4)]
    assert all(float(o.detach().min()) > 0 and float(o.detach().max()) < 1 for o in out)
    d = disp_to_depth(out[0], 0.1, 20.0)
    assert float(d.detach().min()) >= 0.1 and float(d.detach().max()) <= 20.0
    assert any(isinstance(m, CMOGA) for m in net.modules()) is cmoga
    out[0].mean().backward()


# ---------------------------------------------------------------------- sequences and poses


def test_sequences_by_view_in_shot_order_or_by_shared_group():
    rows = [{"frame_id": f"s{s}.{v}", "shot": s, "view": v, "group_id": f"g{s}"} for s in (2, 0, 1) for v in "lr"]
    seqs = data.sequences(rows)
    assert [[rows[i]["frame_id"] for i in q] for q in seqs] == [["s0.l", "s1.l", "s2.l"], ["s0.r", "s1.r", "s2.r"]]
    rows = [{"frame_id": f"{g}.{s}", "shot": s, "view": "c", "group_id": g} for g, shots in (("a", (0, 1, 2)),
                                                                                            ("b", (3, 4))) for s in shots]
    assert [[rows[i]["frame_id"] for i in q] for q in data.sequences(rows)] == [["a.0", "a.1", "a.2"], ["b.3", "b.4"]]
    assert data.sample_pairs([5, 6, 7], (-1, 1)) == [(5, (6, 6)), (6, (5, 7)), (7, (6, 6))]
    assert data.sample_pairs([5], (-1, 1)) == []


def test_pose_errors():
    rng = np.random.default_rng(0)
    steps = [warp.pose_matrix(torch.tensor(rng.normal(size=(1, 3)) * 0.1), torch.tensor(rng.normal(size=(1, 3))))[0]
             .numpy() for _ in range(4)]
    e = poses.sequence_errors(steps, steps)
    assert e["ate_m"] < 1e-9 and e["rpe_trans_unscaled_m"] < 1e-12 and e["rpe_rot_deg"] < 1e-5
    half = [np.block([[T[:3, :3], T[:3, 3:] * 0.5], [T[3:]]]) for T in steps]
    e = poses.sequence_errors(half, steps)
    assert e["ate_m"] < 1e-9 and e["rpe_trans_m"] < 1e-9 and abs(e["scale"] - 2) < 1e-9
    assert e["rpe_trans_unscaled_m"] > 0.1 and e["ate_unscaled_m"] > 0.05


# ---------------------------------------------------------------------- rendered sequences


def test_configuration_file_and_one_line_errors(tmp_path):
    from orchardgen.errors import InputError
    from orchardgen.selfsup import config

    assert config.load(ROOT / "configs" / "selfsup_default.toml") == SelfsupConfig()
    for text, fragment in [("bogus = 1", "bogus: unknown key"), ("width = 100", "width: width and height must be"),
                           ("poses = \"x\"", "poses: must be one of predicted, gt"), ("offsets = [0, 1]", "offsets:"),
                           ("lr = nan", "lr:"), ("init_depth = 50.0", "init_depth:")]:
        p = tmp_path / "c.toml"
        p.write_text(f'schema = "orchardgen.selfsup/1"\n{text}\n')
        with pytest.raises(InputError) as exc:
            config.load(p)
        assert str(exc.value).startswith(f"{p}: {fragment}"), str(exc.value)


