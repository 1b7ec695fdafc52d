"""Null space of the tip Jacobian and q_D of (16), checked from Python against numpy: an SVD null space as
an independent oracle for Z, numpy's own algebra for N and dynamic consistency, and numpy Newton steps for
the feasible neighbours of q_D."""

import numpy as np
import pytest

from nscbf import _native


def null_space(model, q):
    return model.null_space(q) if hasattr(model, "null_space") else _native.null_space(model, q)


def solve_q_desired(model, pose, q_init):
    if hasattr(model, "solve_q_desired"):
        return model.solve_q_desired(pose, q_init)
    return _native.solve_q_desired(model, pose, q_init)


def random_q(model, rng, shrink=0.05):
    lo, hi = model.q_min, model.q_max
    m = shrink * (hi - lo)
    return rng.uniform(lo + m, hi - m)


def pose_error(target, pose):
    """[p_D - p; rotation vector of R_D R^T] (world frame), from the rotation matrices."""
    r = target[:3, :3] @ pose[:3, :3].T
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    rot = w * (0.5 if angle < 1e-8 else angle / (2 * np.sin(angle)))
    return np.concatenate([target[:3, 3] - pose[:3, 3], rot])


def test_z_and_n_against_numpy_on_random_states(model):
    rng = np.random.default_rng(11)
    worst = dict(jz=0.0, nz=0.0, svd=0.0, dyn=0.0, n=0.0)
    for _ in range(500):
        q = random_q(model, rng)
        z, n = null_space(model, q)
        assert z.shape == (7,) and n.shape == (7,)
        j = model.jacobian(q)
        m = model.mass_matrix(q)
        assert abs(np.linalg.norm(z) - 1) < 1e-12
        v_svd = np.linalg.svd(j)[2][-1]  # independent oracle: the right singular vector of sigma = 0
        worst["svd"] = max(worst["svd"], abs(abs(z @ v_svd) - 1))
        worst["jz"] = max(worst["jz"], np.linalg.norm(j @ z))
        worst["nz"] = max(worst["nz"], abs(n @ z - 1))
        n_np = (z @ m) / (z @ m @ z)
        worst["n"] = max(worst["n"], np.linalg.norm(n - n_np) / np.linalg.norm(n_np))
        # Dynamic consistency: a null-space torque N^T f gives no task acceleration, J M^-1 N^T = 0.
        worst["dyn"] = max(worst["dyn"], np.linalg.norm(j @ np.linalg.solve(m, n)) / np.linalg.norm(n))
    assert worst["svd"] < 1e-10, worst
    assert worst["jz"] < 1e-12, worst
    assert worst["nz"] < 1e-12, worst
    assert worst["n"] < 1e-12, worst
    assert worst["dyn"] < 1e-10, worst


def test_z_sign_is_that_of_the_signed_minors(model):
    rng = np.random.default_rng(12)
    for _ in range(100):
        q = random_q(model, rng)
        z, _ = null_space(model, q)
        j = model.jacobian(q)
        c = np.array([(-1) ** k * np.linalg.det(np.delete(j, k, axis=1)) for k in range(7)])
        np.testing.assert_allclose(z, c / np.linalg.norm(c), atol=1e-10)


def test_z_is_smooth_along_a_trajectory(model):
    """The minors' Z has no sign flips between 1 kHz samples of a smooth joint path."""
    rng = np.random.default_rng(13)
    mid = model.q_mid
    amp = 0.3 * (model.q_max - model.q_min) * rng.uniform(0.3, 1.0, 7)
    freq = rng.uniform(0.05, 0.3, 7)
    phase = rng.uniform(0, 2 * np.pi, 7)
    prev = None
    for t in np.arange(0.0, 3.0, 1e-3):
        z, _ = null_space(model, mid + amp * np.sin(2 * np.pi * freq * t + phase))
        if prev is not None:
            assert z @ prev > 0.99, t
        prev = z


def test_q_desired_is_the_constrained_minimiser(model):
    rng = np.random.default_rng(14)
    q_mid = model.q_mid
    for _ in range(40):
        q_true = q_mid + rng.uniform(-0.6, 0.6, 7)
        target = model.pose(q_true)
        q_d = solve_q_desired(model, target, q_true)
        # Feasible: the pose residual (our own numpy error of the 4x4 poses).
        assert np.linalg.norm(pose_error(target, model.pose(q_d))) <= 1e-9
        # Stationary: q_D - q_mid has no component in J's null space (SVD oracle).
        v = np.linalg.svd(model.jacobian(q_d))[2][-1]
        assert abs(v @ (q_d - q_mid)) <= 1e-9
        # Minimal: feasible neighbours along the self-motion manifold (numpy Newton projections) are farther.
        best = np.linalg.norm(q_d - q_mid)
        for delta in (-0.03, 0.03):
            q = q_d + delta * v
            for _ in range(30):
                q = q + np.linalg.pinv(model.jacobian(q)) @ pose_error(target, model.pose(q))
            assert np.linalg.norm(pose_error(target, model.pose(q))) < 1e-12
            assert np.linalg.norm(q - q_mid) > best


def test_q_desired_bad_arguments(model):
    q = model.q_mid
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.5]
    with pytest.raises(ValueError, match="^pose"):
        solve_q_desired(model, far, q)
    sheared = model.pose(q)
    sheared[0, 1] += 0.1
    with pytest.raises(ValueError, match="^pose"):
        solve_q_desired(model, sheared, q)
    with pytest.raises(ValueError, match="^q_init"):
        solve_q_desired(model, model.pose(q), np.full(7, np.nan))
    with pytest.raises(ValueError, match="^q"):
        null_space(model, np.zeros(6))
