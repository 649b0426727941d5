"""Robot-world / hand-eye registration: a tracked body on the TCP, the tracker fixed in the base.

The robot carries a rigid body that the optical tracker follows through ``N`` poses. At pose
``i`` the robot reports ``tcp_to_base[i]`` (RTDE) and the tracker ``body_to_tracker[i]``.
The two unknowns are the body's pose on the TCP, ``body_to_tcp`` (``X``), and the tracker's
pose in the robot base, ``tracker_to_base`` (``Y``); each pose gives the loop ``A_i X = Y B_i``::

    tcp_to_base[i] @ body_to_tcp == tracker_to_base @ body_to_tracker[i]     (both: body -> base)

Frames follow :mod:`pirnet.rigid`: ``a_to_b`` maps a-coordinates to b-coordinates,
``A @ B`` applies ``B`` first.

:func:`fit_hand_eye` starts from OpenCV's closed form (:func:`hand_eye_closed_form`,
``cv2.calibrateRobotWorldHandEye``, Shah's Kronecker method: rotations first, then
translations) and refines all 12 unknowns jointly by weighted least squares on the per-pose
rigid discrepancy (``scipy.optimize.least_squares``): the closed form is not a least-squares
estimate under noise. Motion sets whose relative rotations do not span two axes are refused
(:data:`MIN_ROTATION_SPREAD_RAD`).

A fit is scored against a known transform with :func:`pirnet.rigid.transform_error`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
from scipy.optimize import least_squares

from .pose import matrix_to_rotvec, rotation_angle, rotvec_to_matrix
from .rigid import Transform

__all__ = [
    "MIN_POSES",
    "MIN_ROTATION_SPREAD_RAD",
    "HandEyeFit",
    "fit_hand_eye",
    "hand_eye_closed_form",
    "rotation_spread",
]

#: At least this many poses: two relative motions with non-parallel rotation axes are the
#: minimum that determines ``X`` and ``Y``, and a third pose is what makes the residuals
#: mean something.
MIN_POSES = 3

#: :func:`fit_hand_eye` refuses a motion set whose :func:`rotation_spread` (the RMS over pose
#: pairs of the relative rotation about its second principal axis) is below this, 0.05 rad
#: (about 3 deg). With one rotation axis only (or pure translations) the spread is zero up to
#: the noise (~1e-4 rad for a tracker's averaged orientation): the rotation of ``X`` about
#: that axis and the translations along it are then not determined. The value sits 500x
#: above that noise and well below the bench's motions (15 tilts of up to 30-40 deg in varied
#: directions: 0.25-0.45 rad). With the bench's noise (3e-5 m robot, 1e-5 m / 1e-4 rad
#: tracker, 15 poses) the translation error grows as ~0.02 mm rad / spread: ~0.3 mm at this
#: threshold (still a registration, not a guess), 0.1 mm from ~0.2 rad on.
MIN_ROTATION_SPREAD_RAD = 0.05

#: Orthonormality tolerance on the input rotations (``|R^T R - I|`` max entry, ``det R``).
_ROTATION_TOL = 1e-6

#: Default weights of the refinement when the closed-form residuals cannot give them (exact
#: data): a tracker body's averaged position and orientation error.
DEFAULT_SIGMA_M = 1e-4
DEFAULT_SIGMA_RAD = 1e-3
#: Closed-form residuals below these are "exact data": the defaults above are used instead.
_EXACT_M = 1e-12
_EXACT_RAD = 1e-12

_METHOD = "opencv calibrateRobotWorldHandEye (SHAH) + least squares"


class HandEyeFit(NamedTuple):
    """Result of :func:`fit_hand_eye`.

    Residual of pose ``i``: the rigid discrepancy (body frame -> body frame)
    ``D_i = (tracker_to_base @ body_to_tracker[i]).inverse() @ (tcp_to_base[i] @ body_to_tcp)``,
    identity for consistent data. ``residuals_m[i] = |t(D_i)|`` is how far the robot's
    chain puts the body origin from where the tracker's chain puts it (metres, expressed in
    the body frame); ``residuals_rad[i]`` is the angle of ``R(D_i)``. With position noise
    ``sigma`` per axis on the loop, ``rms_m`` is about ``sigma * sqrt(3 (N - 2) / N)`` (12
    unknowns over 6 residuals a pose); one large entry points at a pose measured wrongly.
    """

    body_to_tcp: Transform  # p_tcp = body_to_tcp.apply(p_body): the body's pose on the TCP
    tracker_to_base: Transform  # p_base = tracker_to_base.apply(p_tracker)
    rms_m: float  # RMS of residuals_m
    rms_rad: float  # RMS of residuals_rad
    residuals_m: np.ndarray  # (N,) |t(D_i)|, m
    residuals_rad: np.ndarray  # (N,) angle(R(D_i)), rad
    method: str


# --------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------


def _stack(transforms: Sequence[Transform], name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        R = np.array([T.R for T in transforms], dtype=float).reshape(-1, 3, 3)
        t = np.array([T.t for T in transforms], dtype=float).reshape(-1, 3)
    except AttributeError:
        raise ValueError(f"fit_hand_eye: {name} must be a sequence of pirnet.rigid.Transform") from None
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
        bad = np.flatnonzero(~finite).tolist()
        raise ValueError(f"fit_hand_eye: {name} has non-finite values at poses {bad}: "
                         "drop those poses (lost tracking or a failed read) and fit again")
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((ortho > _ROTATION_TOL) | (np.linalg.det(R) < 0))
    if bad.size:
        raise ValueError(f"fit_hand_eye: {name} has rotations that are not proper rotation "
                         f"matrices at poses {bad.tolist()}: pass orthonormal rotations (det +1)")
    return R, t


def rotation_spread(rotations: np.ndarray) -> float:
    """How well a set of orientations ``(N, 3, 3)`` spans two rotation axes (rad).

    The relative rotations of all pose pairs ``i < j``, ``R_i^T R_j`` (in the frame of pose
    ``i``), as rotation vectors stacked into a ``(K, 3)`` matrix; the result is its second
    singular value over ``sqrt(K)``: the RMS, over the pairs, of the relative rotation about
    the second principal axis. Zero when every pair rotates about one common axis (fixed in
    the moving frame, e.g. spinning the tool, or in the fixed frame, e.g. one joint) and for
    pure translations; a bench motion set tilting 30-40 deg in varied directions gives a few
    tenths of a radian.
    """
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    i, j = np.triu_indices(R.shape[0], k=1)
    if i.size == 0:
        return 0.0
    rv = matrix_to_rotvec(np.einsum("nki,nkj->nij", R[i], R[j]))
    sv = np.linalg.svd(rv, compute_uv=False)
    return float(sv[1] / np.sqrt(i.size))


def _check(tcp_to_base, body_to_tracker):
    if len(tcp_to_base) != len(body_to_tracker):
        raise ValueError(f"fit_hand_eye: {len(tcp_to_base)} robot poses but {len(body_to_tracker)} "
                         "tracker poses: pass one pair per pose, in the same order")
    if len(tcp_to_base) < MIN_POSES:
        raise ValueError(f"fit_hand_eye: need at least {MIN_POSES} poses, got {len(tcp_to_base)}: "
                         "record more poses (10-20, tilted in varied directions)")
    RA, tA = _stack(tcp_to_base, "tcp_to_base")
    RB, tB = _stack(body_to_tracker, "body_to_tracker")
    spread = min(rotation_spread(RA), rotation_spread(RB))
    if not spread >= MIN_ROTATION_SPREAD_RAD:
        raise ValueError(f"fit_hand_eye: the poses' relative rotations do not span two axes (spread "
                         f"{spread:.3g} rad, need {MIN_ROTATION_SPREAD_RAD:g}): tilt the tool about "
                         "at least two different axes between poses (not only spin it or translate it)")
    return RA, tA, RB, tB


# --------------------------------------------------------------------------------------
# closed form (OpenCV) and residuals
# --------------------------------------------------------------------------------------


def hand_eye_closed_form(tcp_to_base: Sequence[Transform], body_to_tracker: Sequence[Transform],
                         method: int = cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH) -> tuple[Transform, Transform]:
    """OpenCV's closed-form robot-world/hand-eye solution: ``(body_to_tcp, tracker_to_base)``.

    ``cv2.calibrateRobotWorldHandEye`` solves ``cTw wTb = cTg gTb`` (its ``a2b`` names map
    a-coordinates to b-coordinates, as ours do). Our frames map onto its as world = tracker,
    cam = body, gripper = TCP, base = base: its inputs are ``world2cam = body_to_tracker[i]
    .inverse()`` and ``base2gripper = tcp_to_base[i].inverse()``; its outputs ``base2world``
    and ``gripper2cam`` are ``tracker_to_base.inverse()`` and ``body_to_tcp.inverse()``.
    (Inverting its loop gives ours: ``tracker_to_base @ body_to_tracker[i] == tcp_to_base[i]
    @ body_to_tcp``.) Inputs are checked as by :func:`fit_hand_eye`.
    """
    _check(tcp_to_base, body_to_tracker)
    return _closed_form(tcp_to_base, body_to_tracker, method)


def _closed_form(tcp_to_base, body_to_tracker, method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH):
    w2c = [T.inverse() for T in body_to_tracker]
    b2g = [T.inverse() for T in tcp_to_base]
    R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        [T.R for T in w2c], [T.t.reshape(3, 1) for T in w2c],
        [T.R for T in b2g], [T.t.reshape(3, 1) for T in b2g], method=method)
    out = [np.asarray(a, dtype=float) for a in (R_b2w, t_b2w, R_g2c, t_g2c)]
    if not all(np.all(np.isfinite(a)) for a in out):
        raise ValueError("fit_hand_eye: OpenCV's closed form returned non-finite values: "
                         "check that the robot and tracker poses belong to the same moments")
    return Transform(out[2], out[3]).inverse(), Transform(out[0], out[1]).inverse()


def _discrepancy(RX, tX, RY, tY, RA, tA, RB, tB):
    """``D_i = (Y B_i)^-1 (A_i X)`` for all poses: ``(R_D (N,3,3), t_D (N,3))``."""
    R_yb = RY @ RB
    t_yb = tB @ RY.T + tY
    R_ax = RA @ RX
    t_ax = np.einsum("nij,j->ni", RA, tX) + tA
    R_d = np.einsum("nki,nkj->nij", R_yb, R_ax)
    t_d = np.einsum("nki,nk->ni", R_yb, t_ax - t_yb)
    return R_d, t_d


# --------------------------------------------------------------------------------------
# the fit
# --------------------------------------------------------------------------------------


def fit_hand_eye(tcp_to_base: Sequence[Transform], body_to_tracker: Sequence[Transform], *,
                 sigma_m: float | None = None, sigma_rad: float | None = None) -> HandEyeFit:
    """The body's pose on the TCP and the tracker's pose in the base from ``N`` paired poses.

    ``tcp_to_base[i]``: the TCP in the robot base at pose ``i``; ``body_to_tracker[i]``: the
    tracked body in the tracker frame at the same moment. Solves
    ``tcp_to_base[i] @ body_to_tcp == tracker_to_base @ body_to_tracker[i]``.

    Start: :func:`hand_eye_closed_form` (OpenCV, Shah). Refinement: the 12 unknowns
    (rotation vectors about the start and translations of ``body_to_tcp`` and
    ``tracker_to_base``) minimise ``sum_i |t(D_i)|^2 / sigma_m^2 + |rotvec(R(D_i))|^2 /
    sigma_rad^2`` (``D_i`` as in :class:`HandEyeFit`). ``sigma_m`` / ``sigma_rad`` (per axis)
    default to the RMS per component of the closed form's residuals, or to
    :data:`DEFAULT_SIGMA_M` / :data:`DEFAULT_SIGMA_RAD` where those are zero (exact data);
    only their ratio changes the result.

    ``ValueError`` (one line) for fewer than :data:`MIN_POSES` poses, different lengths,
    non-finite values or improper rotations, and motion sets whose relative rotations do not
    span two axes (:func:`rotation_spread` below :data:`MIN_ROTATION_SPREAD_RAD`, on either
    side).
    """
    RA, tA, RB, tB = _check(tcp_to_base, body_to_tracker)
    for name, s in (("sigma_m", sigma_m), ("sigma_rad", sigma_rad)):
        if s is not None and not (np.isfinite(s) and s > 0):
            raise ValueError(f"fit_hand_eye: {name} must be a positive number, got {s!r}")
    X0, Y0 = _closed_form(tcp_to_base, body_to_tracker)

    R_d, t_d = _discrepancy(X0.R, X0.t, Y0.R, Y0.t, RA, tA, RB, tB)
    if sigma_m is None:
        s = float(np.sqrt(np.mean(t_d**2)))
        sigma_m = s if s > _EXACT_M else DEFAULT_SIGMA_M
    if sigma_rad is None:
        s = float(np.sqrt(np.mean(matrix_to_rotvec(R_d) ** 2)))
        sigma_rad = s if s > _EXACT_RAD else DEFAULT_SIGMA_RAD

    def unpack(p):
        return (rotvec_to_matrix(p[0:3]) @ X0.R, X0.t + p[3:6],
                rotvec_to_matrix(p[6:9]) @ Y0.R, Y0.t + p[9:12])

    def residual(p):
        R_d, t_d = _discrepancy(*unpack(p), RA, tA, RB, tB)
        return np.concatenate([(t_d / sigma_m).ravel(), (matrix_to_rotvec(R_d) / sigma_rad).ravel()])

    sol = least_squares(residual, np.zeros(12), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    RX, tX, RY, tY = unpack(sol.x)
    R_d, t_d = _discrepancy(RX, tX, RY, tY, RA, tA, RB, tB)
    res_m = np.linalg.norm(t_d, axis=1)
    res_rad = np.asarray(rotation_angle(R_d), dtype=float)
    return HandEyeFit(
        body_to_tcp=Transform(RX, tX),
        tracker_to_base=Transform(RY, tY),
        rms_m=float(np.sqrt(np.mean(res_m**2))),
        rms_rad=float(np.sqrt(np.mean(res_rad**2))),
        residuals_m=res_m,
        residuals_rad=res_rad,
        method=_METHOD,
    )
