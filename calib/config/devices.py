"""The device tables of a bench config: robot geometry, safety envelope, tracker registration.

Each is a frozen dataclass of validated SI numbers built by ``from_dict`` from its TOML table
(``[robot]``, ``[robot.envelope]``, ``[tracker]``); a problem is a ``ValueError`` whose
message starts with the dotted key, e.g. ``robot.magnet_axis_tcp: not a unit vector (norm
0.98)``. The drivers (``calib.bench.devices``) import these types; nothing here imports a
driver. Frames: ``docs/robot.md``, ``docs/tracker.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pirnet.pose import axis_to_quat, quat_to_matrix
from pirnet.rigid import Transform

#: Orthonormality of a configured rotation (max |R^T R - I|), the unit norm of the robot's
#: magnet axis, and of a plan's target axes.
RIGID_TOL = 1e-6
#: Hand-written tracker quaternions and axes (and recorded quaternions): |norm - 1| allowed
#: before normalising.
UNIT_TOL = 1e-3


# --------------------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------------------


def _reject_non_numbers(value: Any, where: str) -> None:
    """bool is an int and "1" converts: both are typos in a config, not numbers."""
    flat = value if isinstance(value, (list, tuple)) else [value]
    for v in flat:
        if isinstance(v, (list, tuple)):
            _reject_non_numbers(v, where)
        elif isinstance(v, (bool, np.bool_, str, bytes)):
            raise ValueError(f"{where}: expected numbers, got {value!r}")


def _numbers(value: Any, where: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Finite float array of the given shape from a config value; ValueError naming ``where``."""
    _reject_non_numbers(value, where)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected numbers, got {value!r}") from None
    if shape is not None and arr.shape != shape:
        want = "a number" if shape == () else " x ".join(map(str, shape)) + " numbers"
        raise ValueError(f"{where}: expected {want}, got shape {arr.shape} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: not finite ({value!r})")
    return arr


def number(value: Any, where: str, *, lo: float | None = None, hi: float | None = None,
           above: float | None = None) -> float:
    """One finite number (not a bool), within ``[lo, hi]`` (either bound optional) and
    ``> above`` when given; ValueError naming ``where``. Config values and device settings."""
    v = float(_numbers(value, where, ()))
    if above is not None and not v > above:
        raise ValueError(f"{where}: must be > {above:g}, got {v:g}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rule = f">= {lo:g}" if hi is None else f"<= {hi:g}" if lo is None else f"in [{lo:g}, {hi:g}]"
        raise ValueError(f"{where}: must be {rule}, got {v:g}")
    return v


def integer(value: Any, where: str, *, lo: int | None = None) -> int:
    """An int (not a bool, not a float), ``>= lo`` when given; ValueError naming ``where``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{where}: expected an integer, got {value!r}")
    if lo is not None and value < lo:
        raise ValueError(f"{where}: must be >= {lo}, got {value}")
    return int(value)


def _pair(value: Any, where: str) -> tuple[float, float]:
    lo, hi = (float(x) for x in _numbers(value, where, (2,)))
    if not lo < hi:
        raise ValueError(f"{where}: lower bound {lo} must be below upper bound {hi}")
    return lo, hi


def _unit(value: Any, where: str, n: int, tol: float) -> np.ndarray:
    a = _numbers(value, where, (n,))
    norm = float(np.linalg.norm(a))
    if abs(norm - 1.0) > tol:
        raise ValueError(f"{where}: not a unit vector (norm {norm:.6g}, allowed 1 ± {tol:g})")
    return a / norm


def _rotation(R: np.ndarray, where: str, what: str = "") -> np.ndarray:
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > RIGID_TOL:
        raise ValueError(f"{where}: {what}not a rotation (max |R^T R - I| = {err:.3g}, allowed {RIGID_TOL:g})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{where}: {what}not a rotation (determinant -1: a reflection)")
    return R


def _table(value: Any, where: str, allowed: set[str] | None = None, required: tuple[str, ...] = ()) -> Mapping:
    """A sub-table: a mapping; with ``allowed``, unknown keys are refused (a misspelt optional
    key must not silently vanish); ``required`` keys must be present."""
    if not isinstance(value, Mapping):
        raise ValueError(f"{where}: expected a table, got {type(value).__name__}")
    if allowed is not None:
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise ValueError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(allowed))})")
    for key in required:
        if key not in value:
            raise ValueError(f"{where}.{key}: missing")
    return value


def _parse_transform(value: Any, where: str) -> Transform:
    """A UR pose vector ``[x, y, z, rx, ry, rz]`` (m, rad) or a 4x4 homogeneous matrix,
    validated as rigid (last row ``[0, 0, 0, 1]``, rotation block within :data:`RIGID_TOL`)."""
    _reject_non_numbers(value, where)
    try:
        shape = np.asarray(value, dtype=float).shape
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a UR pose vector [x, y, z, rx, ry, rz] "
                         f"or a 4x4 matrix, got {value!r}") from None
    if shape == (6,):
        return Transform.from_pose6(_numbers(value, where, (6,)))
    if shape == (4, 4):
        M = _numbers(value, where, (4, 4))
        if np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > RIGID_TOL:
            raise ValueError(f"{where}: last row of the 4x4 matrix must be [0, 0, 0, 1], got {M[3].tolist()}")
        return Transform(_rotation(M[:3, :3], where, "the 3x3 block is "), M[:3, 3])
    raise ValueError(f"{where}: expected a UR pose vector [x, y, z, rx, ry, rz] (6 numbers) "
                     f"or a 4x4 matrix, got shape {shape}")


# --------------------------------------------------------------------------------------
# [robot]: where the array is for the robot, where the magnet is on the tool
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RobotGeometry:
    """Where the array is for the robot, and where the magnet is on the tool.

    ``base_to_array`` maps UR base coordinates to array coordinates. ``magnet_offset_tcp``
    (m) is the magnet centre and ``magnet_axis_tcp`` (unit within :data:`RIGID_TOL`) its
    magnetisation axis (towards the north pole), both in the TCP frame (the TCP as
    configured on the robot controller).
    """

    base_to_array: Transform
    magnet_offset_tcp: np.ndarray
    magnet_axis_tcp: np.ndarray

    def __post_init__(self):
        if not isinstance(self.base_to_array, Transform):
            raise ValueError("base_to_array: expected a Transform")
        off = _numbers(self.magnet_offset_tcp, "magnet_offset_tcp_m", (3,))
        ax = _unit(self.magnet_axis_tcp, "magnet_axis_tcp", 3, RIGID_TOL)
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
        return Transform(quat_to_matrix(axis_to_quat(self.magnet_axis_tcp)), self.magnet_offset_tcp)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "robot") -> RobotGeometry:
        """From the bench config's ``[robot]`` table.

        Keys (other keys of the table, e.g. ``host``, are ignored here):

        * exactly one of ``base_to_array`` (maps base coordinates to array coordinates) or
          ``array_in_base`` (the array frame's pose in the base frame, e.g. as measured with a
          plane/feature on the pendant; the inverse), each a UR pose vector
          ``[x, y, z, rx, ry, rz]`` (m, rad) or a 4x4 homogeneous matrix;
        * ``magnet_offset_tcp_m``: 3 numbers, magnet centre in the TCP frame (m);
        * ``magnet_axis_tcp``: 3 numbers, unit magnetisation axis in the TCP frame.
        """
        _table(d, where)
        has_b2a, has_aib = "base_to_array" in d, "array_in_base" in d
        if has_b2a and has_aib:
            raise ValueError(f"{where}.base_to_array: give either base_to_array or array_in_base, not both")
        if not (has_b2a or has_aib):
            raise ValueError(f"{where}.base_to_array: missing (or give {where}.array_in_base)")
        if has_b2a:
            b2a = _parse_transform(d["base_to_array"], f"{where}.base_to_array")
        else:
            b2a = _parse_transform(d["array_in_base"], f"{where}.array_in_base").inverse()
        _table(d, where, required=("magnet_offset_tcp_m", "magnet_axis_tcp"))
        try:
            return cls(b2a, d["magnet_offset_tcp_m"], d["magnet_axis_tcp"])
        except ValueError as e:
            raise ValueError(f"{where}.{e}") from None


# --------------------------------------------------------------------------------------
# [robot.envelope]: the limits every robot target is checked against
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SafetyEnvelope:
    """Limits every target is checked against, in the array frame (SI units).

    * ``x_m``, ``y_m``, ``z_m``: ``(lo, hi)`` box for the **magnet centre**;
    * ``min_clearance_m``: minimum height above the array plane z = 0 of the magnet centre
      *and* of the TCP (also checked along each straight move of a plan, for the magnet);
    * ``max_tilt_deg``: maximum angle between the TCP z-axis and the array's -z;
    * ``max_speed_m_s``, ``max_accel_m_s2``: optional caps on the moveL tool speed/acceleration.

    The checks themselves are the robot's (``calib.bench.devices.robot.envelope``).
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
        object.__setattr__(self, "min_clearance_m", number(self.min_clearance_m, "min_clearance_m", lo=0.0))
        object.__setattr__(self, "max_tilt_deg", number(self.max_tilt_deg, "max_tilt_deg", lo=0.0, hi=180.0))
        for name in ("max_speed_m_s", "max_accel_m_s2"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, number(getattr(self, name), name, above=0.0))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "robot.envelope") -> SafetyEnvelope:
        """From the config table ``[robot.envelope]`` (keys as the field names; the two caps
        optional). Unknown keys are refused: a misspelt optional limit must not silently
        disappear."""
        _table(d, where, set(cls._KEYS), cls._KEYS[:5])
        try:
            return cls(**{k: d[k] for k in cls._KEYS if k in d})
        except ValueError as e:
            raise ValueError(f"{where}.{e}") from None


# --------------------------------------------------------------------------------------
# [tracker]: tracker frame -> array frame, and the magnet in the tracked body
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Registration:
    """How tracked rigid-body poses become magnet poses in the array frame.

    * ``tracker_to_array`` -- ``p_array = R p_tracker + t`` (fit it with
      :func:`pirnet.rigid.fit_rigid` from probed points).
    * ``magnet_offset_body_m`` -- magnet centre in the rigid body's frame, metres.
    * ``magnet_axis_body`` -- magnetisation axis (towards N) in the body frame; normalised.

    Sample-level use (validity, bursts) is the tracker's
    (``calib.bench.devices.tracker.registration``).
    """

    tracker_to_array: Transform
    magnet_offset_body_m: np.ndarray
    magnet_axis_body: np.ndarray

    def __post_init__(self) -> None:
        off = np.array(self.magnet_offset_body_m, dtype=np.float64).reshape(-1)
        ax = np.array(self.magnet_axis_body, dtype=np.float64).reshape(-1)
        if off.shape != (3,) or ax.shape != (3,):
            raise ValueError("Registration: magnet offset and axis must have 3 components")
        n = np.linalg.norm(ax)
        if not n > 0:
            raise ValueError("Registration: magnet_axis_body must be non-zero")
        ax = ax / n
        off.flags.writeable = False
        ax.flags.writeable = False
        object.__setattr__(self, "magnet_offset_body_m", off)
        object.__setattr__(self, "magnet_axis_body", ax)

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "tracker") -> Registration:
        """Build from the bench config ``[tracker]`` table (see docs/tracker.md).

        Reads only the sub-tables ``tracker_to_array`` (``translation_m`` and exactly one of
        ``quat_wxyz`` / ``rotation_matrix``) and ``body_to_magnet`` (``offset_m``, ``axis``),
        refusing unknown keys in them; other keys of ``[tracker]`` belong to the adapter.
        """
        _table(d, where, required=("tracker_to_array", "body_to_magnet"))
        w_t = f"{where}.tracker_to_array"
        t2a = _table(d["tracker_to_array"], w_t, {"translation_m", "quat_wxyz", "rotation_matrix"},
                     ("translation_m",))
        t = _numbers(t2a["translation_m"], f"{w_t}.translation_m", (3,))
        has_q, has_m = "quat_wxyz" in t2a, "rotation_matrix" in t2a
        if has_q == has_m:
            raise ValueError(f"{w_t}: give exactly one of quat_wxyz (scalar first) or rotation_matrix")
        if has_q:
            R = quat_to_matrix(_unit(t2a["quat_wxyz"], f"{w_t}.quat_wxyz", 4, UNIT_TOL))
        else:
            key = f"{w_t}.rotation_matrix"
            R = _rotation(_numbers(t2a["rotation_matrix"], key, (3, 3)), key)
        w_b = f"{where}.body_to_magnet"
        b2m = _table(d["body_to_magnet"], w_b, {"offset_m", "axis"}, ("offset_m", "axis"))
        off = _numbers(b2m["offset_m"], f"{w_b}.offset_m", (3,))
        ax = _unit(b2m["axis"], f"{w_b}.axis", 3, UNIT_TOL)
        return cls(Transform(R, t), off, ax)

    def to_dict(self) -> dict:
        """The ``tracker_to_array`` / ``body_to_magnet`` tables, round-tripping :meth:`from_dict`."""
        return {
            "tracker_to_array": {
                "translation_m": [float(x) for x in self.tracker_to_array.t],
                "quat_wxyz": [float(x) for x in self.tracker_to_array.quat_wxyz],
            },
            "body_to_magnet": {
                "offset_m": [float(x) for x in self.magnet_offset_body_m],
                "axis": [float(x) for x in self.magnet_axis_body],
            },
        }

    def magnet_pose_from(self, position_m: Any, quat_wxyz: Any) -> np.ndarray:
        """5-DoF pose ``(x, y, z, ux, uy, uz)`` (array frame) from a tracker-frame body pose.

        Vectorised: ``position_m (..., 3)``, ``quat_wxyz (..., 4)`` give ``(..., 6)``.
        """
        p = np.asarray(position_m, float)
        Rb = quat_to_matrix(np.asarray(quat_wxyz, float))  # body -> tracker
        centre_tracker = p + np.einsum("...ij,j->...i", Rb, self.magnet_offset_body_m)
        axis_tracker = np.einsum("...ij,j->...i", Rb, self.magnet_axis_body)
        centre = self.tracker_to_array.apply(centre_tracker)
        axis = self.tracker_to_array.apply_vector(axis_tracker)
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        return np.concatenate([centre, axis], axis=-1)
