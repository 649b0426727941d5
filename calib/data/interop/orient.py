"""Orientation conventions of imported tables, to magnetization axes and sensor rotations.

A table gives an orientation per row in one of these conventions (``columns`` in this order):

========== ======= ==============================================================
convention columns meaning
========== ======= ==============================================================
axis       3       the magnetization axis itself (unit vector towards north)
rotvec     3       rotation vector (axis × angle, ``angle_unit`` rad or deg)
quat_wxyz  4       unit quaternion, scalar first (Hamilton, active)
quat_xyzw  4       unit quaternion, scalar last (scipy's and many trackers' order)
matrix     9       rotation matrix, row-major R11 R12 R13 R21 ... (``column``: MATLAB R(:))
========== ======= ==============================================================

Rotations are active and map the body's axes to the table's frame: the body's magnetic axis
(``magnetic_axis``, e.g. ``+z`` or ``-x``) becomes ``R @ a``. The conversions are those of
:mod:`pirnet.pose`; nothing here re-derives a rotation (:func:`mean_rotation` averages a
sensor's repeated surveys). Problems raise
:class:`OrientationError` with the row index, for the caller to word.
"""

from __future__ import annotations

import numpy as np

from pirnet import pose as P

CONVENTIONS = {"axis": 3, "rotvec": 3, "quat_wxyz": 4, "quat_xyzw": 4, "matrix": 9}
ROTATIONS = ("rotvec", "quat_wxyz", "quat_xyzw", "matrix")  # conventions that give a full rotation
AXIS_NAMES = {"x": 0, "y": 1, "z": 2}
EXACT_TOL = 1e-6  # an axis this close to unit norm is kept as given (the format's tolerance)


class OrientationError(ValueError):
    """Row ``row`` (index into the rows given) has an unusable orientation: ``what``."""

    def __init__(self, row: int, what: str) -> None:
        super().__init__(what)
        self.row, self.what = row, what


def signed_axis(text: str) -> np.ndarray | None:
    """``"+z"``, ``"-x"``, ``"y"`` → the unit vector; None for anything else."""
    s = text.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in AXIS_NAMES:
        return None
    v = np.zeros(3)
    v[AXIS_NAMES[s]] = sign
    return v


def axes_matrix(names: list[str]) -> tuple[np.ndarray | None, str]:
    """Sensor axes given as array-frame directions, e.g. ``["x", "-y", "-z"]`` (the sensor's
    x, y, z axes point along array +x, -y, -z): the rotation (sensor axes → array frame),
    or None and why (not three signed axes, repeated axis, left-handed)."""
    if len(names) != 3 or not all(isinstance(n, str) for n in names):
        return None, f"expected three signed axis names such as [\"x\", \"-y\", \"-z\"], got {names!r}"
    cols = [signed_axis(n) for n in names]
    if any(c is None for c in cols):
        return None, f"{names!r}: each entry must be x, y or z with an optional sign"
    R = np.stack(cols, axis=1)
    if abs(abs(np.linalg.det(R)) - 1.0) > 1e-12:
        return None, f"{names!r} repeats an axis"
    if np.linalg.det(R) < 0:
        return None, f"{names!r} is a left-handed frame (det −1); flip the sign of one axis"
    return R, ""


def _norm_check(v: np.ndarray, tol: float, what: str) -> None:
    n = np.linalg.norm(v, axis=1)
    bad = np.flatnonzero(~np.isfinite(n) | (np.abs(n - 1.0) > tol))
    if bad.size:
        i = int(bad[0])
        raise OrientationError(i, f"{what} has norm {n[i]:.9g}, not 1 within {tol:g} "
                                  f"({bad.size} such rows)")


def rotations(convention: str, raw: np.ndarray, *, tol: float, angle_unit: str = "rad",
              matrix_order: str = "row") -> np.ndarray:
    """(M, k) raw orientation columns → (M, 3, 3) rotation matrices (body → table frame)."""
    raw = np.asarray(raw, dtype=np.float64)
    if not np.isfinite(raw).all():
        i = int(np.flatnonzero(~np.isfinite(raw).all(axis=1))[0])
        raise OrientationError(i, "missing or non-finite orientation value")
    if convention in ("quat_wxyz", "quat_xyzw"):
        q = raw if convention == "quat_wxyz" else raw[:, [3, 0, 1, 2]]
        _norm_check(q, tol, "quaternion")
        return P.quat_to_matrix(q)
    if convention == "rotvec":
        rv = raw if angle_unit == "rad" else np.deg2rad(raw)
        return P.rotvec_to_matrix(rv)
    if convention == "matrix":
        R = raw.reshape(-1, 3, 3)
        if matrix_order == "column":
            R = np.swapaxes(R, 1, 2)
        err = np.abs(np.einsum("mji,mjk->mik", R, R) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
        bad = np.flatnonzero(err > tol)
        if bad.size:
            i = int(bad[0])
            raise OrientationError(i, f"rotation matrix is not orthonormal (|RᵀR − I| = "
                                      f"{err[i]:.3g} > {tol:g}; {bad.size} such rows)")
        bad = np.flatnonzero(det < 0)
        if bad.size:
            raise OrientationError(int(bad[0]), f"rotation matrix has det {det[bad[0]]:.6g}: a "
                                               f"reflection, not a rotation ({bad.size} such rows)")
        return R
    raise ValueError(f"{convention!r} gives no rotation")


def mean_rotation(R: np.ndarray) -> np.ndarray:
    """The chordal mean of rotations (M, 3, 3): their element-wise mean projected back onto
    SO(3), i.e. the rotation nearest it in the Frobenius norm (SVD, the sign of the last
    singular direction chosen so the determinant is +1)."""
    U, _, Vt = np.linalg.svd(np.mean(R, axis=0))
    d = 1.0 if np.linalg.det(U @ Vt) >= 0 else -1.0
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def magnet_axes(convention: str, raw: np.ndarray, magnetic_axis: np.ndarray | None, *,
                tol: float, angle_unit: str = "rad", matrix_order: str = "row") -> np.ndarray:
    """(M, k) raw orientation columns → (M, 3) unit magnetization axes.

    ``axis``: the vectors as given when within :data:`EXACT_TOL` of unit norm (so exported
    axes read back bit for bit), normalised when within ``tol``, refused beyond. Rotations:
    ``R @ magnetic_axis``, normalised.
    """
    raw = np.asarray(raw, dtype=np.float64)
    if convention == "axis":
        if not np.isfinite(raw).all():
            i = int(np.flatnonzero(~np.isfinite(raw).all(axis=1))[0])
            raise OrientationError(i, "missing or non-finite axis value")
        _norm_check(raw, tol, "axis vector")
        n = np.linalg.norm(raw, axis=1, keepdims=True)
        return np.where(np.abs(n - 1.0) <= EXACT_TOL, raw, raw / n)
    R = rotations(convention, raw, tol=tol, angle_unit=angle_unit, matrix_order=matrix_order)
    u = R @ magnetic_axis
    return u / np.linalg.norm(u, axis=1, keepdims=True)
