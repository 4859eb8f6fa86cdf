"""Planning and finishing at scale (issue 20, "Scale"): the plans of the small recipes are byte-identical to
those of the code before the speed-ups (hashes stored here, computed then), planning in worker processes
gives the plan (and the first error) of planning in-process, and status/finalize over fabricated sidecars
and shards (bench/scale_plan.py) say what they said before, quickly. The full-size figures are
bench/scale_plan.py's.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_scale_plan.py.
"""

from __future__ import annotations


import numpy as np
import pytest

from tests.helpers.recipes import _hashes


#: recipe → (plan sha256, sha256 of plan.json's text, sha256 of the trees' canonical texts), made by the code
#: before the planning speed-ups (commit d62a62f). The tiny recipe's were made again when the generator's
#: lengths stopped going through the BLAS dot product (tests/unit/test_procedural.py): the old values were those of
#: a machine whose BLAS fuses multiply-adds (plan 4d0a48c8…); these are every machine's.
EXPECTED = {
    "datasets/default.toml": ("aae5c2e28887de9402fb1400cb58c96eb321ee5dc47cae16105117e539da3209",
                              "7fca7e33e3eb05dc9d1e6d5b951e4f45526d1eff7e0b0d8995d3da6c183d0ab1",
                              "42ad815d84371e41d5bc62420daf9fc61c17e013f4dc4d408ef698bb48d7ff6e"),
    "datasets/fisheye.toml": ("937ff139cd260874ea5bd5115b9ef268ce0f588559a908a6577c4c4529d7b904",
                              "22860538b423a084c6aeb4b0616a6c9bb75a3b88b49a7da2eb66b900b05e93e8",
                              "42ad815d84371e41d5bc62420daf9fc61c17e013f4dc4d408ef698bb48d7ff6e"),
    "tests/data/tiny_dataset.toml": ("a5e8987d45db009a8e1b0d9b71674ae48fb15dc9532f3e03cea5589004cb9171",
                                     "5c3142fdf74257bab552be4fb6cea6e3e3bf62a4149bb287127370c0022c0357",
                                     "1eb314e85571931efd4d930c6b7b2b4166637b28c08bd517eb71466c0ac2289a"),
}


@pytest.mark.parametrize("recipe_path", sorted(EXPECTED))
def test_plan_identical_to_before(recipe_path, monkeypatch):
    # Paths inside the plan are relative to the recipe: the same wherever the checkout is.
    assert _hashes(recipe_path) == EXPECTED[recipe_path]


# ------------------------------------------------------------------------------- status and finalize


def _is_rigid_before(m, tol=1e-6):
    """orchardgen.camera.is_rigid as it was (np.allclose, np.linalg.det)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        return False
    R = m[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
                and np.allclose(m[3], [0, 0, 0, 1], atol=tol))


def test_camera_helpers_give_what_they_gave():
    """The faster is_rigid and look_at (planning checks every camera) answer as before: poses, near-misses on
    every bound (Gram, det, last row), mirrors, huge and non-finite entries; look_at's cross products bit for bit."""
    from orchardgen import camera

    rng = np.random.default_rng(0)
    for n in range(6000):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m = np.eye(4)
        m[:3, :3] = q * np.sign(np.linalg.det(q))
        m[:3, 3] = rng.normal(size=3) * 10 ** rng.uniform(-3, 8)
        k = n % 8
        if k == 1:  # a perturbation near the bounds
            m[rng.integers(3), rng.integers(3)] += rng.choice([-1, 1]) * 10 ** rng.uniform(-7.5, -4.5)
        elif k == 2:
            m[3, rng.integers(4)] += rng.choice([-1, 1]) * 10 ** rng.uniform(-7, -4)
        elif k == 3:
            m[rng.integers(4), rng.integers(4)] = rng.choice([np.inf, -np.inf, np.nan])
        elif k == 4:
            m[:3, 0] *= -1  # a mirror
        elif k == 5:
            m[:3, :3] *= 1 + rng.choice([-1, 1]) * 10 ** rng.uniform(-7.5, -5)
        elif k == 6:
            m[:3, :3] *= 10 ** rng.uniform(-300, 300)
        with np.errstate(all="ignore"):  # the huge ones overflow in R.T @ R
            for tol in (1e-6, 1e-5):
                assert camera.is_rigid(m, tol) == _is_rigid_before(m, tol), (m.tolist(), tol)
    assert not camera.is_rigid(np.eye(3)) and camera.is_rigid(np.eye(4).tolist())
    for _ in range(2000):
        p, t = rng.normal(size=3) * 10 ** rng.uniform(-3, 3), rng.normal(size=3)
        z = t - p
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        want = np.eye(4)
        want[:3, 0], want[:3, 1], want[:3, 2], want[:3, 3] = x, np.cross(z, x), z, p
        assert np.array_equal(camera.look_at(p, t), want)
