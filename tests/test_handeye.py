"""Tests for pirnet.handeye: the robot-world/hand-eye fit (a tracked body on the TCP, the tracker
fixed in the base) and transform_error."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pirnet.handeye import (
    MIN_POSES,
    MIN_ROTATION_SPREAD_RAD,
    fit_hand_eye,
    hand_eye_closed_form,
    rotation_spread,
)
from pirnet.pose import rotvec_to_matrix
from pirnet.rigid import Transform, transform_error

DOWN = rotvec_to_matrix([math.pi, 0.0, 0.0])  # tool z pointing down
WORKSPACE = np.array([0.45, 0.0, 0.2])  # TCP 0.3-0.6 m from the base


def _truth(rng) -> tuple[Transform, Transform]:
    """(body_to_tcp, tracker_to_base): the body ~0.1 m out on the tool, the tracker ~1 m from
    the workspace, both orientations random."""
    X = Transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.05, 0.05, 3) + [0, 0, 0.1])
    a = rng.uniform(0, 2 * math.pi)
    Y = Transform(Rotation.random(random_state=rng).as_matrix(),
                  WORKSPACE + np.array([math.cos(a), math.sin(a), 0.5]) / math.sqrt(1.25))
    return X, Y


def _bench_poses(rng, n=15, tilt_deg=35.0, spin_deg=30.0) -> list[Transform]:
    """TCP poses: tool down, tilted up to ``tilt_deg`` in random directions, spun about the
    tool axis up to ``spin_deg``, positions within +-0.1 m of the workspace centre."""
    out = []
    for _ in range(n):
        phi = rng.uniform(0, 2 * math.pi)
        ang = math.radians(tilt_deg) * math.sqrt(rng.uniform())
        tilt = rotvec_to_matrix(ang * np.array([math.cos(phi), math.sin(phi), 0.0]))
        spin = rotvec_to_matrix([0.0, 0.0, math.radians(rng.uniform(-spin_deg, spin_deg))])
        out.append(Transform(DOWN @ tilt @ spin, WORKSPACE + rng.uniform(-0.1, 0.1, 3)))
    return out


def _observe(A, X, Y, rng=None, robot_m=0.0, tracker_m=0.0, tracker_rad=0.0):
    """(tcp_to_base, body_to_tracker) as measured: B_i = Y^-1 A_i X, plus noise."""
    Am, Bm = [], []
    for Ai in A:
        B = Y.inverse() @ Ai @ X
        if rng is None:
            Am.append(Ai)
            Bm.append(B)
            continue
        Am.append(Transform(Ai.R, Ai.t + rng.normal(0, robot_m, 3)))
        Bm.append(Transform(rotvec_to_matrix(rng.normal(0, tracker_rad, 3)) @ B.R,
                            B.t + rng.normal(0, tracker_m, 3)))
    return Am, Bm


# --------------------------------------------------------------------------------------
# exact data
# --------------------------------------------------------------------------------------


def test_exact_data_recovers_both_transforms():
    for seed in range(3):
        rng = np.random.default_rng(seed)
        X, Y = _truth(rng)
        for n in (MIN_POSES, 12):
            A, B = _observe(_bench_poses(rng, n), X, Y)
            fit = fit_hand_eye(A, B)
            for got, want in ((fit.body_to_tcp, X), (fit.tracker_to_base, Y)):
                e_m, e_rad = transform_error(got, want)
                assert e_m < 1e-9 and e_rad < 1e-9, (seed, n, e_m, e_rad)
            assert fit.rms_m < 1e-12 and fit.rms_rad < 1e-12
            assert fit.residuals_m.shape == fit.residuals_rad.shape == (n,)
            assert "calibrateRobotWorldHandEye" in fit.method
            # the loop closes with the fitted transforms, as named
            for Ai, Bi in zip(A, B):
                np.testing.assert_allclose((Ai @ fit.body_to_tcp).matrix,
                                           (fit.tracker_to_base @ Bi).matrix, atol=1e-10)


def test_closed_form_agrees_with_opencv_hand_eye():
    """cv2.calibrateHandEye (AX = XB on relative motions; eye-in-hand: gripper = TCP, cam = body,
    target = tracker) gives the same body_to_tcp as the robot-world form on exact data."""
    rng = np.random.default_rng(7)
    X, Y = _truth(rng)
    A, B = _observe(_bench_poses(rng, 10), X, Y)
    X0, Y0 = hand_eye_closed_form(A, B)
    t2c = [b.inverse() for b in B]  # tracker_to_body = target2cam
    R_c2g, t_c2g = cv2.calibrateHandEye([a.R for a in A], [a.t.reshape(3, 1) for a in A],
                                        [T.R for T in t2c], [T.t.reshape(3, 1) for T in t2c],
                                        method=cv2.CALIB_HAND_EYE_TSAI)
    X_he = Transform(R_c2g, t_c2g)  # cam2gripper = body_to_tcp
    for got in (X0, X_he):
        e_m, e_rad = transform_error(got, X)
        assert e_m < 1e-8 and e_rad < 1e-8
    e_m, e_rad = transform_error(Y0, Y)
    assert e_m < 1e-8 and e_rad < 1e-8


# --------------------------------------------------------------------------------------
# bench noise
# --------------------------------------------------------------------------------------

ROBOT_M, TRACKER_M, TRACKER_RAD = 3e-5, 1e-5, 1e-4  # per axis


def test_bench_noise_meets_the_registration_target_and_beats_the_closed_form():
    """N = 15 poses tilted up to 35 deg, robot 3e-5 m, tracker 1e-5 m / 1e-4 rad per axis.

    Errors measured where they matter: body_to_tcp at the TCP and body origins, tracker_to_base
    at the workspace (the body positions). Over 100 seeds (see the report) the refined fit's
    worst was 0.08 mm / 0.012 deg, RMS 0.04 mm / 0.006 deg; the closed form's RMS 0.06 mm /
    0.007 deg. Bound: the issue's target 0.1 mm / 0.05 deg."""
    n = 15
    sq_ref, sq_cf = np.zeros(4), np.zeros(4)
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        X, Y = _truth(rng)
        A = _bench_poses(rng, n)
        Am, Bm = _observe(A, X, Y, rng, ROBOT_M, TRACKER_M, TRACKER_RAD)
        fit = fit_hand_eye(Am, Bm)
        X0, Y0 = hand_eye_closed_form(Am, Bm)
        at_tcp = np.array([[0.0, 0.0, 0.0], X.t])
        at_ws = np.array([(a @ X).t for a in A])
        e = np.array([*transform_error(fit.body_to_tcp, X, at_tcp),
                      *transform_error(fit.tracker_to_base, Y, at_ws)])
        e0 = np.array([*transform_error(X0, X, at_tcp), *transform_error(Y0, Y, at_ws)])
        assert e[0] < 1e-4 and e[2] < 1e-4, (seed, e)
        assert e[1] < math.radians(0.05) and e[3] < math.radians(0.05), (seed, e)
        sq_ref += e**2
        sq_cf += e0**2
        # residuals of the order of the noise: loop position noise sqrt(3e-5^2 + 1e-5^2) per
        # axis, rotation 1e-4 per axis; 12 unknowns over 6N residuals
        dof = math.sqrt(3 * (n - 2) / n)
        assert 0.6 < fit.rms_m / (math.hypot(ROBOT_M, TRACKER_M) * dof) < 1.4, fit.rms_m
        assert 0.6 < fit.rms_rad / (TRACKER_RAD * dof) < 1.4, fit.rms_rad
    # the joint least squares is not worse than OpenCV's closed form on any error (RMS over the
    # seeds), and clearly better on positions: measured 0.58 and 0.63 of the closed form's here,
    # 0.70 and 0.74 over 100 seeds
    rms_ref, rms_cf = np.sqrt(sq_ref / 6), np.sqrt(sq_cf / 6)
    assert np.all(rms_ref < rms_cf), (rms_ref, rms_cf)
    assert rms_ref[0] < 0.85 * rms_cf[0] and rms_ref[2] < 0.85 * rms_cf[2], (rms_ref, rms_cf)


def test_a_corrupted_pose_stands_out_in_the_residuals():
    rng = np.random.default_rng(3)
    X, Y = _truth(rng)
    Am, Bm = _observe(_bench_poses(rng, 15), X, Y, rng, ROBOT_M, TRACKER_M, TRACKER_RAD)
    clean = fit_hand_eye(Am, Bm)
    bad = 6
    Am[bad] = Transform(Am[bad].R, Am[bad].t + np.array([0.003, -0.004, 0.0]))  # 5 mm off
    fit = fit_hand_eye(Am, Bm)
    assert int(np.argmax(fit.residuals_m)) == bad
    others = np.delete(fit.residuals_m, bad)
    assert fit.residuals_m[bad] > 2e-3 and fit.residuals_m[bad] > 5 * others.max()
    assert fit.rms_m > 10 * clean.rms_m


# --------------------------------------------------------------------------------------
# refusals
# --------------------------------------------------------------------------------------


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


def test_refuses_too_few_mismatched_and_non_finite_poses():
    rng = np.random.default_rng(1)
    X, Y = _truth(rng)
    A, B = _observe(_bench_poses(rng, 6), X, Y)
    with pytest.raises(ValueError, match="at least 3 poses, got 2") as ei:
        fit_hand_eye(A[:2], B[:2])
    _one_line(ei)
    with pytest.raises(ValueError, match="6 robot poses but 5 tracker poses"):
        fit_hand_eye(A, B[:5])
    B_nan = list(B)
    B_nan[4] = Transform(B[4].R, [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"body_to_tracker has non-finite values at poses \[4\]") as ei:
        fit_hand_eye(A, B_nan)
    assert "drop those poses" in _one_line(ei)
    A_bad = list(A)
    A_bad[2] = Transform(2.0 * A[2].R, A[2].t)  # not a rotation
    with pytest.raises(ValueError, match=r"tcp_to_base has rotations that are not proper .* \[2\]"):
        fit_hand_eye(A_bad, B)
    with pytest.raises(ValueError, match="sigma_m must be a positive number"):
        fit_hand_eye(A, B, sigma_m=0.0)


def test_refuses_motion_sets_that_rotate_about_one_axis_or_not_at_all():
    rng = np.random.default_rng(2)
    X, Y = _truth(rng)
    pos = [WORKSPACE + rng.uniform(-0.1, 0.1, 3) for _ in range(10)]
    angles = np.linspace(-0.6, 0.6, 10)
    cases = {
        "spin about the tool axis": [Transform(DOWN @ rotvec_to_matrix([0, 0, a]), p)
                                     for a, p in zip(angles, pos)],
        "one base axis (one joint)": [Transform(rotvec_to_matrix([a, 0, 0]) @ DOWN, p)
                                      for a, p in zip(angles, pos)],
        "pure translations": [Transform(DOWN, p) for p in pos],
    }
    for name, A in cases.items():
        Am, Bm = _observe(A, X, Y, rng, ROBOT_M, TRACKER_M, TRACKER_RAD)
        assert rotation_spread(np.array([b.R for b in Bm])) < 1e-3, name  # noise only
        with pytest.raises(ValueError, match="do not span two axes") as ei:
            fit_hand_eye(Am, Bm)
        assert "tilt the tool about at least two different axes" in _one_line(ei)
    # the bench's motion sets are far from the threshold
    assert rotation_spread(np.array([a.R for a in _bench_poses(rng, 15)])) > 4 * MIN_ROTATION_SPREAD_RAD


def test_the_spread_threshold_decides():
    """Big tilts about one axis plus small ones about a second: refused just below the
    threshold, fitted just above it."""
    rng = np.random.default_rng(4)
    X, Y = _truth(rng)
    pos = [WORKSPACE + rng.uniform(-0.1, 0.1, 3) for _ in range(12)]
    big = np.linspace(-0.6, 0.6, 12)
    small = np.tile([1.0, -1.0, 0.5, -0.5], 3)

    def poses(amp):
        return [Transform(DOWN @ rotvec_to_matrix([b, amp * s, 0.0]), p) for b, s, p in zip(big, small, pos)]

    s_ref = rotation_spread(np.array([a.R for a in poses(0.01)]))
    below, above = (poses(0.01 * f * MIN_ROTATION_SPREAD_RAD / s_ref) for f in (0.9, 1.1))
    assert rotation_spread(np.array([a.R for a in below])) < MIN_ROTATION_SPREAD_RAD
    assert rotation_spread(np.array([a.R for a in above])) > MIN_ROTATION_SPREAD_RAD
    with pytest.raises(ValueError, match="do not span two axes"):
        fit_hand_eye(*_observe(below, X, Y))
    fit = fit_hand_eye(*_observe(above, X, Y))
    assert transform_error(fit.body_to_tcp, X)[0] < 1e-9


# --------------------------------------------------------------------------------------
# conventions
# --------------------------------------------------------------------------------------


def test_frames_are_the_named_ones():
    """A bench laid out by hand: the body 0.12 m out along the tool axis and turned 90 deg about
    it; the tracker 1.5 m in front of the base (+x) and 0.8 m up, looking back at the robot
    (its z axis along base -x). A swapped or inverted result cannot give these numbers."""
    body_to_tcp = Transform(rotvec_to_matrix([0, 0, math.pi / 2]), [0.0, 0.0, 0.12])
    # tracker axes in base: x_trk = base -y, y_trk = base +z, z_trk = base -x (looking back)
    R_trk = np.column_stack([[0, -1, 0], [0, 0, 1], [-1, 0, 0]]).astype(float)
    tracker_to_base = Transform(R_trk, [1.5, 0.0, 0.8])
    rng = np.random.default_rng(5)
    A = _bench_poses(rng, 12)
    # what the tracker sees, built from geometry: the body's origin in base, then in the tracker
    B = []
    for a in A:
        body_origin_base = a.apply(body_to_tcp.t)
        body_z_base = a.apply_vector(body_to_tcp.apply_vector([0, 0, 1]))
        B.append(tracker_to_base.inverse() @ a @ body_to_tcp)
        np.testing.assert_allclose(B[-1].t, R_trk.T @ (body_origin_base - [1.5, 0.0, 0.8]), atol=1e-12)
        np.testing.assert_allclose(B[-1].apply_vector([0, 0, 1]), R_trk.T @ body_z_base, atol=1e-12)
    fit = fit_hand_eye(A, B)
    np.testing.assert_allclose(fit.body_to_tcp.t, [0.0, 0.0, 0.12], atol=1e-9)
    # body x = tool y, tracker origin in base, tracker z = base -x
    np.testing.assert_allclose(fit.body_to_tcp.apply_vector([1, 0, 0]), [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(fit.tracker_to_base.t, [1.5, 0.0, 0.8], atol=1e-9)
    np.testing.assert_allclose(fit.tracker_to_base.apply_vector([0, 0, 1]), [-1, 0, 0], atol=1e-9)


def test_transform_error_is_the_discrepancy_in_the_target_frame():
    rng = np.random.default_rng(6)
    truth = Transform(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    assert transform_error(truth, truth) == pytest.approx((0.0, 0.0), abs=1e-12)
    theta = 0.01
    # rotate by theta about the target z axis through the target origin, then shift 1 mm
    fit = Transform(rotvec_to_matrix([0, 0, theta]), [0.0, 0.0, 0.0]) @ truth
    e_m, e_rad = transform_error(fit, truth)
    assert e_m == pytest.approx(0.0, abs=1e-12) and e_rad == pytest.approx(theta, rel=1e-9)
    pts = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 3.0]])
    e_m, _ = transform_error(fit, truth, pts)
    assert e_m == pytest.approx(2 * 0.5 * math.sin(theta / 2), rel=1e-9)  # the point 0.5 m off the axis
    shifted = Transform(np.eye(3), [1e-3, 0.0, 0.0]) @ fit
    e_m, e_rad = transform_error(shifted, truth)
    assert e_m == pytest.approx(1e-3, rel=1e-9) and e_rad == pytest.approx(theta, rel=1e-9)
