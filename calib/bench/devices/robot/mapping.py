"""Magnet pose <-> TCP pose, and the robot's two frames.

Frames and names (see ``docs/robot.md`` and ``docs/conventions.md``):

* ``T_a_b`` / "b-to-a" maps coordinates given in frame *b* to frame *a*:
  ``p_a = T.apply(p_b)``. :class:`~pirnet.rigid.Transform` composes with ``@``:
  ``(A @ B).apply(p) == A.apply(B.apply(p))``.
* **base**: the UR base frame, in which ur-rtde takes and reports TCP poses as UR pose vectors
  ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians).
* **array**: the sensor-array frame (z up into the workspace, plane z = 0).
* ``RobotGeometry.base_to_array`` maps base coordinates to the array frame. A TCP pose
  ``T_base_tcp`` (what the robot reports) becomes ``base_to_array @ T_base_tcp`` in the array.
* The magnet is fixed in the TCP frame: centre ``magnet_offset_tcp`` (m), unit magnetisation
  axis ``magnet_axis_tcp``.
* **Tilt** of a TCP pose is the angle between its z-axis and the array's -z: a tool pointing
  straight down at the array has tilt 0.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.config.devices import RobotGeometry
from pirnet.pose import axis_angle_between, quat_between, quat_to_matrix, rotvec_to_matrix
from pirnet.rigid import Transform

_E_X = np.array([1.0, 0.0, 0.0])
_E_Y = np.array([0.0, 1.0, 0.0])
_DOWN = np.array([0.0, 0.0, -1.0])  # the array's -z: the direction of a tool with tilt 0
_DEGENERATE = 1e-9  # below this, tilt does not depend on roll: the roll hint decides


def magnet_pose_for_tcp(tcp_array: Transform, geometry: RobotGeometry) -> np.ndarray:
    """5-DoF magnet pose ``(x, y, z, ux, uy, uz)`` in the array frame for a TCP pose given in
    the array frame."""
    return np.concatenate([tcp_array.apply(geometry.magnet_offset_tcp),
                           tcp_array.apply_vector(geometry.magnet_axis_tcp)])


def to_base(tcp_array: Transform, geometry: RobotGeometry) -> Transform:
    """TCP pose in the array frame -> TCP pose in the robot base frame."""
    return geometry.array_to_base @ tcp_array


def to_array(tcp_base: Transform | Any, geometry: RobotGeometry) -> Transform:
    """TCP pose in the base frame (Transform or UR pose vector) -> TCP pose in the array frame."""
    if not isinstance(tcp_base, Transform):
        tcp_base = Transform.from_pose6(tcp_base)
    return geometry.base_to_array @ tcp_base


def tcp_tilt_deg(tcp_array: Transform | Any) -> float | np.ndarray:
    """Tilt (deg) of a TCP pose in the array frame (a Transform, or rotations ``(..., 3, 3)``):
    the angle between the TCP z-axis and the array's -z (0: pointing straight down).
    Accurate at every angle (no ``arccos``)."""
    R = tcp_array.R if isinstance(tcp_array, Transform) else np.asarray(tcp_array, dtype=float)
    tilt = np.degrees(axis_angle_between(R[..., :, 2], _DOWN))
    return float(tilt) if np.ndim(tilt) == 0 else tilt


def _roll_coeffs(v: np.ndarray, u: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """``d . Rot(u, psi) v == const + A cos(psi) + B sin(psi)``: return ``(A, B)``."""
    v_perp = v - (v @ u) * u
    return float(d @ v_perp), float(d @ np.cross(u, v))


def _hint_vector(roll_hint: Any) -> np.ndarray | None:
    if roll_hint is None:
        return None
    h = np.asarray(roll_hint, dtype=float)
    if h.shape == ():
        return np.array([math.cos(float(h)), math.sin(float(h)), 0.0])
    return h.reshape(3)


def tcp_for_magnet(target_pose6_array: Any, geometry: RobotGeometry, roll_hint: Any = None) -> Transform:
    """TCP pose (array frame) that puts the magnet centre and axis on a 5-DoF target.

    The TCP poses that do so form a one-parameter family (roll about the target axis). We take
    the one of minimum tilt (TCP z-axis closest to the array's -z): closed form, unique
    wherever the tilt depends on the roll. Where it does not (the magnet axis is along the TCP
    z-axis, or the target axis is vertical), the roll is chosen to bring the TCP x-axis
    closest to ``roll_hint``: a 3-vector in the array frame, or an angle (rad) about the
    array z-axis from +x; default the array +x. Deterministic.
    """
    target = np.asarray(target_pose6_array, dtype=float).reshape(6)
    p = target[:3]
    u = target[3:] / np.linalg.norm(target[3:])
    a, o = geometry.magnet_axis_tcp, geometry.magnet_offset_tcp
    R0 = quat_to_matrix(quat_between(a, u))  # R0 @ a == u; the family is Rot(u, psi) @ R0
    A, B = _roll_coeffs(R0[:, 2], u, _DOWN)
    if math.hypot(A, B) > _DEGENERATE:
        psi = math.atan2(B, A)
    else:
        psi = 0.0
        hint = _hint_vector(roll_hint)
        for h in ([hint] if hint is not None else []) + [_E_X, _E_Y]:
            A, B = _roll_coeffs(R0[:, 0], u, h)
            if math.hypot(A, B) > _DEGENERATE:
                psi = math.atan2(B, A)
                break
    R = rotvec_to_matrix(psi * u) @ R0
    return Transform(R, p - R @ o)
