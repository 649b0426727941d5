"""Tests for pirnet.rigid: the Transform algebra and the one Kabsch fit (fit_rigid)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pirnet.rigid import COLLINEAR_TOL, Transform, fit_rigid


def _random_transform(rng) -> Transform:
    return Transform(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))


# --------------------------------------------------------------------------------------
# Transform
# --------------------------------------------------------------------------------------


def test_transform_algebra_and_ur_pose_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        A, B = _random_transform(rng), _random_transform(rng)
        p = rng.normal(size=(7, 3))
        np.testing.assert_allclose((A @ B).apply(p), A.apply(B.apply(p)), atol=1e-12)
        np.testing.assert_allclose((A @ A.inverse()).matrix, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(A.inverse().apply(A.apply(p)), p, atol=1e-12)
        np.testing.assert_allclose(A.apply_vector(p), p @ A.R.T, atol=1e-12)  # no translation
        np.testing.assert_allclose(Transform.from_matrix(A.matrix).matrix, A.matrix, atol=0)
        pose = A.to_pose6()
        assert np.linalg.norm(pose[3:]) <= math.pi + 1e-12
        np.testing.assert_allclose(Transform.from_pose6(pose).matrix, A.matrix, atol=1e-12)
        np.testing.assert_allclose(Transform.from_quat(A.quat_wxyz, A.t).matrix, A.matrix, atol=1e-12)
    # UR convention: [x, y, z, rx, ry, rz], rotation vector = axis * angle
    T = Transform.from_pose6([0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(T.apply([1.0, 0.0, 0.0]), [0.1, 1.2, 0.3], atol=1e-15)
    with pytest.raises(AttributeError):
        T.t = np.zeros(3)


# --------------------------------------------------------------------------------------
# fit_rigid (Kabsch)
# --------------------------------------------------------------------------------------


def test_fit_rigid_recovers_a_random_transform_with_the_expected_rms():
    rng = np.random.default_rng(1)
    true = _random_transform(rng)
    K, sigma = 200, 1e-4
    P = rng.uniform(-0.1, 0.1, (K, 3))
    Q = true.apply(P) + rng.normal(scale=sigma, size=(K, 3))
    fit = fit_rigid(P, Q)
    R, t = fit.transform.R, fit.transform.t
    assert np.linalg.norm(Rotation.from_matrix(R.T @ true.R).as_rotvec()) < 5e-3
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(t, true.t, atol=1e-3)
    expected_rms = sigma * math.sqrt(3 * (K - 2) / K)  # 6 DoF absorbed by the fit
    assert fit.rms_m == pytest.approx(expected_rms, rel=0.1)
    np.testing.assert_allclose(fit.residuals_m, np.linalg.norm(fit.transform.apply(P) - Q, axis=1), rtol=1e-12)
    assert fit.rms_m == pytest.approx(float(np.sqrt(np.mean(fit.residuals_m**2))), rel=1e-12)
    # exact data (three points suffice): the exact transform, residuals at rounding
    for k in (3, 4):
        exact = fit_rigid(P[:k], true.apply(P[:k]))
        np.testing.assert_allclose(exact.transform.matrix, true.matrix, atol=1e-10)
        assert exact.rms_m < 1e-12
    # it unpacks as (transform, rms, residuals)
    T, rms, res = fit
    assert T is fit.transform and rms == fit.rms_m and res.shape == (K,)


def test_fit_rigid_points_at_the_one_bad_pair():
    rng = np.random.default_rng(5)
    true = _random_transform(rng)
    P = rng.uniform(-0.1, 0.1, (8, 3))
    Q = true.apply(P)
    Q[3] += [0.0, 0.004, 0.0]  # one fiducial touched 4 mm off
    fit = fit_rigid(P, Q)
    assert int(np.argmax(fit.residuals_m)) == 3
    assert fit.residuals_m[3] > 2 * np.delete(fit.residuals_m, 3).max()


def test_fit_rigid_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    P = rng.uniform(-0.1, 0.1, (10, 3))
    fit = fit_rigid(P, P * np.array([1, 1, -1]))
    assert np.linalg.det(fit.transform.R) == pytest.approx(1.0)
    assert fit.rms_m > 1e-3  # a mirror image cannot be fitted by a rotation


def test_fit_rigid_refuses_degenerate_point_sets():
    rng = np.random.default_rng(3)
    P = rng.uniform(-0.1, 0.1, (10, 3))
    direction = np.array([1.0, 2.0, 3.0]) / math.sqrt(14)
    line = np.outer(np.linspace(0, 0.2, 5), direction) + [0.1, -0.2, 0.3]
    with pytest.raises(ValueError, match="points_from are collinear"):
        fit_rigid(line, P[:5])
    with pytest.raises(ValueError, match="points_to are collinear"):
        fit_rigid(P[:5], line)
    with pytest.raises(ValueError, match="collinear"):
        fit_rigid(np.ones((4, 3)), P[:4])  # all points coincide
    # off the line by a tenth of the tolerance: refused; by ten times it: accepted
    normal = np.cross(direction, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    bump = np.array([0.0, 0.0, 1.0, 0.0, 0.0])[:, None] * normal
    extent = float(np.linalg.svd(line - line.mean(0), compute_uv=False)[0])
    for factor, ok in ((0.1, False), (10.0, True)):
        pts = line + factor * COLLINEAR_TOL * extent * 2.0 * bump
        if ok:
            fit_rigid(pts, pts)
        else:
            with pytest.raises(ValueError, match="collinear"):
                fit_rigid(pts, pts)
    with pytest.raises(ValueError, match="at least 3"):
        fit_rigid(P[:2], P[:2])
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        fit_rigid(P, P[:9])
    bad = P.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fit_rigid(bad, P)
