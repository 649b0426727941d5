"""Rigid transforms: the one class for every frame change (robot, tracker, array).

``p_to = R @ p_from + t``. ``A @ B`` is "first B, then A". The name of a variable says which
frames it connects, e.g. ``base_to_array`` (``p_array = base_to_array.apply(p_base)``) or
``tracker_to_array``. Conversions follow :mod:`pirnet.pose`: quaternions scalar-first,
UR pose vectors ``[x, y, z, rx, ry, rz]`` with a rotation vector.

:func:`fit_rigid` is the one point-pair registration (Kabsch): the robot's ``base_to_array``
from touched fiducials, the tracker's ``tracker_to_array`` from probed points.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .pose import matrix_to_quat, matrix_to_rotvec, quat_to_matrix, rotation_angle, rotvec_to_matrix


class Transform:
    """Rigid transform ``p -> R @ p + t`` (rotation ``R`` 3x3, translation ``t`` in metres).
    Immutable."""

    __slots__ = ("R", "t")

    def __init__(self, R: Any = None, t: Any = None):
        R = np.eye(3) if R is None else np.array(R, dtype=float).reshape(3, 3)
        t = np.zeros(3) if t is None else np.array(t, dtype=float).reshape(3)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    def __setattr__(self, name, value):
        raise AttributeError("Transform is immutable")

    # constructors ---------------------------------------------------------------------
    @classmethod
    def identity(cls) -> Transform:
        return cls()

    @classmethod
    def from_matrix(cls, M: Any) -> Transform:
        """From a 4x4 homogeneous matrix (the last row is not checked here)."""
        M = np.asarray(M, dtype=float).reshape(4, 4)
        return cls(M[:3, :3], M[:3, 3])

    @classmethod
    def from_pose6(cls, pose: Any) -> Transform:
        """From a UR pose vector ``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad)."""
        p = np.asarray(pose, dtype=float).reshape(6)
        return cls(rotvec_to_matrix(p[3:]), p[:3])

    @classmethod
    def from_rotvec(cls, rotvec: Any, t: Any = None) -> Transform:
        return cls(rotvec_to_matrix(np.asarray(rotvec, dtype=float).reshape(3)), t)

    # conversions ----------------------------------------------------------------------
    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix (a fresh array)."""
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    def to_pose6(self) -> np.ndarray:
        """UR pose vector ``[x, y, z, rx, ry, rz]``; rotation angle in ``[0, pi]``."""
        return np.concatenate([self.t, matrix_to_rotvec(self.R)])

    @property
    def rotvec(self) -> np.ndarray:
        return matrix_to_rotvec(self.R)

    # algebra --------------------------------------------------------------------------
    def compose(self, other: Transform) -> Transform:
        """``self @ other``: apply ``other`` first, then ``self``."""
        return Transform(self.R @ other.R, self.R @ other.t + self.t)

    __matmul__ = compose

    def inverse(self) -> Transform:
        return Transform(self.R.T, -(self.R.T @ self.t))

    def apply(self, points: Any) -> np.ndarray:
        """Map points ``(..., 3)``: ``R p + t``."""
        return np.asarray(points, dtype=float) @ self.R.T + self.t

    def apply_vector(self, vectors: Any) -> np.ndarray:
        """Map free vectors ``(..., 3)`` (directions): ``R v``."""
        return np.asarray(vectors, dtype=float) @ self.R.T

    def __repr__(self) -> str:
        p = self.to_pose6()
        return "Transform(t=[{:.6g}, {:.6g}, {:.6g}] m, rotvec=[{:.6g}, {:.6g}, {:.6g}] rad)".format(*p)

    @classmethod
    def from_quat(cls, quat_wxyz: Any, t: Any = None) -> Transform:
        """From a scalar-first unit quaternion and a translation."""
        return cls(quat_to_matrix(np.asarray(quat_wxyz, dtype=float)), t)

    @property
    def quat_wxyz(self) -> np.ndarray:
        """The rotation as a scalar-first unit quaternion, ``w >= 0``."""
        return matrix_to_quat(self.R)


#: :func:`fit_rigid` refuses a point set whose second singular value (after centring) is at
#: most this fraction of the first: the points stray from their best-fit line by less than a
#: millionth of their extent (collinear for any measurement), and the rotation about that
#: line is not determined.
COLLINEAR_TOL = 1e-6


class RigidFit(NamedTuple):
    """Result of :func:`fit_rigid`; unpacks as ``transform, rms_m, residuals_m``."""

    transform: Transform  # maps points_from onto points_to
    rms_m: float  # RMS of |R p + t - q| over the point pairs
    residuals_m: np.ndarray  # (K,) per-pair distance |R p_k + t - q_k|


def fit_rigid(points_from: Any, points_to: Any) -> RigidFit:
    """Least-squares rigid transform taking ``points_from`` (K, 3) onto ``points_to`` (K, 3).

    Kabsch (Umeyama without scale): the proper rotation ``R`` and translation ``t``
    minimising ``sum_k |R p_k + t - q_k|^2``; a reflection solution is corrected through the
    sign of the determinant. Needs ``K >= 3`` finite pairs, neither set collinear (see
    :data:`COLLINEAR_TOL`); otherwise ``ValueError``. With isotropic noise sigma per axis the
    expected RMS residual is ``sigma * sqrt(3 (K - 2) / K)``; one large entry of
    ``residuals_m`` points at a pair that was measured wrongly.
    """
    P = np.asarray(points_from, dtype=np.float64)
    Q = np.asarray(points_to, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise ValueError(f"fit_rigid: expected two (K, 3) arrays, got {P.shape} and {Q.shape}")
    if P.shape[0] < 3:
        raise ValueError(f"fit_rigid: need at least 3 point pairs, got {P.shape[0]}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))):
        raise ValueError("fit_rigid: points must be finite")
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    P0, Q0 = P - cp, Q - cq
    for name, X in (("points_from", P0), ("points_to", Q0)):
        sv = np.linalg.svd(X, compute_uv=False)
        if not sv[1] > COLLINEAR_TOL * sv[0]:
            raise ValueError(f"fit_rigid: {name} are collinear (singular values {sv[0]:.3g}, "
                             f"{sv[1]:.3g}; need a ratio above {COLLINEAR_TOL:g}); the rotation "
                             "is not determined: use points that span a plane")
    U, _, Vt = np.linalg.svd(P0.T @ Q0)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = Transform(R, cq - R @ cp)
    res = np.linalg.norm(T.apply(P) - Q, axis=1)
    return RigidFit(T, float(np.sqrt(np.mean(res**2))), res)


def transform_error(fit: Transform, truth: Transform,
                    points: np.ndarray | None = None) -> tuple[float, float]:
    """``(translation error m, rotation error rad)`` of ``fit`` (``a_to_b``) against ``truth``
    (or of a new registration against the old one: how far it moved).

    The rigid discrepancy in the target frame ``b``: ``D = fit @ truth.inverse()`` (identity
    when they agree). The translation error is the largest ``|D p - p|`` over ``points``
    (``(K, 3)`` b-frame points, default the origin of ``b``): how far the fit moves a point
    that truly sits at ``p``; the rotation error is the angle of ``R_D``.
    """
    D = fit @ truth.inverse()
    P = np.zeros((1, 3)) if points is None else np.asarray(points, dtype=float).reshape(-1, 3)
    return float(np.max(np.linalg.norm(D.apply(P) - P, axis=1))), float(rotation_angle(D.R))
