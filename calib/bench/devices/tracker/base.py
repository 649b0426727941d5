"""The neutral record of a tracked rigid body, the tracker errors and protocol, burst averaging.

An optical tracker (the paper's NOKOV Mars 2H, +/-0.15 mm, 380 fps) reports the pose of a
rigid body (a marker tree) fixed to the magnet holder that the robot carries over the array.
Every adapter normalises its vendor's units, quaternion order and validity signal into
:class:`RigidBodySample` (tracker-frame position in metres, unit quaternion **scalar-first**
``(w, x, y, z)``, validity, timestamps, marker residual) and implements :class:`Tracker`.
Failures raise :class:`TrackerError` (one line) or its subclass :class:`TrackerLost`.
See ``docs/tracker.md``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from calib.config.devices import integer, number
from calib.messages import one_line
from pirnet.pose import quat_angle, quat_canonical, quat_conj, quat_mul, quat_to_matrix

DEFAULT_LOST_AFTER_S = 0.5


class TrackerError(Exception):
    """A tracker that cannot deliver what was asked; the message is one line (``tracker: ...``)."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


class TrackerLost(TrackerError):
    """The rigid body is not (or no longer) tracked: occluded, lost, or never defined.

    ``body_id`` names the body; ``age_s`` is how long it has not been seen (None if unknown).
    """

    def __init__(self, message: str, *, body_id: str | None = None, age_s: float | None = None):
        super().__init__(message)
        self.body_id = body_id
        self.age_s = age_s


def lost_error(body_id: str, age_s: float) -> TrackerLost:
    return TrackerLost(
        f"tracker: body {body_id!r} not seen for {age_s:.2f} s "
        "(occluded or not defined in the tracking software)",
        body_id=body_id,
        age_s=age_s,
    )


_NAN3 = (math.nan,) * 3
_NAN4 = (math.nan,) * 4


def _frozen_array(x: Any, n: int, name: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64).reshape(-1) if np.ndim(x) else None
    if a is None or a.shape != (n,):
        raise ValueError(f"RigidBodySample.{name}: expected {n} numbers, got {np.shape(x)}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class RigidBodySample:
    """One tracked rigid-body pose, normalised to SI and scalar-first quaternions.

    * ``host_time`` -- seconds, ``time.monotonic()`` on this computer when the sample arrived.
    * ``system_time`` -- seconds on the tracking system's own clock, or None if it gives none.
    * ``frame`` -- the system's frame counter, or None.
    * ``body_id`` -- the rigid body's name as defined in the tracking software.
    * ``position_m`` -- (3,) body origin in the **tracker frame**, metres.
    * ``quat_wxyz`` -- (4,) unit quaternion, scalar first, body -> tracker rotation
      (``R(q) @ v_body`` is ``v`` in tracker axes).
    * ``valid`` -- False when the system reports the body occluded/lost; the adapters then set
      position and quaternion to NaN.
    * ``residual_m`` -- the system's marker fit error in metres when it reports one, else None.

    Arrays are read-only; equality is identity (compare fields explicitly).
    """

    host_time: float
    system_time: float | None
    frame: int | None
    body_id: str
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    valid: bool
    residual_m: float | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "host_time", float(self.host_time))
        set_(self, "system_time", None if self.system_time is None else float(self.system_time))
        set_(self, "frame", None if self.frame is None else int(self.frame))
        if not isinstance(self.body_id, str) or not self.body_id:
            raise ValueError(f"RigidBodySample.body_id: expected a non-empty str, got {self.body_id!r}")
        set_(self, "position_m", _frozen_array(self.position_m, 3, "position_m"))
        set_(self, "quat_wxyz", _frozen_array(self.quat_wxyz, 4, "quat_wxyz"))
        set_(self, "valid", bool(self.valid))
        set_(self, "residual_m", None if self.residual_m is None else float(self.residual_m))

    def point_tracker(self, offset_body_m: Any) -> np.ndarray:
        """Tracker-frame position of a point fixed in the body (e.g. a probe tip), metres."""
        return self.position_m + quat_to_matrix(self.quat_wxyz) @ np.asarray(offset_body_m, float)


def invalid_sample(body_id, host_time, system_time, frame, residual_m=None) -> RigidBodySample:
    """The record of an occluded/lost body: pose NaN, ``valid=False``."""
    return RigidBodySample(host_time, system_time, frame, body_id, _NAN3, _NAN4, False, residual_m)


def finite_float(x: Any) -> float | None:
    """A vendor field as a finite float, or None (missing, not a number, NaN or inf)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class PoseAverage(NamedTuple):
    """Result of :func:`average_pose` (unpacks as 4 values)."""

    position_m: np.ndarray  # (3,) mean position, tracker frame
    quat_wxyz: np.ndarray  # (4,) mean rotation (Markley), w >= 0
    position_std_m: np.ndarray  # (3,) per-axis sample std (ddof=1)
    angle_std_rad: float  # sqrt(sum theta_i^2 / (n - 1)), theta_i = angle of q_mean^-1 q_i


def average_pose(samples: Iterable[RigidBodySample]) -> PoseAverage:
    """Mean pose of the valid samples of a burst.

    Position: arithmetic mean and per-axis standard deviation (ddof=1). Rotation: the
    eigenvector of the largest eigenvalue of ``M = sum q_i q_i^T`` (Markley et al. 2007), which
    is invariant to the sign of each ``q_i`` (``q`` and ``-q`` are the same rotation); returned
    with ``w >= 0``. ``angle_std_rad`` is the RMS rotation angle from the mean (ddof=1), which
    for per-axis rotation noise sigma is about ``sigma * sqrt(3)``. With one sample both
    spreads are 0. Raises ValueError for no samples, TrackerLost when none is valid.
    """
    samples = list(samples)
    if not samples:
        raise ValueError("average_pose: no samples")
    good = [s for s in samples if s.valid]
    if not good:
        ids = sorted({s.body_id for s in samples})
        raise TrackerLost(
            f"tracker: no valid sample among {len(samples)} of body {', '.join(map(repr, ids))} "
            "(occluded during the window)",
            body_id=ids[0] if len(ids) == 1 else None,
        )
    P = np.stack([s.position_m for s in good])
    Qs = np.stack([s.quat_wxyz for s in good])
    Qs = Qs / np.linalg.norm(Qs, axis=1, keepdims=True)
    n = len(good)
    mean_p = P.mean(axis=0)
    _, vecs = np.linalg.eigh(Qs.T @ Qs)
    q = quat_canonical(vecs[:, -1] / np.linalg.norm(vecs[:, -1]))
    if n > 1:
        std_p = P.std(axis=0, ddof=1)
        theta = quat_angle(quat_mul(quat_conj(q), Qs))
        ang = float(np.sqrt(np.sum(theta**2) / (n - 1)))
    else:
        std_p, ang = np.zeros(3), 0.0
    return PoseAverage(mean_p, q, std_p, ang)


@runtime_checkable
class Tracker(Protocol):
    """What every ground-truth source implements.

    * ``connect()`` -- open the connection / start streaming (idempotent).
    * ``latest(body_id)`` -- the most recent **valid** sample; TrackerLost if the body has not
      been seen valid for ``lost_after_s`` (occluded, or not defined in the tracking software).
    * ``read_window(body_id, duration_s=None, n=None)`` -- the samples (valid or not) received
      from now on, over ``duration_s`` seconds or until ``n`` have arrived; give exactly one.
    * ``close()`` -- stop and release (idempotent).
    """

    def connect(self) -> None: ...

    def latest(self, body_id: str) -> RigidBodySample: ...

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]: ...

    def close(self) -> None: ...


def check_window_args(duration_s, n, max_n: int | None = None) -> None:
    if (duration_s is None) == (n is None):
        raise ValueError("read_window: give exactly one of duration_s or n")
    if n is not None:
        integer(n, "read_window: n", lo=1)
        if max_n is not None and n > max_n:
            raise ValueError(f"read_window: n={n} exceeds the buffer of {max_n} samples")
    if duration_s is not None:
        number(duration_s, "read_window: duration_s", above=0.0)


class TrackerBase:
    """Context-manager plumbing and the connected flag."""

    system = "tracker"

    def __init__(self) -> None:
        self._connected = False

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_body(self, body_id: str) -> None:
        """Adapters override: raise TrackerError at once for a body the system does not define."""

    def _require(self, body_id: str) -> None:
        """Before a read: connected, and the body defined."""
        if not self._connected:
            raise TrackerError(f"tracker: {self.system} not connected (call connect() first)")
        self._check_body(body_id)
