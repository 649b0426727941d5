"""5-DoF pose conventions and rotation helpers, for numpy and (mostly) torch.

Conventions (see ``docs/conventions.md``):

* A **pose** is a 6-vector ``(x, y, z, ux, uy, uz)``: magnet centre in metres in the array
  frame, then the unit magnetisation axis (towards the north pole). Roll about the axis is
  unobservable, so a pose carries no roll.
* **Quaternions** are scalar-first ``(w, x, y, z)``, Hamilton product, active rotations:
  ``quat_to_matrix(q) @ v`` rotates ``v``. ``quat_mul(a, b)`` is the rotation
  "first ``b``, then ``a``" (``R(a b) = R(a) R(b)``). scipy's ``Rotation`` is scalar-*last*
  by default; every call to it here passes ``scalar_first=True`` explicitly.
* The **quaternion of an axis** ``u`` is the shortest-arc rotation taking ``+z`` to ``u``.
* **Angles**: ``theta`` is the polar angle from ``+z`` in ``[0, pi]``, ``phi`` the azimuth
  ``atan2(uy, ux)`` in ``(-pi, pi]``; radians.
* **Rotation vectors** (axis-angle, as the UR robot reports TCP orientation): direction is
  the rotation axis, norm is the angle in radians.
* **Rotation angles** are never taken as ``arccos`` of a dot product or of ``(trace - 1)/2``:
  that loses half the digits near 0 and near pi. :func:`rotation_angle`,
  :func:`quat_angle` and :func:`axis_angle_between` use ``atan2`` forms instead.

All functions work on batches: the last axis holds the 3- or 4-vector (or the last two the
3x3 matrix), leading axes broadcast. Functions documented with "[t]" also accept
``torch.Tensor`` inputs: they dispatch on type, keep dtype and device, and are
differentiable (autograd) away from the singular sets named in each docstring. Non-tensor
inputs go through numpy (integer input is promoted to float64). Mixing a tensor with
array-likes converts the array-likes to the tensor's dtype/device.

This module depends on no other project module. torch is never imported here: a tensor can
only reach us if the caller already imported torch, so we look it up in ``sys.modules``.
The ``nb_*`` functions at the end are compiled (numba) scalar forms of a few of these, for
kernels that work one frame at a time (:mod:`pirnet.lut`'s query).
"""

from __future__ import annotations

import math
import sys

import numpy as np

__all__ = [
    "axis_to_angles",
    "angles_to_axis",
    "axis_to_quat",
    "quat_mul",
    "quat_conj",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_slerp",
    "quat_canonical",
    "quat_angle",
    "quat_between",
    "rotation_angle",
    "tangent_basis",
    "axis_angle_between",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "rotvec_to_quat",
    "quat_to_rotvec",
]


# --------------------------------------------------------------------------------------
# numpy / torch dispatch
# --------------------------------------------------------------------------------------


class _NumpyOps:
    """The handful of array operations used below, numpy spelling."""

    is_torch = False
    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    abs = staticmethod(np.abs)
    atan2 = staticmethod(np.arctan2)
    hypot = staticmethod(np.hypot)
    where = staticmethod(np.where)
    broadcast = staticmethod(np.broadcast_arrays)
    zeros_like = staticmethod(np.zeros_like)

    @staticmethod
    def stack(xs, axis=-1):
        return np.stack(xs, axis=axis)

    @staticmethod
    def cat(xs):
        return np.concatenate(xs, axis=-1)

    @staticmethod
    def sum(x, keepdims=False):
        return np.sum(x, axis=-1, keepdims=keepdims)

    @staticmethod
    def norm(x, keepdims=False):
        return np.linalg.norm(x, axis=-1, keepdims=keepdims)

    @staticmethod
    def cross(a, b):
        return np.cross(a, b, axis=-1)

    @staticmethod
    def argmax(x):
        return np.argmax(x, axis=-1)

    @staticmethod
    def clamp_min(x, m):
        return np.maximum(x, m)

    @staticmethod
    def tiny(x):
        return float(np.finfo(x.dtype).tiny)


class _TorchOps:
    """Same operations, torch spelling (built only once a tensor has been seen)."""

    is_torch = True

    def __init__(self, torch):
        self.t = torch
        self.sqrt = torch.sqrt
        self.sin = torch.sin
        self.cos = torch.cos
        self.abs = torch.abs
        self.atan2 = torch.atan2
        self.hypot = torch.hypot
        self.where = torch.where
        self.broadcast = torch.broadcast_tensors
        self.zeros_like = torch.zeros_like

    def stack(self, xs, axis=-1):
        return self.t.stack(list(xs), dim=axis)

    def cat(self, xs):
        return self.t.cat(list(xs), dim=-1)

    def sum(self, x, keepdims=False):
        return self.t.sum(x, dim=-1, keepdim=keepdims)

    def norm(self, x, keepdims=False):
        return self.t.linalg.vector_norm(x, dim=-1, keepdim=keepdims)

    def cross(self, a, b):
        a, b = self.t.broadcast_tensors(a, b)
        return self.t.linalg.cross(a, b, dim=-1)

    def argmax(self, x):
        return self.t.argmax(x, dim=-1)

    def clamp_min(self, x, m):
        return self.t.clamp(x, min=m)

    def tiny(self, x):
        return float(self.t.finfo(x.dtype).tiny)


_NP = _NumpyOps()
_TORCH_OPS: _TorchOps | None = None


def _prep(*xs):
    """Pick the backend for the inputs and convert them: ``(ops, *arrays)``."""
    global _TORCH_OPS
    torch = sys.modules.get("torch")
    if torch is not None and any(isinstance(x, torch.Tensor) for x in xs):
        if _TORCH_OPS is None:
            _TORCH_OPS = _TorchOps(torch)
        ref = next(x for x in xs if isinstance(x, torch.Tensor))
        dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
        out = []
        for x in xs:
            if isinstance(x, torch.Tensor):
                out.append(x if x.is_floating_point() else x.to(dtype))
            else:
                out.append(torch.as_tensor(np.asarray(x), dtype=dtype, device=ref.device))
        return (_TORCH_OPS, *out)
    out = []
    for x in xs:
        a = np.asarray(x)
        if a.dtype.kind != "f":
            a = a.astype(np.float64)
        out.append(a)
    return (_NP, *out)


def _unit(ops, v):
    """v / |v| along the last axis; a zero vector stays zero (no NaN, no warning)."""
    return v / ops.clamp_min(ops.norm(v, keepdims=True), ops.tiny(v))


# --------------------------------------------------------------------------------------
# spherical angles
# --------------------------------------------------------------------------------------


def axis_to_angles(u):
    """Polar and azimuthal angles of axes ``(..., 3)``: ``(theta, phi)``, radians. [t]

    ``theta = atan2(hypot(ux, uy), uz)`` in ``[0, pi]`` (angle from +z; robust, and ``u``
    need not be unit), ``phi = atan2(uy, ux)`` in ``(-pi, pi]`` (a ``-pi`` produced by a
    signed zero ``uy = -0.0`` is mapped to ``+pi``). At the poles (``ux == uy == 0``)
    ``phi`` is defined as 0; the torch gradient there is finite (zero for ``phi``) rather
    than NaN, although the true map is not differentiable at the poles.
    """
    ops, u = _prep(u)
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    pole = (ux == 0) & (uy == 0)
    # Safe stand-ins at the poles keep hypot/atan2 (and their gradients) away from (0, 0).
    sx = ops.where(pole, 1.0, ux)
    sy = ops.where(pole, 0.0, uy)
    rho = ops.where(pole, 0.0, ops.hypot(sx, sy))
    theta = ops.atan2(rho, uz)
    phi = ops.atan2(sy, sx)  # == 0 at the poles
    phi = ops.where(phi == -math.pi, math.pi, phi)
    return theta, phi


def angles_to_axis(theta, phi):
    """Unit axes ``(..., 3)`` from polar angle ``theta`` and azimuth ``phi`` (radians). [t]

    ``u = (sin theta cos phi, sin theta sin phi, cos theta)``; ``theta`` and ``phi``
    broadcast against each other.
    """
    ops, theta, phi = _prep(theta, phi)
    theta, phi = ops.broadcast(theta, phi)
    st = ops.sin(theta)
    return ops.stack([st * ops.cos(phi), st * ops.sin(phi), ops.cos(theta)])


# --------------------------------------------------------------------------------------
# quaternions (scalar-first w, x, y, z)
# --------------------------------------------------------------------------------------


def axis_to_quat(u):
    """Shortest-arc rotation taking +z to the axis ``u`` ``(..., 3)``, as ``q (..., 4)``. [t]

    ``q = (cos(theta/2), sin(theta/2) * n)`` with rotation axis ``n = (-uy, ux, 0)/rho``
    (``e_z x u`` normalised), so ``q[..., 3] == 0`` and ``w >= 0``. ``u`` need not be
    exactly unit: only its direction is used.

    Singularity: no continuous choice exists on the whole sphere (the map R -> R e_z has no
    continuous section), and the shortest arc is ambiguous exactly at ``u = -z``. There we
    choose the rotation by pi about +x, ``q = (0, 1, 0, 0)``. Arbitrarily close to -z the
    result is smooth and accurate (it tends to ``(0, -sin phi, cos phi, 0)``, so the limit
    depends on the approach azimuth): both branches below avoid the cancellation in
    ``1 + uz``. The map is smooth (torch gradients correct) at and around +z.
    """
    ops, u = _prep(u)
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    r = ops.norm(u)
    a = r + ops.abs(uz)  # >= r > 0; no cancellation
    d = ops.sqrt(2.0 * r * a)
    pole = (ux == 0) & (uy == 0)
    # Stand-ins at the poles: (ux, uy)/rho := (0, -1) gives n = +x at -z (rotation about x).
    sx = ops.where(pole, 0.0, ux)
    sy = ops.where(pole, -1.0, uy)
    rho_s = ops.hypot(sx, sy)
    rho = ops.where(pole, 0.0, rho_s)
    north = uz >= 0
    # cos(theta/2) = sqrt((r + uz) / 2r), sin(theta/2) = sqrt((r - uz) / 2r); the smaller
    # one is written as rho / d, using (r + uz)(r - uz) = rho^2.
    big = a / d
    w = ops.where(north, big, rho / d)
    # Northern branch: sin(theta/2) * n = (-uy, ux) / d exactly, smooth through +z.
    # Southern branch: sin(theta/2) = big, n = (-uy, ux) / rho (defined at -z by stand-ins).
    qx = ops.where(north, -uy / d, big * (-sy / rho_s))
    qy = ops.where(north, ux / d, big * (sx / rho_s))
    return ops.stack([w, qx, qy, ops.zeros_like(w)])


def quat_mul(a, b):
    """Hamilton product ``a b`` (scalar-first): the rotation ``b`` followed by ``a``. [t]"""
    ops, a, b = _prep(a, b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return ops.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q):
    """Conjugate ``(w, -x, -y, -z)``; the inverse rotation for unit ``q``. [t]"""
    ops, q = _prep(q)
    return ops.cat([q[..., :1], -q[..., 1:4]])


def quat_canonical(q):
    """The sign of ``q`` (..., 4) that has ``w >= 0`` (``q`` and ``-q`` are the same rotation). [t]"""
    ops, q = _prep(q)
    return ops.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(q):
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)``. [t]

    Scaled by ``2 / |q|^2``, so a non-unit ``q`` gives the rotation of ``q / |q|``.
    """
    ops, q = _prep(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / (w * w + x * x + y * y + z * z)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = [
        ops.stack([1 - (yy + zz), xy - wz, xz + wy]),
        ops.stack([xy + wz, 1 - (xx + zz), yz - wx]),
        ops.stack([xz - wy, yz + wx, 1 - (xx + yy)]),
    ]
    return ops.stack(rows, axis=-2)


def matrix_to_quat(R):
    """Unit quaternions ``(..., 4)`` of rotation matrices ``(..., 3, 3)``. [t]

    Shepperd's method: of ``4w^2, 4x^2, 4y^2, 4z^2`` the largest is picked (by comparing
    ``trace, R00, R11, R22``), and the quaternion is formed from the matrix entries that
    divide by it, so no branch ever divides by a small number. The result is normalised
    and its sign canonicalised to ``w >= 0`` (``q`` and ``-q`` are the same rotation).
    Differentiable in torch (selection is by ``where``; the selected candidate has norm
    >= 1).
    """
    ops, R = _prep(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    # Each candidate is the quaternion times 4*q_k (k = w, x, y, z); its k-th entry is 4 q_k^2.
    cands = [
        ops.stack([1 + tr, r21 - r12, r02 - r20, r10 - r01]),
        ops.stack([r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20]),
        ops.stack([r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21]),
        ops.stack([r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22]),
    ]
    k = ops.argmax(ops.stack([tr, r00, r11, r22]))[..., None]
    v = ops.where(k == 0, cands[0], ops.where(k == 1, cands[1], ops.where(k == 2, cands[2], cands[3])))
    return quat_canonical(v / ops.norm(v, keepdims=True))


def quat_slerp(q0, q1, t):
    """Spherical linear interpolation from ``q0`` (t=0) to ``q1`` (t=1). [t]

    Takes the shorter path (``q1`` is negated when ``q0 . q1 < 0``), so the rotation angle
    of ``q0^-1 slerp(t)`` is ``t`` times that of ``q0^-1 q1``. The angle between the
    quaternions is computed robustly (``2 atan2(|q1 - q0|, |q1 + q0|)``); below 1e-6 rad
    normalised linear interpolation is used (error ~1e-18). Inputs should be unit; the
    output is normalised. ``t`` broadcasts against the batch axes of ``q0`` and ``q1``, so
    single quaternions with ``t`` of shape (N,) give (N, 4).
    """
    ops, q0, q1, t = _prep(q0, q1, t)
    dot = ops.sum(q0 * q1, keepdims=True)
    q1 = ops.where(dot < 0, -q1, q1)
    omega = 2.0 * ops.atan2(ops.norm(q1 - q0, keepdims=True), ops.norm(q1 + q0, keepdims=True))
    t = t[..., None]
    small = omega < 1e-6
    sin_om = ops.where(small, 1.0, ops.sin(omega))
    c0 = ops.where(small, 1.0 - t, ops.sin((1.0 - t) * omega) / sin_om)
    c1 = ops.where(small, t, ops.sin(t * omega) / sin_om)
    return _unit(ops, c0 * q0 + c1 * q1)


def quat_angle(q):
    """Rotation angle in radians, in ``[0, pi]``, of quaternions ``(..., 4)``. [t]

    ``2 atan2(|(x, y, z)|, |w|)``: insensitive to the sign of ``q`` and to its norm, and
    accurate at every angle (``2 arccos(|w|)`` loses half the digits near 0).
    """
    ops, q = _prep(q)
    return 2.0 * ops.atan2(ops.norm(q[..., 1:4]), ops.abs(q[..., 0]))


def quat_between(a, b):
    """Shortest-arc rotation taking the direction of ``a`` to that of ``b`` ``(..., 3)``, as
    unit quaternions ``(..., 4)`` with ``w >= 0``. numpy only.

    With ``a``, ``b`` normalised and ``s = a + b``: ``q = (|s| / 2, a x s / |s|)``, i.e.
    ``cos(theta/2) = |s| / 2`` and the axis along ``a x b``, the product of the reflections
    through the planes normal to ``a`` and to the half-way direction ``s / |s|``. Then
    ``R(q) a = -a + s = b`` to rounding even for nearly antiparallel vectors, where the
    half-way direction (and so the axis) is itself ill-determined; ``(1 + a . b)`` is never
    formed. Exactly antiparallel (no shortest arc) we take the half turn about ``a x e1``,
    ``e1`` the first vector of :func:`tangent_basis` of ``a``. ``quat_between(+z, u)`` equals
    :func:`axis_to_quat` ``(u)`` away from ``u = -z``.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = np.broadcast_arrays(a / np.linalg.norm(a, axis=-1, keepdims=True),
                               b / np.linalg.norm(b, axis=-1, keepdims=True))
    s = a + b
    n = np.linalg.norm(s, axis=-1, keepdims=True)
    opposite = n <= np.finfo(float).tiny
    h = np.where(opposite, tangent_basis(a)[0], s / np.where(opposite, 1.0, n))
    q = np.concatenate([n / 2.0, np.cross(a, h)], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotation_angle(R):
    """Rotation angle in radians, in ``[0, pi]``, of rotation matrices ``(..., 3, 3)``. [t]

    ``atan2(|vee(R - R^T)|, trace(R) - 1)`` (that is ``atan2(2 sin, 2 cos)``): accurate to
    rounding near 0, where ``arccos((trace - 1) / 2)`` gives 0 below ~1e-8 rad, and near pi.
    The angle between two rotations ``Ra``, ``Rb`` is ``rotation_angle(Ra^T Rb)``.
    """
    ops, R = _prep(R)
    vee = ops.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]])
    return ops.atan2(ops.norm(vee), R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)


# --------------------------------------------------------------------------------------
# axes
# --------------------------------------------------------------------------------------


_EYE3 = np.eye(3)


def tangent_basis(u):
    """Orthonormal basis ``(e1, e2)`` of the tangent plane at axes ``u (..., 3)``. numpy only.

    Right-handed: ``e1 x e2 = u`` (``u`` is normalised first). The helper vector is the
    coordinate axis ``h`` along the component of ``u`` with the smallest magnitude (first
    such axis on ties), ``e1 = normalise(h - (h.u) u)``, ``e2 = u x e1``. Since
    ``|u_k| <= 1/sqrt(3)`` for that component, ``|h - (h.u)u| >= sqrt(2/3)``: always well
    conditioned. The basis is continuous except where the choice of ``h`` switches (where
    two components tie in magnitude: a measure-zero set). Used for LM axis updates
    ``u' = normalise(u + a e1 + b e2)``.
    """
    u = np.asarray(u, dtype=float)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    h = _EYE3[np.argmin(np.abs(u), axis=-1)]
    e1 = h - np.sum(h * u, axis=-1, keepdims=True) * u
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    # u × e1 by components: np.cross costs ~10× as much on the few poses of a frame's solve
    u0, u1, u2, a0, a1, a2 = u[..., 0], u[..., 1], u[..., 2], e1[..., 0], e1[..., 1], e1[..., 2]
    e2 = np.stack([u1 * a2 - u2 * a1, u2 * a0 - u0 * a2, u0 * a1 - u1 * a0], axis=-1)
    return e1, e2


def axis_angle_between(u, v):
    """Angle in radians, in ``[0, pi]``, between vectors ``u`` and ``v`` ``(..., 3)``. [t]

    ``atan2(|u x v|, u . v)``: accurate for nearly parallel and antiparallel vectors, where
    ``arccos(u . v)`` loses half the digits; inputs need not be unit. The torch gradient is
    finite (zero) at exactly (anti)parallel inputs, where the angle is not differentiable.
    """
    ops, u, v = _prep(u, v)
    return ops.atan2(ops.norm(ops.cross(u, v)), ops.sum(u * v))


# --------------------------------------------------------------------------------------
# rotation vectors (UR robot axis-angle) -- numpy only, via scipy
# --------------------------------------------------------------------------------------


def _rotation():
    from scipy.spatial.transform import Rotation

    return Rotation


def rotvec_to_matrix(rv):
    """Rotation matrices ``(..., 3, 3)`` from rotation vectors ``(..., 3)`` (radians). numpy."""
    rv = np.asarray(rv, dtype=float)
    m = _rotation().from_rotvec(rv.reshape(-1, 3)).as_matrix()
    return m.reshape(rv.shape[:-1] + (3, 3))


def matrix_to_rotvec(R):
    """Rotation vectors ``(..., 3)``, norm in ``[0, pi]``, from matrices ``(..., 3, 3)``. numpy.

    scipy projects a slightly non-orthogonal matrix onto the nearest rotation first.
    """
    R = np.asarray(R, dtype=float)
    rv = _rotation().from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return rv.reshape(R.shape[:-2] + (3,))


def rotvec_to_quat(rv):
    """Scalar-first unit quaternions ``(..., 4)``, ``w >= 0``, from rotation vectors. numpy."""
    rv = np.asarray(rv, dtype=float)
    q = _rotation().from_rotvec(rv.reshape(-1, 3)).as_quat(canonical=True, scalar_first=True)
    return q.reshape(rv.shape[:-1] + (4,))


def quat_to_rotvec(q):
    """Rotation vectors ``(..., 3)`` from scalar-first quaternions ``(..., 4)``. numpy."""
    q = np.asarray(q, dtype=float)
    rv = _rotation().from_quat(q.reshape(-1, 4), scalar_first=True).as_rotvec()
    return rv.reshape(q.shape[:-1] + (3,))


# --------------------------------------------------------------------------------------
# compiled (numba) scalar forms, for kernels that work one frame at a time
# --------------------------------------------------------------------------------------
# The same formulas as the numpy functions above, on scalars and 4-/3-tuples (no arrays, so
# nothing is allocated per call); callable from other numba kernels (pirnet.lut's query).
# Checked against the numpy forms in tests/test_lut.py.

import numba as _nb  # noqa: E402  (kept below the numpy/torch API it mirrors)

_njit = _nb.njit(cache=True, nogil=True)


@_njit
def nb_axis_to_angles(ux, uy, uz):
    """:func:`axis_to_angles` of one axis: ``(theta, phi)`` (pole: ``phi = 0``; ``-pi`` → ``pi``)."""
    if ux == 0.0 and uy == 0.0:
        return math.atan2(0.0, uz), 0.0
    phi = math.atan2(uy, ux)
    if phi == -math.pi:
        phi = math.pi
    return math.atan2(math.hypot(ux, uy), uz), phi


@_njit
def nb_quat_slerp(a, b, t):
    """:func:`quat_slerp` of two quaternions (4-tuples ``(w, x, y, z)``) at ``t``: the shorter
    path, ``omega = 2 atan2(|b - a|, |b + a|)``, nlerp below 1e-6 rad, the result normalised."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    if a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 < 0.0:
        b0, b1, b2, b3 = -b0, -b1, -b2, -b3
    d = math.sqrt((b0 - a0) ** 2 + (b1 - a1) ** 2 + (b2 - a2) ** 2 + (b3 - a3) ** 2)
    s = math.sqrt((b0 + a0) ** 2 + (b1 + a1) ** 2 + (b2 + a2) ** 2 + (b3 + a3) ** 2)
    omega = 2.0 * math.atan2(d, s)
    if omega < 1e-6:
        c0, c1 = 1.0 - t, t
    else:
        so = math.sin(omega)
        c0, c1 = math.sin((1.0 - t) * omega) / so, math.sin(t * omega) / so
    r0, r1, r2, r3 = c0 * a0 + c1 * b0, c0 * a1 + c1 * b1, c0 * a2 + c1 * b2, c0 * a3 + c1 * b3
    n = max(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3), 2.2250738585072014e-308)
    return r0 / n, r1 / n, r2 / n, r3 / n


@_njit
def nb_quat_rotate(q, v):
    """``quat_to_matrix(q) @ v`` for one quaternion (4-tuple, scaled by ``2 / |q|^2`` as there)
    and one vector (3-tuple): a 3-tuple."""
    w, x, y, z = q
    v0, v1, v2 = v
    s = 2.0 / (w * w + x * x + y * y + z * z)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return ((1 - (yy + zz)) * v0 + (xy - wz) * v1 + (xz + wy) * v2,
            (xy + wz) * v0 + (1 - (xx + zz)) * v1 + (yz - wx) * v2,
            (xz - wy) * v0 + (yz + wx) * v1 + (1 - (xx + yy)) * v2)
