"""UR robot arm that carries the magnet: registration, magnet-to-TCP mapping, safety, drivers.

Frames and names (see ``docs/robot.md`` and ``docs/conventions.md``):

* ``T_a_b`` / "b-to-a" maps coordinates given in frame *b* to frame *a*:
  ``p_a = T.apply(p_b)``. :class:`Transform` composes with ``@``: ``(A @ B).apply(p) ==
  A.apply(B.apply(p))``.
* **base**: the UR base frame, in which ur-rtde takes and reports TCP poses as UR pose vectors
  ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians).
* **array**: the sensor-array frame (z up into the workspace, plane z = 0).
* ``RobotGeometry.base_to_array`` maps base coordinates to the array frame. A TCP pose
  ``T_base_tcp`` (what the robot reports) becomes ``base_to_array @ T_base_tcp`` in the array.
* The magnet is fixed in the TCP frame: centre ``magnet_offset_tcp`` (m), unit magnetisation
  axis ``magnet_axis_tcp``.
* **Tilt** of a TCP pose is the angle between its z-axis and the array's -z: a tool pointing
  straight down at the array has tilt 0.

Safety: :func:`plan_tcp_targets` checks the whole plan against the :class:`SafetyEnvelope`
and refuses it with one :class:`EnvelopeError` before anything is sent; every
``move_to`` of a driver checks its target again.

Robot faults are :class:`RobotFault` subclasses with a one-line message that ends with a
hint of what to do.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pirnet.pose import axis_to_quat, matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix
from pirnet.rigid import Transform

__all__ = [
    "Transform",
    "RobotGeometry",
    "SafetyEnvelope",
    "Violation",
    "EnvelopeError",
    "RobotFault",
    "ProtectiveStop",
    "EmergencyStop",
    "ConnectionLost",
    "MoveFailed",
    "PoseMismatch",
    "Robot",
    "URRobot",
    "SimRobot",
    "SAFETY_MODES",
    "tcp_for_magnet",
    "tcp_tilt_deg",
    "magnet_pose_for_tcp",
    "to_base",
    "to_array",
    "plan_tcp_targets",
    "execute_plan",
    "fit_base_to_array",
]

_E_X = np.array([1.0, 0.0, 0.0])
_E_Y = np.array([0.0, 1.0, 0.0])
_DOWN = np.array([0.0, 0.0, -1.0])
_RIGID_TOL = 1e-6  # orthonormality / unit-norm tolerance for configured transforms and axes
_POS_TOL_M = 1e-9  # numerical slack of the envelope comparisons
_ANG_TOL_DEG = 1e-9
_DEGENERATE = 1e-9  # below this, tilt does not depend on roll: the roll hint decides

# RTDE ``safety_mode`` (getSafetyMode), as in UR's RTDE guide / ur_dashboard_msgs SafetyMode.
SAFETY_MODES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
    10: "VALIDATE_JOINT_ID",
    11: "UNDEFINED_SAFETY_MODE",
    12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
_MODES_OK = (1, 2)
_MODE_PROTECTIVE = 3
_MODES_EMERGENCY = (6, 7)


# --------------------------------------------------------------------------------------
# rigid transforms
# --------------------------------------------------------------------------------------



def _skew(k: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])


def _rot(k: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit axis ``k`` (Rodrigues)."""
    K = _skew(k)
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit ``a`` to unit ``b`` along the shortest arc (deterministic
    choice of axis when they are antiparallel). Accurate to rounding: ``R @ a == b``."""
    d = float(a @ b)
    if d < 0.0:
        # go through -a: a half turn about a fixed axis normal to a, then a short arc
        helper = _E_X if abs(a[0]) < 0.9 else _E_Y
        p = np.cross(a, helper)
        p /= np.linalg.norm(p)
        return _shortest_arc(-a, b) @ (2.0 * np.outer(p, p) - np.eye(3))
    c = np.cross(a, b)
    s = float(np.linalg.norm(c))
    if s == 0.0:
        return np.eye(3)
    return _rot(c / s, math.atan2(s, d))


# --------------------------------------------------------------------------------------
# geometry of the bench
# --------------------------------------------------------------------------------------


def _reject_bools(value: Any, where: str) -> None:
    flat = value if isinstance(value, (list, tuple)) else [value]
    for v in flat:
        if isinstance(v, (list, tuple)):
            _reject_bools(v, where)
        elif isinstance(v, (bool, np.bool_)) or isinstance(v, (str, bytes)):
            raise ValueError(f"{where}: expected numbers, got {value!r}")


def _numbers(value: Any, where: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    _reject_bools(value, where)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected numbers, got {value!r}") from None
    if shape is not None and arr.shape != shape:
        want = " x ".join(map(str, shape))
        raise ValueError(f"{where}: expected {want} numbers, got shape {arr.shape} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: not finite ({value!r})")
    return arr


def _number(value: Any, where: str) -> float:
    return float(_numbers(value, where, ()))


def _parse_transform(value: Any, where: str) -> Transform:
    """A UR pose vector (6 numbers) or a 4x4 homogeneous matrix, validated as rigid."""
    _reject_bools(value, where)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a UR pose vector [x, y, z, rx, ry, rz] "
                         f"or a 4x4 matrix, got {value!r}") from None
    if arr.shape == (6,):
        return Transform.from_pose6(_numbers(value, where, (6,)))
    if arr.shape == (4, 4):
        M = _numbers(value, where, (4, 4))
        if np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > _RIGID_TOL:
            raise ValueError(f"{where}: last row of the 4x4 matrix must be [0, 0, 0, 1], got {M[3].tolist()}")
        R = M[:3, :3]
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > _RIGID_TOL or np.linalg.det(R) < 0:
            raise ValueError(f"{where}: the 3x3 block is not a rotation "
                             f"(max |R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.6g})")
        return Transform(R, M[:3, 3])
    raise ValueError(f"{where}: expected a UR pose vector [x, y, z, rx, ry, rz] (6 numbers) "
                     f"or a 4x4 matrix, got shape {arr.shape}")


@dataclass(frozen=True, eq=False)
class RobotGeometry:
    """Where the array is for the robot, and where the magnet is on the tool.

    ``base_to_array`` maps UR base coordinates to array coordinates. ``magnet_offset_tcp``
    (m) is the magnet centre and ``magnet_axis_tcp`` (unit) its magnetisation axis (towards
    the north pole), both in the TCP frame (the TCP as configured on the robot controller).
    """

    base_to_array: Transform
    magnet_offset_tcp: np.ndarray
    magnet_axis_tcp: np.ndarray

    def __post_init__(self):
        if not isinstance(self.base_to_array, Transform):
            raise ValueError("base_to_array: expected a Transform")
        off = _numbers(self.magnet_offset_tcp, "magnet_offset_tcp_m", (3,))
        ax = _numbers(self.magnet_axis_tcp, "magnet_axis_tcp", (3,))
        n = float(np.linalg.norm(ax))
        if abs(n - 1.0) > _RIGID_TOL:
            raise ValueError(f"magnet_axis_tcp: not a unit vector (norm {n:.6g})")
        ax = ax / n
        off.setflags(write=False)
        ax.setflags(write=False)
        object.__setattr__(self, "magnet_offset_tcp", off)
        object.__setattr__(self, "magnet_axis_tcp", ax)

    @property
    def array_to_base(self) -> Transform:
        return self.base_to_array.inverse()

    @property
    def magnet_in_tcp(self) -> Transform:
        """Magnet frame in the TCP frame: origin at the magnet centre, +z along the magnet axis
        (shortest-arc rotation from the TCP +z, the repository's quaternion convention)."""
        return Transform(quat_to_matrix(axis_to_quat(self.magnet_axis_tcp)),
                         self.magnet_offset_tcp)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], prefix: str = "robot") -> RobotGeometry:
        """From the bench config's ``[robot]`` table.

        Keys (other keys of the table, e.g. ``host``, are ignored here):

        * exactly one of ``base_to_array`` (maps base coordinates to array coordinates) or
          ``array_in_base`` (the array frame's pose in the base frame, e.g. as measured with a
          plane/feature on the pendant; the inverse), each a UR pose vector
          ``[x, y, z, rx, ry, rz]`` (m, rad) or a 4x4 homogeneous matrix;
        * ``magnet_offset_tcp_m``: 3 numbers, magnet centre in the TCP frame (m);
        * ``magnet_axis_tcp``: 3 numbers, unit magnetisation axis in the TCP frame.

        Raises ``ValueError`` whose message starts with the offending key, e.g.
        ``robot.magnet_axis_tcp: not a unit vector (norm 0.98)``.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"{prefix}: expected a table, got {type(d).__name__}")
        has_b2a, has_aib = "base_to_array" in d, "array_in_base" in d
        if has_b2a and has_aib:
            raise ValueError(f"{prefix}.base_to_array: give either base_to_array or array_in_base, not both")
        if not (has_b2a or has_aib):
            raise ValueError(f"{prefix}.base_to_array: missing (or give {prefix}.array_in_base)")
        if has_b2a:
            b2a = _parse_transform(d["base_to_array"], f"{prefix}.base_to_array")
        else:
            b2a = _parse_transform(d["array_in_base"], f"{prefix}.array_in_base").inverse()
        for key in ("magnet_offset_tcp_m", "magnet_axis_tcp"):
            if key not in d:
                raise ValueError(f"{prefix}.{key}: missing")
        off = _numbers(d["magnet_offset_tcp_m"], f"{prefix}.magnet_offset_tcp_m", (3,))
        ax = _numbers(d["magnet_axis_tcp"], f"{prefix}.magnet_axis_tcp", (3,))
        try:
            return cls(b2a, off, ax)
        except ValueError as e:
            raise ValueError(f"{prefix}.{e}") from None


def magnet_pose_for_tcp(tcp_array: Transform, geometry: RobotGeometry) -> np.ndarray:
    """5-DoF magnet pose ``(x, y, z, ux, uy, uz)`` in the array frame for a TCP pose given in
    the array frame."""
    return np.concatenate([tcp_array.apply(geometry.magnet_offset_tcp),
                           tcp_array.apply_vector(geometry.magnet_axis_tcp)])


def to_base(tcp_array: Transform, geometry: RobotGeometry) -> Transform:
    """TCP pose in the array frame -> TCP pose in the robot base frame."""
    return geometry.base_to_array.inverse() @ tcp_array


def to_array(tcp_base: Transform | Any, geometry: RobotGeometry) -> Transform:
    """TCP pose in the base frame (Transform or UR pose vector) -> TCP pose in the array frame."""
    if not isinstance(tcp_base, Transform):
        tcp_base = Transform.from_pose6(tcp_base)
    return geometry.base_to_array @ tcp_base


def tcp_tilt_deg(tcp_array: Transform) -> float:
    """Angle (deg) between the TCP z-axis and the array's -z (0: pointing straight down)."""
    return math.degrees(math.acos(min(1.0, max(-1.0, -float(tcp_array.R[2, 2])))))


def fit_base_to_array(points_base: Any, points_array: Any) -> tuple[Transform, float]:
    """Registration from point pairs: the rigid ``base_to_array`` that best maps
    ``points_base`` (N, 3) onto ``points_array`` (N, 3) in least squares (Kabsch), and the RMS
    residual in metres. Typical use: touch N >= 3 known fiducials of the array with the TCP
    and read the TCP position off the robot."""
    pb = _numbers(points_base, "points_base")
    pa = _numbers(points_array, "points_array")
    if pb.ndim != 2 or pb.shape[1] != 3 or pb.shape != pa.shape:
        raise ValueError(f"points_base/points_array: expected two (N, 3) arrays, got {pb.shape} and {pa.shape}")
    if len(pb) < 3:
        raise ValueError(f"points_base: need at least 3 point pairs, got {len(pb)}")
    cb, ca = pb.mean(axis=0), pa.mean(axis=0)
    H = (pb - cb).T @ (pa - ca)
    U, S, Vt = np.linalg.svd(H)
    if S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("points_base: the points are collinear; the rotation is not determined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = Transform(R, ca - R @ cb)
    rms = float(np.sqrt(np.mean(np.sum((T.apply(pb) - pa) ** 2, axis=1))))
    return T, rms


# --------------------------------------------------------------------------------------
# magnet target -> TCP target
# --------------------------------------------------------------------------------------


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
    R0 = _shortest_arc(a, u)  # R0 @ a == u; the family is Rot(u, psi) @ R0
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
    R = _rot(u, psi) @ R0
    return Transform(R, p - R @ o)


# --------------------------------------------------------------------------------------
# safety envelope
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Violation:
    """One limit broken by one target (or by the straight move onto it, ``segment=True``).

    ``value`` and ``limit`` are in the display unit ``unit`` (mm, deg, mm/s, mm/s^2):
    this object exists to be shown. ``index`` is the plan index (None for a motion limit,
    0 for a single ``move_to``). ``relation`` is "<" or ">" (value below/above limit) or
    "not finite".
    """

    index: int | None
    quantity: str
    value: float
    limit: float
    unit: str
    relation: str
    segment: bool = False

    def __str__(self) -> str:
        if self.index is None:
            where = ""
        elif self.segment:
            where = f"#{self.index - 1}->#{self.index} (during the move) "
        else:
            where = f"#{self.index} "
        if self.relation == "not finite":
            return f"{where}{self.quantity} is not finite"

        def fmt(v: float) -> str:
            return f"{v:.1f}°" if self.unit == "deg" else f"{v:.1f} {self.unit}"

        return f"{where}{self.quantity}={fmt(self.value)} {self.relation} {fmt(self.limit)}"


class EnvelopeError(Exception):
    """A plan or a move that leaves the safety envelope; nothing was sent.

    ``violations`` lists every violation; the message lists up to ``max_listed`` of them.
    """

    def __init__(self, violations: Sequence[Violation], n_targets: int = 1, what: str = "plan",
                 max_listed: int = 50):
        self.violations = list(violations)
        self.n_targets = n_targets
        self.what = what
        targets = {v.index for v in self.violations if v.index is not None and not v.segment}
        moves = {v.index for v in self.violations if v.index is not None and v.segment}
        parts = []
        if targets:
            parts.append(f"{len(targets)} of {n_targets} targets" if what == "plan" else "the target")
        if moves:
            parts.append(f"{len(moves)} of {max(n_targets - 1, 0)} moves between targets")
        if any(v.index is None for v in self.violations):
            parts.append("the speed/acceleration")
        subject = " and ".join(parts)
        verb = "leaves" if subject in ("the target", "the speed/acceleration") else "leave"
        listed = "; ".join(str(v) for v in self.violations[:max_listed])
        if len(self.violations) > max_listed:
            listed += f"; ... and {len(self.violations) - max_listed} more"
        super().__init__(f"{what} refused: {subject} {verb} the safety envelope: {listed}")


def _pair(value: Any, where: str) -> tuple[float, float]:
    lo, hi = (float(x) for x in _numbers(value, where, (2,)))
    if not lo < hi:
        raise ValueError(f"{where}: lower bound {lo} must be below upper bound {hi}")
    return lo, hi


@dataclass(frozen=True)
class SafetyEnvelope:
    """Limits every target is checked against, in the array frame (SI units).

    * ``x_m``, ``y_m``, ``z_m``: ``(lo, hi)`` box for the **magnet centre**;
    * ``min_clearance_m``: minimum height above the array plane z = 0 of the magnet centre
      *and* of the TCP (also checked along each straight move of a plan, for the magnet);
    * ``max_tilt_deg``: maximum angle between the TCP z-axis and the array's -z;
    * ``max_speed_m_s``, ``max_accel_m_s2``: optional caps on the moveL tool speed/acceleration.
    """

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    z_m: tuple[float, float]
    min_clearance_m: float
    max_tilt_deg: float
    max_speed_m_s: float | None = None
    max_accel_m_s2: float | None = None

    _KEYS = ("x_m", "y_m", "z_m", "min_clearance_m", "max_tilt_deg", "max_speed_m_s", "max_accel_m_s2")

    def __post_init__(self):
        for name in ("x_m", "y_m", "z_m"):
            object.__setattr__(self, name, _pair(getattr(self, name), name))
        clr = _number(self.min_clearance_m, "min_clearance_m")
        if clr < 0:
            raise ValueError(f"min_clearance_m: must be >= 0, got {clr}")
        tilt = _number(self.max_tilt_deg, "max_tilt_deg")
        if not 0 <= tilt <= 180:
            raise ValueError(f"max_tilt_deg: must be in [0, 180], got {tilt}")
        object.__setattr__(self, "min_clearance_m", clr)
        object.__setattr__(self, "max_tilt_deg", tilt)
        for name in ("max_speed_m_s", "max_accel_m_s2"):
            v = getattr(self, name)
            if v is not None:
                v = _number(v, name)
                if v <= 0:
                    raise ValueError(f"{name}: must be > 0, got {v}")
                object.__setattr__(self, name, v)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], prefix: str = "robot.envelope") -> SafetyEnvelope:
        """From the config table ``[robot.envelope]`` (keys as the field names). Unknown keys
        are refused: a misspelt optional limit must not silently disappear."""
        if not isinstance(d, Mapping):
            raise ValueError(f"{prefix}: expected a table, got {type(d).__name__}")
        unknown = sorted(set(d) - set(cls._KEYS))
        if unknown:
            raise ValueError(f"{prefix}.{unknown[0]}: unknown key (known: {', '.join(cls._KEYS)})")
        for key in cls._KEYS[:5]:
            if key not in d:
                raise ValueError(f"{prefix}.{key}: missing")
        try:
            return cls(**{k: d[k] for k in cls._KEYS if k in d})
        except ValueError as e:
            raise ValueError(f"{prefix}.{e}") from None

    # checks ---------------------------------------------------------------------------
    def check(self, tcp_targets_array_frame: Sequence[Transform] | Any, magnet_targets: Any,
              first_index: int = 0) -> list[Violation]:
        """Violations of the C targets: TCP poses in the array frame (Transforms or (C, 4, 4))
        and the magnet poses ``(C, 6)`` they carry. Empty list: all inside."""
        Rs, ts = _stack_transforms(tcp_targets_array_frame)
        m = np.asarray(magnet_targets, dtype=float).reshape(-1, 6)
        if len(m) != len(ts):
            raise ValueError(f"check: {len(ts)} TCP targets but {len(m)} magnet targets")
        out: list[Violation] = []
        clr = self.min_clearance_m
        for i in range(len(m)):
            idx = first_index + i
            if not (np.all(np.isfinite(m[i])) and np.all(np.isfinite(Rs[i])) and np.all(np.isfinite(ts[i]))):
                out.append(Violation(idx, "pose", math.nan, math.nan, "", "not finite"))
                continue
            for k, (name, (lo, hi)) in enumerate(zip("xyz", (self.x_m, self.y_m, self.z_m))):
                v = m[i, k]
                if v < lo - _POS_TOL_M:
                    out.append(Violation(idx, name, v * 1e3, lo * 1e3, "mm", "<"))
                elif v > hi + _POS_TOL_M:
                    out.append(Violation(idx, name, v * 1e3, hi * 1e3, "mm", ">"))
            if m[i, 2] < clr - _POS_TOL_M:
                out.append(Violation(idx, "magnet height", m[i, 2] * 1e3, clr * 1e3, "mm", "<"))
            if ts[i, 2] < clr - _POS_TOL_M:
                out.append(Violation(idx, "TCP height", ts[i, 2] * 1e3, clr * 1e3, "mm", "<"))
            tilt = math.degrees(math.acos(min(1.0, max(-1.0, -float(Rs[i, 2, 2])))))
            if tilt > self.max_tilt_deg + _ANG_TOL_DEG:
                out.append(Violation(idx, "tilt", tilt, self.max_tilt_deg, "deg", ">"))
        return out

    def check_motion(self, speed: float | None, accel: float | None) -> list[Violation]:
        """Violations of the speed/acceleration caps (and non-positive values); None: unchecked."""
        out = []
        for name, v, cap, unit in (("speed", speed, self.max_speed_m_s, "mm/s"),
                                   ("accel", accel, self.max_accel_m_s2, "mm/s^2")):
            if v is None:
                continue
            v = float(v)
            if not math.isfinite(v):
                out.append(Violation(None, name, v, math.nan, unit, "not finite"))
            elif v <= 0:
                out.append(Violation(None, name, v * 1e3, 0.0, unit, "<"))
            elif cap is not None and v > cap * (1 + 1e-12):
                out.append(Violation(None, name, v * 1e3, cap * 1e3, unit, ">"))
        return out


def _stack_transforms(ts: Sequence[Transform] | Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(ts, Transform):
        ts = [ts]
    if isinstance(ts, np.ndarray):
        M = ts.reshape(-1, 4, 4).astype(float)
        return M[:, :3, :3], M[:, :3, 3]
    ts = list(ts)
    if not ts:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack([T.R for T in ts]), np.stack([T.t for T in ts])


def _segment_violations(tcp_array: Sequence[Transform], geometry: RobotGeometry,
                        envelope: SafetyEnvelope, skip: set[int], n_samples: int = 16) -> list[Violation]:
    """Magnet clearance along each straight moveL between consecutive targets.

    moveL moves the TCP origin on a straight line (so the TCP stays above the clearance plane
    when both ends are) while the orientation turns; the magnet, off the TCP, then follows a
    curve that can dip. We sample it with the orientation interpolated along the geodesic
    (UR's interpolation is close to that). Segments touching a target that already fails are
    skipped (``skip``): that target is reported anyway.
    """
    if len(tcp_array) < 2:
        return []
    Rs, ts = _stack_transforms(tcp_array)
    R0, R1, t0, t1 = Rs[:-1], Rs[1:], ts[:-1], ts[1:]
    drv = matrix_to_rotvec(np.einsum("nji,njk->nik", R0, R1))  # R0^T R1
    s = np.linspace(0.0, 1.0, n_samples + 2)[1:-1]
    o = geometry.magnet_offset_tcp
    zmin = np.full(len(R0), np.inf)
    for sk in s:
        R = R0 @ rotvec_to_matrix(sk * drv)
        z = (R @ o)[:, 2] + (1 - sk) * t0[:, 2] + sk * t1[:, 2]
        zmin = np.minimum(zmin, z)
    clr = envelope.min_clearance_m
    out = []
    for k in range(len(zmin)):
        if k in skip or (k + 1) in skip:
            continue
        if zmin[k] < clr - _POS_TOL_M:
            out.append(Violation(k + 1, "magnet height", zmin[k] * 1e3, clr * 1e3, "mm", "<", segment=True))
    return out


def plan_tcp_targets(magnet_targets: Any, geometry: RobotGeometry, envelope: SafetyEnvelope, *,
                     roll_hint: Any = None, speed: float | None = None, accel: float | None = None,
                     check_moves: bool = True) -> tuple[np.ndarray, list[Transform]]:
    """TCP targets for a collection plan, checked whole against the envelope.

    ``magnet_targets`` (C, 6): 5-DoF magnet poses in the array frame (unit axes). Returns
    ``(tcp_base, tcp_array)``: (C, 6) UR pose vectors in the base frame, to send as they are,
    and the C TCP poses in the array frame. If any target (or, with ``check_moves``, the
    magnet during any straight move between consecutive targets, or ``speed``/``accel`` when
    given) leaves the envelope, raises one :class:`EnvelopeError` listing every violation.
    Malformed input (shape, non-finite values, axis not of unit norm) is a ``ValueError``.
    """
    m = np.asarray(magnet_targets, dtype=float)
    if m.ndim != 2 or m.shape[1] != 6:
        raise ValueError(f"magnet_targets: expected shape (C, 6), got {m.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(m), axis=1))
    if bad.size:
        raise ValueError(f"magnet_targets: not finite at {_indices(bad)}")
    norms = np.linalg.norm(m[:, 3:], axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > _RIGID_TOL)
    if bad.size:
        raise ValueError(f"magnet_targets: axis not of unit norm at {_indices(bad)} "
                         f"(norm {norms[bad[0]]:.6g} at #{bad[0]})")
    tcp_array = [tcp_for_magnet(p, geometry, roll_hint) for p in m]
    violations = envelope.check(tcp_array, m)
    violations += envelope.check_motion(speed, accel)
    if check_moves:
        failed = {v.index for v in violations if v.index is not None}
        violations += _segment_violations(tcp_array, geometry, envelope, failed)
    if violations:
        raise EnvelopeError(violations, len(m), "plan")
    b2a_inv = geometry.base_to_array.inverse()
    tcp_base = np.stack([(b2a_inv @ T).to_pose6() for T in tcp_array]) if len(m) else np.zeros((0, 6))
    return tcp_base, tcp_array


def _indices(idx: np.ndarray, n: int = 10) -> str:
    s = ", ".join(f"#{i}" for i in idx[:n])
    return s + (f" and {len(idx) - n} more" if len(idx) > n else "")


def _check_move(pose6: Any, speed: float, accel: float, geometry: RobotGeometry,
                envelope: SafetyEnvelope) -> np.ndarray:
    """Validate one base-frame TCP target for a driver's ``move_to``; raises EnvelopeError."""
    pose = np.asarray(pose6, dtype=float)
    if pose.shape != (6,):
        raise ValueError(f"move_to: expected a UR pose vector of 6 numbers, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"move_to: pose not finite: {pose.tolist()}")
    T = to_array(pose, geometry)
    v = envelope.check([T], magnet_pose_for_tcp(T, geometry)[None]) + envelope.check_motion(speed, accel)
    if v:
        raise EnvelopeError(v, 1, "move")
    return pose


# --------------------------------------------------------------------------------------
# faults
# --------------------------------------------------------------------------------------


class RobotFault(RuntimeError):
    """The robot cannot go on. ``str()`` is one line: what happened, then a hint.

    ``target_index``/``n_targets`` are set by :func:`execute_plan` to the plan target that
    was being approached.
    """

    default_hint = "look at the teach pendant, fix the cause, then resume the run"

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint if hint is not None else self.default_hint
        self.target_index: int | None = None
        self.n_targets: int | None = None

    def __str__(self) -> str:
        where = ""
        if self.target_index is not None:
            where = f"at target #{self.target_index}" + (f" of {self.n_targets}" if self.n_targets else "") + ": "
        return f"{where}{self.message} -- {self.hint}"


class ProtectiveStop(RobotFault):
    default_hint = ("check for a collision or a limit violation, clear the protective stop on the "
                    "teach pendant, then resume the run")


class EmergencyStop(RobotFault):
    default_hint = "find out why the emergency stop was pressed, release it, re-enable the arm, then resume the run"


class ConnectionLost(RobotFault):
    default_hint = ("check the network cable, that the controller is on and in remote control, "
                    "then resume the run")


class MoveFailed(RobotFault):
    default_hint = ("look at the teach pendant for a popup (e.g. an unreachable pose or a singularity); "
                    "fix the cause, then resume the run")


class PoseMismatch(RobotFault):
    default_hint = ("the arm is not where it was sent: check for an obstruction, the TCP set on the "
                    "controller and the payload, then resume the run")


# --------------------------------------------------------------------------------------
# robots
# --------------------------------------------------------------------------------------


@runtime_checkable
class Robot(Protocol):
    """What the collection workflow uses. Poses are UR pose vectors in the base frame."""

    def connect(self) -> None: ...

    def move_to(self, tcp_base_pose6: Any, speed: float | None = None,
                accel: float | None = None) -> np.ndarray:
        """Blocking linear move; returns the reached TCP pose (base frame) once arrived.
        Refuses a target outside the envelope with EnvelopeError (nothing sent)."""

    def actual_tcp_pose(self) -> np.ndarray: ...

    def check_ok(self) -> None:
        """Raise the RobotFault that describes the robot's state, if any."""

    def stop(self) -> None:
        """Decelerate to standstill (best effort, never raises)."""

    def close(self) -> None: ...


def execute_plan(robot: Robot, magnet_targets: Any, geometry: RobotGeometry, envelope: SafetyEnvelope, *,
                 roll_hint: Any = None, speed: float | None = None, accel: float | None = None,
                 on_reached: Callable[[int, np.ndarray], Any] | None = None) -> np.ndarray:
    """Plan (refusing the whole plan before any motion), then visit every target in order.

    ``on_reached(i, reached_tcp_base_pose6)`` is called after each arrival (e.g. to take a
    measurement). Returns the (C, 6) reached poses. A RobotFault carries ``target_index``.
    """
    tcp_base, _ = plan_tcp_targets(magnet_targets, geometry, envelope, roll_hint=roll_hint,
                                   speed=speed, accel=accel)
    robot.check_ok()
    reached = np.empty_like(tcp_base)
    for i, pose in enumerate(tcp_base):
        try:
            reached[i] = robot.move_to(pose, speed, accel)
        except RobotFault as e:
            e.target_index, e.n_targets = i, len(tcp_base)
            raise
        if on_reached is not None:
            on_reached(i, reached[i])
    return reached


def _rotation_angle_deg(rv_a: Any, rv_b: Any) -> float:
    Ra, Rb = rotvec_to_matrix(np.asarray(rv_a, float)), rotvec_to_matrix(np.asarray(rv_b, float))
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _checked_motion(envelope: SafetyEnvelope, speed: float, accel: float) -> tuple[float, float]:
    """A robot's default speed and acceleration, refused if they break the envelope's caps."""
    v = envelope.check_motion(speed, accel)
    if v:
        raise EnvelopeError(v, 1, "robot settings")
    return float(speed), float(accel)


class URRobot:
    """Universal Robots arm over ur-rtde (``rtde_control`` / ``rtde_receive``).

    ``control_factory(host)`` / ``receive_factory(host)`` build the two interfaces (default:
    ``rtde_control.RTDEControlInterface`` / ``rtde_receive.RTDEReceiveInterface``, imported on
    :meth:`connect`). Moves are blocking ``moveL(pose, speed, acceleration)``; the reached
    pose is read back (``getActualTCPPose``) and must be within ``pos_tol_m`` and
    ``angle_tol_deg`` of the target. On a lost connection, ``reconnect()`` is tried up to
    ``reconnect_attempts`` times (``reconnect_delay_s`` apart) before :class:`ConnectionLost`;
    a move interrupted by a lost connection is sent again after a successful reconnect (the
    target is absolute and the arm stopped on the straight line towards it).
    """

    def __init__(self, host: str, geometry: RobotGeometry, envelope: SafetyEnvelope, speed: float = 0.05,
                 accel: float = 0.3, control_factory: Callable[[str], Any] | None = None,
                 receive_factory: Callable[[str], Any] | None = None, reconnect_attempts: int = 3, *,
                 reconnect_delay_s: float = 1.0, pos_tol_m: float = 5e-4, angle_tol_deg: float = 0.5,
                 stop_accel: float = 10.0, sleep: Callable[[float], Any] = time.sleep):
        self.host = host
        self.geometry = geometry
        self.envelope = envelope
        self.speed, self.accel = _checked_motion(envelope, speed, accel)
        self._control_factory = control_factory
        self._receive_factory = receive_factory
        self.reconnect_attempts = int(reconnect_attempts)
        self.reconnect_delay_s = float(reconnect_delay_s)
        self.pos_tol_m = float(pos_tol_m)
        self.angle_tol_deg = float(angle_tol_deg)
        self.stop_accel = float(stop_accel)
        self._sleep = sleep
        self._ctrl: Any = None
        self._recv: Any = None
        self.reconnects = 0  # successful reconnections so far

    # connection -----------------------------------------------------------------------
    def connect(self) -> None:
        if self._ctrl is not None:
            return
        cf, rf = self._control_factory, self._receive_factory
        if cf is None:
            import rtde_control

            cf = rtde_control.RTDEControlInterface
        if rf is None:
            import rtde_receive

            rf = rtde_receive.RTDEReceiveInterface
        try:
            self._recv = rf(self.host)
            self._ctrl = cf(self.host)
        except RuntimeError as e:
            self._close_quietly()
            raise ConnectionLost(f"cannot connect to the UR controller at {self.host}: {_one_line(e)}",
                                 "check the address, that the arm is powered on and in remote control "
                                 "mode, and that no other program holds the RTDE interface") from e

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require(self) -> None:
        if self._ctrl is None or self._recv is None:
            raise RobotFault(f"UR robot at {self.host} is not connected", "call connect() first")

    def _connected(self) -> bool:
        try:
            return bool(self._ctrl.isConnected()) and bool(self._recv.isConnected())
        except RuntimeError:
            return False

    def _reconnect(self, cause: BaseException | None = None) -> None:
        last: BaseException | None = cause
        for attempt in range(self.reconnect_attempts):
            try:
                for iface in (self._recv, self._ctrl):
                    if not iface.isConnected():
                        if iface.reconnect() is False:
                            raise RuntimeError("reconnect() returned False")
                if self._connected():
                    self.reconnects += 1
                    return
            except RuntimeError as e:
                last = e
            if attempt + 1 < self.reconnect_attempts:
                self._sleep(self.reconnect_delay_s)
        why = f" (last error: {_one_line(last)})" if last is not None else ""
        raise ConnectionLost(f"lost the connection to the UR controller at {self.host}; "
                             f"{self.reconnect_attempts} reconnect attempts failed{why}")

    def _ensure_connection(self) -> None:
        self._require()
        if not self._connected():
            self._reconnect()

    def _read(self, name: str) -> Any:
        """A receive-interface getter, reconnecting once if it fails for a lost connection."""
        self._ensure_connection()
        try:
            return getattr(self._recv, name)()
        except RuntimeError as e:
            if self._connected():
                raise RobotFault(f"{name}() failed: {_one_line(e)}") from e
            self._reconnect(e)
            return getattr(self._recv, name)()

    # state ----------------------------------------------------------------------------
    def check_ok(self) -> None:
        """Raise ProtectiveStop / EmergencyStop / RobotFault for a non-normal safety mode, or
        ConnectionLost when the connection cannot be restored."""
        protective = bool(self._read("isProtectiveStopped"))
        emergency = bool(self._read("isEmergencyStopped"))
        mode = int(self._read("getSafetyMode"))
        name = SAFETY_MODES.get(mode, "unknown")
        if protective or mode == _MODE_PROTECTIVE:
            raise ProtectiveStop(f"the UR arm is in a protective stop (safety mode {mode} {name})")
        if emergency or mode in _MODES_EMERGENCY:
            raise EmergencyStop(f"the UR arm is emergency-stopped (safety mode {mode} {name})")
        if mode not in _MODES_OK:
            raise RobotFault(f"the UR arm is not ready: safety mode {mode} {name}")

    def actual_tcp_pose(self) -> np.ndarray:
        pose = np.asarray(self._read("getActualTCPPose"), dtype=float)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise RobotFault(f"getActualTCPPose() returned {pose.tolist()!r}, not a pose",
                             "the RTDE data stream is not running: reconnect and resume the run")
        return pose

    # motion ---------------------------------------------------------------------------
    def move_to(self, tcp_base_pose6: Any, speed: float | None = None, accel: float | None = None) -> np.ndarray:
        speed = self.speed if speed is None else float(speed)
        accel = self.accel if accel is None else float(accel)
        pose = _check_move(tcp_base_pose6, speed, accel, self.geometry, self.envelope)
        self.check_ok()
        target = [float(x) for x in pose]
        ok = self._send_moveL(target, speed, accel)
        if not ok:
            self.check_ok()  # a protective/emergency stop explains a refused move
            raise MoveFailed(f"moveL to {_fmt_pose(pose)} returned False with the arm in a normal safety "
                             "mode (the ur-rtde control script stopped, or the move timed out)")
        reached = self.actual_tcp_pose()
        dpos = float(np.linalg.norm(reached[:3] - pose[:3]))
        dang = _rotation_angle_deg(reached[3:], pose[3:])
        if dpos > self.pos_tol_m or dang > self.angle_tol_deg:
            raise PoseMismatch(f"reached pose is {dpos * 1e3:.2f} mm / {dang:.2f}° from the target "
                               f"(tolerance {self.pos_tol_m * 1e3:.2f} mm / {self.angle_tol_deg:.2f}°)")
        return reached

    def _send_moveL(self, target: list[float], speed: float, accel: float) -> bool:
        for attempt in (0, 1):
            try:
                return bool(self._ctrl.moveL(target, speed, accel))
            except KeyboardInterrupt:
                self.stop()
                raise
            except RuntimeError as e:
                if self._connected():
                    raise MoveFailed(f"moveL to {_fmt_pose(target)} raised: {_one_line(e)}") from e
                if attempt:
                    raise ConnectionLost(f"lost the connection to the UR controller at {self.host} "
                                         "again while resending the move") from e
                self._reconnect(e)
                self.check_ok()
        raise AssertionError("unreachable")

    def stop(self) -> None:
        """stopL (decelerate at ``stop_accel``); stopScript if that fails. Never raises."""
        if self._ctrl is None:
            return
        try:
            self._ctrl.stopL(self.stop_accel)
            return
        except Exception:
            pass
        try:
            self._ctrl.stopScript()
        except Exception:
            pass

    def close(self) -> None:
        """Stop the control script and disconnect both interfaces. Idempotent."""
        if self._ctrl is not None:
            try:
                self._ctrl.stopScript()
            except Exception:
                pass
        self._close_quietly()

    def _close_quietly(self) -> None:
        for iface in (self._ctrl, self._recv):
            if iface is not None:
                try:
                    iface.disconnect()
                except Exception:
                    pass
        self._ctrl = self._recv = None


def _one_line(e: BaseException | None) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _fmt_pose(p: Any) -> str:
    p = np.asarray(p, dtype=float)
    return "[" + ", ".join(f"{x:.4f}" for x in p) + "]"


class SimRobot:
    """A simulated arm with the :class:`Robot` interface, for the simulated bench and tests.

    Moves are instant; :attr:`sim_time_s` advances by the duration of a trapezoidal-speed
    linear move (distance of the TCP origin, ``speed``, ``accel``). The reached pose is the
    target plus Gaussian position noise of ``repeatability_m`` per axis (and, optionally,
    ``angular_repeatability_rad`` per rotation-vector axis). After each move the plant, if
    given, receives the pose actually reached: ``plant.set_body_pose_array(R, t)`` (the magnet
    frame of :attr:`RobotGeometry.magnet_in_tcp`, in the array frame) when it has that method,
    else ``plant.set_magnet_pose_array(pose6)``.

    Fault injection (0-based move index, counting move_to calls that started a motion):
    ``protective_stop_at_move=k`` / ``connection_lost_at_move=k`` stop the arm halfway on move
    k and raise ProtectiveStop / ConnectionLost; the fault then stays (every call raises it)
    until :meth:`reset_faults`, as a real arm waits for the operator.
    """

    def __init__(self, geometry: RobotGeometry, envelope: SafetyEnvelope, plant: Any = None,
                 repeatability_m: float = 3e-5, seed: int = 0, *, speed: float = 0.05, accel: float = 0.3,
                 angular_repeatability_rad: float = 0.0, start_tcp_base: Any = None,
                 protective_stop_at_move: int | None = None, connection_lost_at_move: int | None = None):
        self.geometry = geometry
        self.envelope = envelope
        self.plant = plant
        self.repeatability_m = float(repeatability_m)
        self.angular_repeatability_rad = float(angular_repeatability_rad)
        self.speed, self.accel = _checked_motion(envelope, speed, accel)
        self.protective_stop_at_move = protective_stop_at_move
        self.connection_lost_at_move = connection_lost_at_move
        self._rng = np.random.default_rng(seed)
        if start_tcp_base is None:
            start_tcp_base = self._home()
        self._pose = np.asarray(start_tcp_base, dtype=float).reshape(6).copy()
        self.sim_time_s = 0.0
        self.n_moves = 0
        self.commanded: list[np.ndarray] = []  # every target a motion was started for
        self.connected = False
        self._fault: RobotFault | None = None
        self.stops = 0

    def _home(self) -> np.ndarray:
        """Magnet above the box centre at the box top, tool pointing straight down."""
        env = self.envelope
        down = np.diag([1.0, -1.0, -1.0])
        target = np.concatenate([[np.mean(env.x_m), np.mean(env.y_m), env.z_m[1]],
                                 down @ self.geometry.magnet_axis_tcp])
        return to_base(tcp_for_magnet(target, self.geometry), self.geometry).to_pose6()

    @staticmethod
    def move_time_s(distance_m: float, speed: float, accel: float) -> float:
        """Duration of a rest-to-rest move with a trapezoidal (or triangular) speed profile."""
        d = abs(float(distance_m))
        if d >= speed * speed / accel:
            return d / speed + speed / accel
        return 2.0 * math.sqrt(d / accel)

    def connect(self) -> None:
        if isinstance(self._fault, ConnectionLost):
            raise self._fault
        self.connected = True

    def check_ok(self) -> None:
        if self._fault is not None:
            raise self._fault
        if not self.connected:
            raise RobotFault("SimRobot is not connected", "call connect() first")

    def actual_tcp_pose(self) -> np.ndarray:
        self.check_ok()
        return self._pose.copy()

    def magnet_pose_array(self) -> np.ndarray:
        """The magnet pose (array frame) the arm holds now (no fault check)."""
        return magnet_pose_for_tcp(to_array(self._pose, self.geometry), self.geometry)

    def move_to(self, tcp_base_pose6: Any, speed: float | None = None, accel: float | None = None) -> np.ndarray:
        speed = self.speed if speed is None else float(speed)
        accel = self.accel if accel is None else float(accel)
        target = _check_move(tcp_base_pose6, speed, accel, self.geometry, self.envelope)
        self.check_ok()
        k = self.n_moves
        self.n_moves += 1
        self.commanded.append(target.copy())
        start = self._pose
        duration = self.move_time_s(np.linalg.norm(target[:3] - start[:3]), speed, accel)
        if k == self.protective_stop_at_move or k == self.connection_lost_at_move:
            self._pose = _halfway(start, target)
            self.sim_time_s += duration / 2.0
            self._inform_plant()
            if k == self.protective_stop_at_move:
                self._fault = ProtectiveStop(f"simulated protective stop on move {k}")
            else:
                self._fault = ConnectionLost(f"simulated loss of connection on move {k}")
                self.connected = False
            raise self._fault
        reached = target.copy()
        if self.repeatability_m > 0:
            reached[:3] += self._rng.normal(0.0, self.repeatability_m, 3)
        if self.angular_repeatability_rad > 0:
            dR = rotvec_to_matrix(self._rng.normal(0.0, self.angular_repeatability_rad, 3))
            reached[3:] = matrix_to_rotvec(dR @ rotvec_to_matrix(target[3:]))
        self._pose = reached
        self.sim_time_s += duration
        self._inform_plant()
        return reached.copy()

    def _inform_plant(self) -> None:
        """Tell the plant where the tool is: the full body pose (TCP ∘ magnet frame) when it
        takes one, so the roll about the magnet axis is known too; else the magnet pose."""
        if self.plant is None:
            return
        if hasattr(self.plant, "set_body_pose_array"):
            body = to_array(self._pose, self.geometry) @ self.geometry.magnet_in_tcp
            self.plant.set_body_pose_array(body.R, body.t)
        else:
            self.plant.set_magnet_pose_array(self.magnet_pose_array())

    def reset_faults(self) -> None:
        """The operator cleared the fault (and the connection is back)."""
        self._fault = None
        self.connected = True

    def stop(self) -> None:
        self.stops += 1

    def close(self) -> None:
        self.connected = False


def _halfway(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    Ra, Rb = rotvec_to_matrix(a[3:]), rotvec_to_matrix(b[3:])
    R = Ra @ rotvec_to_matrix(0.5 * matrix_to_rotvec(Ra.T @ Rb))
    return np.concatenate([(a[:3] + b[:3]) / 2.0, matrix_to_rotvec(R)])
