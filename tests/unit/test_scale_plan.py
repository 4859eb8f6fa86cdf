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

from tests.helpers.recipes import EXPECTED, _hashes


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
