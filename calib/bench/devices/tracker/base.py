"""Optical motion-capture ground truth: rigid-body samples, registration, trackers.

An optical tracker (the paper's NOKOV Mars 2H, +/-0.15 mm, 380 fps) reports the pose of a
rigid body (a marker tree) fixed to the magnet holder that the robot carries over the array.
This module turns that into 5-DoF magnet poses in the **array frame** (docs/conventions.md):

* :class:`RigidBodySample` -- one neutral record: tracker-frame position in metres, unit
  quaternion **scalar-first** ``(w, x, y, z)``, validity, timestamps, marker residual.
* :class:`Registration` -- ``tracker_to_array`` (rigid transform, ``p_array = R p_tracker + t``)
  and ``body_to_magnet`` (magnet centre offset and magnetisation axis in the body frame);
  :meth:`Registration.magnet_pose_array` gives ``(x, y, z, ux, uy, uz)``. Built from the bench
  config ``[tracker]`` table by :meth:`Registration.from_dict`. :func:`fit_tracker_to_array`
  registers the array from probed points (Kabsch, no scale).
* :class:`Tracker` -- the protocol every source implements: ``connect()``, ``latest(body)``,
  ``read_window(body, duration_s=... | n=...)``, ``close()``. Failures raise
  :class:`TrackerError` (one line) or its subclass :class:`TrackerLost`.
* Adapters: :class:`NokovTracker` (vendor SDK ``nokov.nokovsdk``, shipped with XINGYING, not on
  PyPI), :class:`QualisysTracker` (``qtm-rt`` from PyPI, asyncio), :class:`SimTracker` (a
  simulated plant plus noise and fault injection), :class:`ReplayTracker` (a recorded CSV
  stream; :func:`record_csv` writes one). Each vendor's units/quaternion order/validity signal
  is normalised by a pure function (:func:`_nokov_to_sample`, :func:`_qtm_to_sample`).
* :func:`average_pose` -- mean of a burst (Markley eigenvector mean, sign-invariant).

scipy's ``Rotation`` is scalar-*last* by default; every call here passes ``scalar_first=True``.
See ``docs/tracker.md`` for the config table, the CSV format and the vendor assumptions.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import csv
import importlib
import math
import os
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from pirnet.rigid import Transform
from pirnet.pose import (
    matrix_to_quat,
    quat_conj,
    quat_mul,
    quat_to_matrix,
    rotvec_to_quat,
)

__all__ = [
    "RigidBodySample",
    "Transform",
    "Registration",
    "RigidFit",
    "fit_tracker_to_array",
    "PoseAverage",
    "average_pose",
    "Tracker",
    "TrackerError",
    "TrackerLost",
    "NokovTracker",
    "QualisysTracker",
    "SimTracker",
    "ReplayTracker",
    "record_csv",
    "read_csv",
    "CSV_COLUMNS",
    "NOKOV_SDK_MODULE",
    "QTM_RT_MODULE",
]

DEFAULT_LOST_AFTER_S = 0.5
DEFAULT_BUFFER_LEN = 8192  # ~21 s at 380 fps
UNIT_TOL = 1e-3  # hand-written config quaternions/axes: |norm - 1| allowed before normalising
ROTATION_TOL = 1e-6  # orthonormality of a configured rotation matrix

# --------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------


def _one_line(s: Any) -> str:
    return " ".join(str(s).split())


class TrackerError(Exception):
    """A tracker that cannot deliver what was asked; the message is one line (``tracker: ...``)."""

    def __init__(self, message: str) -> None:
        super().__init__(_one_line(message))


class TrackerLost(TrackerError):
    """The rigid body is not (or no longer) tracked: occluded, lost, or never defined.

    ``body_id`` names the body; ``age_s`` is how long it has not been seen (None if unknown).
    """

    def __init__(self, message: str, *, body_id: str | None = None, age_s: float | None = None):
        super().__init__(message)
        self.body_id = body_id
        self.age_s = age_s


def _lost(body_id: str, age_s: float) -> TrackerLost:
    return TrackerLost(
        f"tracker: body {body_id!r} not seen for {age_s:.2f} s "
        "(occluded or not defined in the tracking software)",
        body_id=body_id,
        age_s=age_s,
    )


# --------------------------------------------------------------------------------------
# the neutral record
# --------------------------------------------------------------------------------------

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


def _invalid_sample(body_id, host_time, system_time, frame, residual_m=None) -> RigidBodySample:
    return RigidBodySample(host_time, system_time, frame, body_id, _NAN3, _NAN4, False, residual_m)


# --------------------------------------------------------------------------------------
# rigid transforms, registration
# --------------------------------------------------------------------------------------


def _cfg_vector(table: Mapping, key: str, where: str, n: int) -> np.ndarray:
    full = f"{where}.{key}"
    if key not in table:
        raise ValueError(f"{full}: missing (expected {n} numbers)")
    v = table[key]
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence | np.ndarray):
        raise ValueError(f"{full}: expected a list of {n} numbers, got {v!r}")
    if len(v) != n or not all(isinstance(x, (int, float, np.integer, np.floating))
                              and not isinstance(x, bool) for x in v):
        raise ValueError(f"{full}: expected {n} numbers, got {list(v)!r}")
    a = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{full}: values must be finite, got {list(v)!r}")
    return a


def _cfg_unit(table: Mapping, key: str, where: str, n: int) -> np.ndarray:
    a = _cfg_vector(table, key, where, n)
    norm = float(np.linalg.norm(a))
    if abs(norm - 1.0) > UNIT_TOL:
        raise ValueError(f"{where}.{key}: must be a unit vector (norm {norm:.6g}, allowed 1 ± {UNIT_TOL:g})")
    return a / norm


def _cfg_table(d: Mapping, key: str, where: str, allowed: set[str]) -> Mapping:
    full = f"{where}.{key}"
    if key not in d:
        raise ValueError(f"{full}: missing table")
    t = d[key]
    if not isinstance(t, Mapping):
        raise ValueError(f"{full}: expected a table, got {type(t).__name__}")
    unknown = sorted(set(t) - allowed)
    if unknown:
        raise ValueError(f"{full}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})")
    return t


@dataclass(frozen=True, eq=False)
class Registration:
    """How tracked rigid-body poses become magnet poses in the array frame.

    * ``tracker_to_array`` -- ``p_array = R p_tracker + t`` (from :func:`fit_tracker_to_array`).
    * ``magnet_offset_body_m`` -- magnet centre in the rigid body's frame, metres.
    * ``magnet_axis_body`` -- unit magnetisation axis (towards N) in the body frame.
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

    # -- config ------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "tracker") -> Registration:
        """Build from the bench config ``[tracker]`` table (see docs/tracker.md).

        Reads only the sub-tables ``tracker_to_array`` (``translation_m`` and exactly one of
        ``quat_wxyz`` / ``rotation_matrix``) and ``body_to_magnet`` (``offset_m``, ``axis``);
        other keys of ``[tracker]`` belong to the adapter. Raises ValueError naming the key,
        e.g. ``tracker.tracker_to_array.quat_wxyz: expected 4 numbers, got [1, 0, 0]``.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"{where}: expected a table, got {type(d).__name__}")
        w_t = f"{where}.tracker_to_array"
        t2a = _cfg_table(d, "tracker_to_array", where, {"translation_m", "quat_wxyz", "rotation_matrix"})
        t = _cfg_vector(t2a, "translation_m", w_t, 3)
        has_q, has_m = "quat_wxyz" in t2a, "rotation_matrix" in t2a
        if has_q == has_m:
            raise ValueError(f"{w_t}: give exactly one of quat_wxyz (scalar first) or rotation_matrix")
        if has_q:
            q = _cfg_unit(t2a, "quat_wxyz", w_t, 4)
            R = quat_to_matrix(q)
        else:
            rows = t2a["rotation_matrix"]
            key = f"{w_t}.rotation_matrix"
            if isinstance(rows, (str, bytes)) or not isinstance(rows, Sequence) or len(rows) != 3:
                raise ValueError(f"{key}: expected 3 rows of 3 numbers")
            R = np.stack([_cfg_vector({"row": r}, "row", key, 3) for r in rows])
            err = float(np.max(np.abs(R.T @ R - np.eye(3))))
            if err > ROTATION_TOL:
                raise ValueError(f"{key}: not orthonormal (max |R^T R - I| = {err:.3g}, allowed {ROTATION_TOL:g})")
            if np.linalg.det(R) < 0:
                raise ValueError(f"{key}: determinant is -1 (a reflection, not a rotation)")
        w_b = f"{where}.body_to_magnet"
        b2m = _cfg_table(d, "body_to_magnet", where, {"offset_m", "axis"})
        off = _cfg_vector(b2m, "offset_m", w_b, 3)
        ax = _cfg_unit(b2m, "axis", w_b, 3)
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

    # -- poses -------------------------------------------------------------------------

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

    def magnet_pose_array(self, sample: RigidBodySample) -> np.ndarray:
        """5-DoF magnet pose (6,) in the array frame; TrackerLost if the sample is invalid."""
        if not sample.valid:
            raise TrackerLost(
                f"tracker: sample of body {sample.body_id!r} is not valid (occluded); no magnet pose",
                body_id=sample.body_id,
            )
        return self.magnet_pose_from(sample.position_m, sample.quat_wxyz)

    def average_magnet_pose(self, samples: Iterable[RigidBodySample]) -> tuple[np.ndarray, np.ndarray]:
        """``(pose (6,), pose_std (6,))`` of a burst, array frame.

        The pose comes from the :func:`average_pose` mean body pose; ``pose_std`` is the sample
        standard deviation (ddof=1; zeros for one sample) of the per-sample 5-DoF poses, the
        dataset's ``pose_std`` field. Invalid samples are ignored.
        """
        samples = list(samples)
        avg = average_pose(samples)
        pose = self.magnet_pose_from(avg.position_m, avg.quat_wxyz)
        good = [s for s in samples if s.valid]
        per = self.magnet_pose_from(np.stack([s.position_m for s in good]),
                                    np.stack([s.quat_wxyz for s in good]))
        std = per.std(axis=0, ddof=1) if len(good) > 1 else np.zeros(6)
        return pose, std


class RigidFit(NamedTuple):
    """Result of :func:`fit_tracker_to_array`."""

    transform: Transform  # tracker -> array
    rms_m: float  # RMS of |R p + t - q| over the points
    residuals_m: np.ndarray  # (K,) per-point distance


def fit_tracker_to_array(points_tracker: Any, points_array: Any) -> RigidFit:
    """Least-squares rigid transform (Kabsch/Umeyama without scale) tracker -> array.

    ``points_tracker (K, 3)``: probe-tip positions measured by the tracker while touching
    ``K >= 3`` non-collinear known points whose array-frame coordinates are ``points_array``.
    Minimises ``sum |R p_k + t - q_k|^2`` over proper rotations (a reflection solution is
    corrected via the sign of the determinant). With isotropic noise sigma per axis the
    expected RMS residual is ``sigma * sqrt(3 (K - 2) / K)``.
    """
    P = np.asarray(points_tracker, dtype=np.float64)
    Q = np.asarray(points_array, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise ValueError(f"fit_tracker_to_array: expected two (K, 3) arrays, got {P.shape} and {Q.shape}")
    if P.shape[0] < 3:
        raise ValueError(f"fit_tracker_to_array: need at least 3 points, got {P.shape[0]}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))):
        raise ValueError("fit_tracker_to_array: points must be finite")
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    P0, Q0 = P - cp, Q - cq
    for name, X in (("points_tracker", P0), ("points_array", Q0)):
        s = np.linalg.svd(X, compute_uv=False)
        if not s[0] > 0 or s[1] <= 1e-9 * s[0]:
            raise ValueError(f"fit_tracker_to_array: {name} are (nearly) collinear; the rotation is undetermined")
    H = P0.T @ Q0
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = cq - R @ cp
    T = Transform(R, t)
    res = np.linalg.norm(T.apply(P) - Q, axis=1)
    return RigidFit(T, float(np.sqrt(np.mean(res**2))), res)


# --------------------------------------------------------------------------------------
# averaging a burst
# --------------------------------------------------------------------------------------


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
    M = Qs.T @ Qs
    _, vecs = np.linalg.eigh(M)
    q = vecs[:, -1]
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    if n > 1:
        std_p = P.std(axis=0, ddof=1)
        rel = quat_mul(quat_conj(q), Qs)
        theta = 2.0 * np.arctan2(np.linalg.norm(rel[:, 1:], axis=1), np.abs(rel[:, 0]))
        ang = float(np.sqrt(np.sum(theta**2) / (n - 1)))
    else:
        std_p, ang = np.zeros(3), 0.0
    return PoseAverage(mean_p, q, std_p, ang)


# --------------------------------------------------------------------------------------
# the protocol and a thread-safe stream buffer shared by the network adapters
# --------------------------------------------------------------------------------------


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


def _check_window_args(duration_s, n, max_n: int | None = None) -> None:
    if (duration_s is None) == (n is None):
        raise ValueError("read_window: give exactly one of duration_s or n")
    if n is not None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"read_window: n must be a positive int, got {n!r}")
        if max_n is not None and n > max_n:
            raise ValueError(f"read_window: n={n} exceeds the buffer of {max_n} samples")
    if duration_s is not None and not (isinstance(duration_s, (int, float)) and duration_s > 0
                                       and math.isfinite(duration_s)):
        raise ValueError(f"read_window: duration_s must be a positive number, got {duration_s!r}")


class _TrackerBase:
    """Context-manager plumbing and the connected flag."""

    system = "tracker"

    def __init__(self) -> None:
        self._connected = False

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_connected(self) -> None:
        if not self._connected:
            raise TrackerError(f"tracker: {self.system} not connected (call connect() first)")


class _StreamingTracker(_TrackerBase):
    """Buffers samples pushed from a vendor callback thread; implements latest/read_window.

    Host time is ``time.monotonic()`` at arrival, on the same clock as the waits.
    """

    def __init__(self, lost_after_s: float = DEFAULT_LOST_AFTER_S, buffer_len: int = DEFAULT_BUFFER_LEN):
        super().__init__()
        if not lost_after_s > 0:
            raise ValueError(f"lost_after_s must be > 0, got {lost_after_s!r}")
        if buffer_len < 1:
            raise ValueError(f"buffer_len must be >= 1, got {buffer_len!r}")
        self.lost_after_s = float(lost_after_s)
        self._buffer_len = int(buffer_len)
        self._cond = threading.Condition()
        self._buf: dict[str, deque] = {}
        self._seq: dict[str, int] = {}
        self._last_valid: dict[str, RigidBodySample] = {}
        self._last_arrival: dict[str, float] = {}
        self._failure: str | None = None

    # called from the vendor's thread
    def _push(self, sample: RigidBodySample) -> None:
        with self._cond:
            b = sample.body_id
            q = self._buf.get(b)
            if q is None:
                q = self._buf[b] = deque(maxlen=self._buffer_len)
            seq = self._seq.get(b, 0) + 1
            self._seq[b] = seq
            q.append((seq, sample))
            self._last_arrival[b] = sample.host_time
            if sample.valid:
                self._last_valid[b] = sample
            self._cond.notify_all()

    def _fail(self, message: str) -> None:
        with self._cond:
            if self._failure is None:
                self._failure = _one_line(message)
            self._cond.notify_all()

    def _raise_if_failed(self) -> None:
        if self._failure is not None:
            raise TrackerError(self._failure)

    def _check_body(self, body_id: str) -> None:
        """Adapters override: raise TrackerError at once for a body the system does not define."""

    def latest(self, body_id: str) -> RigidBodySample:
        self._require_connected()
        self._check_body(body_id)
        deadline = None
        with self._cond:
            while True:
                self._raise_if_failed()
                now = time.monotonic()
                s = self._last_valid.get(body_id)
                if s is not None:
                    age = now - s.host_time
                    if age <= self.lost_after_s:
                        return s
                    raise _lost(body_id, age)
                if deadline is None:  # never seen valid: wait for a first one
                    deadline = now + self.lost_after_s
                if now >= deadline:
                    raise _lost(body_id, self.lost_after_s)
                self._cond.wait(deadline - now)

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]:
        _check_window_args(duration_s, n, self._buffer_len)
        self._require_connected()
        self._check_body(body_id)
        with self._cond:
            start_seq = self._seq.get(body_id, 0)
            t0 = time.monotonic()
            t_end = None if duration_s is None else t0 + duration_s
            while True:
                self._raise_if_failed()
                now = time.monotonic()
                got = self._seq.get(body_id, 0) - start_seq
                if n is not None and got >= n:
                    return self._tail(body_id, start_seq, n)
                if t_end is not None and now >= t_end:
                    out = [s for s in self._tail(body_id, start_seq, got) if s.host_time <= t_end]
                    if not out:
                        raise TrackerLost(
                            f"tracker: no frames of body {body_id!r} in {duration_s:.2f} s "
                            "(stream stopped, or body not streamed)", body_id=body_id)
                    return out
                last = max(self._last_arrival.get(body_id, t0), t0)
                if now - last > self.lost_after_s:
                    raise TrackerLost(
                        f"tracker: no frames of body {body_id!r} for {now - last:.2f} s "
                        "(stream stopped, or body not streamed)", body_id=body_id, age_s=now - last)
                wait = last + self.lost_after_s - now
                if t_end is not None:
                    wait = min(wait, t_end - now)
                self._cond.wait(max(wait, 1e-4))

    def _tail(self, body_id: str, start_seq: int, k: int) -> list[RigidBodySample]:
        q = self._buf.get(body_id, ())
        items = [(s_, x) for s_, x in q if s_ > start_seq][:k]
        if items and items[0][0] != start_seq + 1:
            raise TrackerError(
                f"tracker: buffer of {self._buffer_len} samples overflowed during the window "
                f"of body {body_id!r} (read_window too long?)")
        return [x for _, x in items]


# --------------------------------------------------------------------------------------
# NOKOV (XINGYING SDK)
# --------------------------------------------------------------------------------------

#: Import name of NOKOV's Python SDK (ctypes wrapper ``nokovsdk.py`` in package ``nokov``,
#: distributed with XINGYING as a wheel, e.g. ``nokovpy-3.0.1-py3-none-any.whl``; not on PyPI).
NOKOV_SDK_MODULE = "nokov.nokovsdk"
#: NOKOV reports positions (and MeanError) in millimetres.
NOKOV_LENGTH_UNIT_M = 1e-3
#: Unit of ``FrameOfMocapData.iTimeStamp`` (an int64). ASSUMED microseconds (not documented in
#: the SDK wrapper); check on the bench: successive frames at 380 fps should differ by ~2632.
NOKOV_TIMESTAMP_UNIT_S = 1e-6
#: A lost body is streamed with a huge sentinel coordinate (observed in practice; not
#: documented): any |coordinate| at or above this many mm is treated as "not tracked".
NOKOV_LOST_COORD_MM = 1.0e6

_NOKOV_INSTALL = (
    "install the NOKOV Python SDK that ships with the XINGYING software (a wheel such as "
    "nokovpy-<version>-py3-none-any.whl in the XINGYING SDK folder: "
    "`python -m pip install <path-to-wheel>`), or put the folder containing its 'nokov' package "
    "on PYTHONPATH; see docs/tracker.md"
)


def _finite_float(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _canonical(q: np.ndarray) -> np.ndarray:
    return -q if q[0] < 0 else q


def _nokov_to_sample(raw: Any, *, body_id: str, host_time: float, frame: int | None = None,
                     timestamp: int | None = None,
                     timestamp_unit_s: float = NOKOV_TIMESTAMP_UNIT_S) -> RigidBodySample:
    """Normalise one NOKOV ``RigidBodyData`` (or any object with its attributes).

    Uses ``x, y, z`` (mm, tracker frame), ``qx, qy, qz, qw`` (scalar **last** in the SDK struct;
    reordered to scalar-first and normalised, ``w >= 0``) and ``MeanError`` (mm, optional; ->
    ``residual_m``). Invalid (``valid=False``, pose NaN) when a coordinate or quaternion
    component is not finite, a coordinate is the lost-body sentinel (``>= 1e6`` mm), or the
    quaternion is degenerate (norm < 0.5). ``timestamp`` (``iTimeStamp``) times
    ``timestamp_unit_s`` gives ``system_time``.
    """
    pos_mm = np.array([_finite_float(getattr(raw, k, None)) for k in ("x", "y", "z")], dtype=object)
    quat = np.array([_finite_float(getattr(raw, k, None)) for k in ("qw", "qx", "qy", "qz")], dtype=object)
    residual = _finite_float(getattr(raw, "MeanError", None))
    residual_m = residual * NOKOV_LENGTH_UNIT_M if residual is not None and residual >= 0 else None
    system_time = None if timestamp is None else float(timestamp) * timestamp_unit_s
    ok = all(v is not None for v in pos_mm) and all(v is not None for v in quat)
    if ok:
        p = pos_mm.astype(float)
        q = quat.astype(float)
        qn = float(np.linalg.norm(q))
        ok = bool(np.all(np.abs(p) < NOKOV_LOST_COORD_MM)) and qn >= 0.5
    if not ok:
        return _invalid_sample(body_id, host_time, system_time, frame, residual_m)
    return RigidBodySample(host_time, system_time, frame, body_id, p * NOKOV_LENGTH_UNIT_M,
                           _canonical(q / qn), True, residual_m)


class NokovTracker(_StreamingTracker):
    """NOKOV XINGYING rigid bodies through the vendor SDK (:data:`NOKOV_SDK_MODULE`).

    The SDK is imported when the adapter is constructed; if it cannot be, TrackerError says how
    to install it. ``connect()`` creates ``PySDKClient``, calls ``Initialize(server_ip)``
    (0 = success), reads the rigid-body names with ``PyGetDataDescriptions`` and registers a
    data callback (``PySetDataCallback``) that normalises every rigid body of every new frame
    with :func:`_nokov_to_sample`. Body ids are the names defined in XINGYING.

    The SDK's client handle is a class attribute of ``PySDKClient``: use one NokovTracker per
    process. ``close()`` drops the client (its destructor uninitialises it).

    ``sdk`` injects a module object instead of importing (tests).
    """

    system = "NOKOV"

    def __init__(self, server_ip: str = "10.1.1.198", *, lost_after_s: float = DEFAULT_LOST_AFTER_S,
                 buffer_len: int = DEFAULT_BUFFER_LEN,
                 timestamp_unit_s: float = NOKOV_TIMESTAMP_UNIT_S, sdk: Any = None) -> None:
        super().__init__(lost_after_s, buffer_len)
        self.server_ip = str(server_ip)
        self.timestamp_unit_s = float(timestamp_unit_s)
        if sdk is None:
            try:
                sdk = importlib.import_module(NOKOV_SDK_MODULE)
            except (ImportError, OSError) as exc:  # OSError: the bundled .so/.dll failed to load
                raise TrackerError(
                    f"tracker: NOKOV SDK module {NOKOV_SDK_MODULE!r} cannot be imported "
                    f"({type(exc).__name__}: {exc}); {_NOKOV_INSTALL}") from exc
        self._sdk = sdk
        self._client = None
        self._names: dict[int, str] = {}
        self._last_frame: int | None = None

    def connect(self) -> None:
        if self._connected:
            return
        sdk = self._sdk
        client = sdk.PySDKClient()
        try:
            client.PySetVerbosityLevel(0)
        except Exception:  # noqa: BLE001 - verbosity is cosmetic
            pass
        ret = client.Initialize(self.server_ip.encode("utf-8"))
        if ret != 0:
            raise TrackerError(
                f"tracker: cannot connect to NOKOV XINGYING at {self.server_ip} (Initialize returned "
                f"{ret}); is SDK streaming enabled under 'Data Casting' and is this the network card "
                "address?")
        self._names = self._read_names(client)
        self._client = client
        self._connected = True
        client.PySetDataCallback(self._on_frame, None)

    def _read_names(self, client) -> dict[int, str]:
        sdk = self._sdk
        pdds = sdk.POINTER(sdk.DataDescriptions)()
        ret = client.PyGetDataDescriptions(pdds)
        if ret != 0 or not pdds:
            raise TrackerError(
                f"tracker: NOKOV at {self.server_ip}: cannot read the rigid-body definitions "
                f"(PyGetDataDescriptions returned {ret})")
        dds = pdds.contents
        rb_type = sdk.DataDescriptors.Descriptor_RigidBody.value
        names: dict[int, str] = {}
        for i in range(dds.nDataDescriptions):
            dd = dds.arrDataDescriptions[i]
            if dd.type != rb_type:
                continue
            rb = dd.Data.RigidBodyDescription.contents
            name = rb.szName
            names[int(rb.ID)] = name.decode("utf-8", errors="replace") if isinstance(name, bytes) else str(name)
        return names

    def _on_frame(self, p_frame, _user_data) -> None:
        try:
            if not p_frame:
                return
            frame = p_frame.contents
            fno = int(frame.iFrame)
            if fno == self._last_frame:  # the SDK can deliver a frame twice
                return
            self._last_frame = fno
            host = time.monotonic()
            ts = getattr(frame, "iTimeStamp", None)
            for i in range(frame.nRigidBodies):
                body = frame.RigidBodies[i]
                name = self._names.get(int(body.ID), f"id{int(body.ID)}")
                self._push(_nokov_to_sample(body, body_id=name, host_time=host, frame=fno,
                                            timestamp=ts, timestamp_unit_s=self.timestamp_unit_s))
        except Exception as exc:  # noqa: BLE001 - an exception must not vanish in a C callback
            self._fail(f"tracker: NOKOV frame callback failed: {type(exc).__name__}: {exc}")

    def _check_body(self, body_id: str) -> None:
        if body_id not in self._names.values():
            known = ", ".join(sorted(self._names.values())) or "none"
            raise TrackerError(f"tracker: body {body_id!r} is not defined in XINGYING (defined: {known})")

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                # passing None would keep the current handler (the SDK reuses its global)
                client.PySetDataCallback(lambda *_: None, None)
            except Exception:  # noqa: BLE001
                pass
        del client  # PySDKClient.__del__ uninitialises and destroys the client
        self._connected = False


# --------------------------------------------------------------------------------------
# Qualisys QTM (qtm-rt, asyncio)
# --------------------------------------------------------------------------------------

#: Import name of Qualisys' RT client (``pip install qtm-rt``; tested against the 3.1.0 API).
QTM_RT_MODULE = "qtm_rt"
QTM_LENGTH_UNIT_M = 1e-3  # QTM streams positions and residuals in mm
#: QTM's packet timestamp (``QRTPacket.timestamp``) is in microseconds (RT protocol).
QTM_TIMESTAMP_UNIT_S = 1e-6
QTM_ORTHO_TOL = 1e-3  # a streamed rotation matrix further from orthonormal is "not tracked"


def _qtm_to_sample(position: Any, rotation: Any, residual: Any = None, *, body_id: str,
                   host_time: float, frame: int | None = None, timestamp: int | None = None,
                   timestamp_unit_s: float = QTM_TIMESTAMP_UNIT_S) -> RigidBodySample:
    """Normalise one body of a QTM ``6d``/``6dres`` packet component.

    ``position`` -- ``RT6DBodyPosition`` (x, y, z) in mm; ``rotation`` -- ``RT6DBodyRotation``
    (its ``.matrix``) or 9 numbers, the 3x3 rotation in **column-major** order
    (``R[i][j] = m[3 j + i]``, as Qualisys' own qfly reads it); ``residual`` --
    ``RT6DBodyResidual`` (``.residual``, mm) or a number or None. QTM sends NaN for a body it
    does not track: any non-finite position/matrix entry, or a matrix that is not a rotation,
    makes the sample invalid (pose NaN).
    """
    m = getattr(rotation, "matrix", rotation)
    res = getattr(residual, "residual", residual)
    res = _finite_float(res) if res is not None else None
    residual_m = res * QTM_LENGTH_UNIT_M if res is not None and res >= 0 else None
    system_time = None if timestamp is None else float(timestamp) * timestamp_unit_s
    try:
        p = np.array([float(v) for v in position], dtype=float)
        M = np.array([float(v) for v in m], dtype=float)
    except (TypeError, ValueError):
        return _invalid_sample(body_id, host_time, system_time, frame, residual_m)
    if p.shape != (3,) or M.shape != (9,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(M))):
        return _invalid_sample(body_id, host_time, system_time, frame, residual_m)
    R = M.reshape(3, 3).T  # column-major -> R[i, j] = m[3 j + i]
    if np.max(np.abs(R.T @ R - np.eye(3))) > QTM_ORTHO_TOL or np.linalg.det(R) <= 0:
        return _invalid_sample(body_id, host_time, system_time, frame, residual_m)
    return RigidBodySample(host_time, system_time, frame, body_id, p * QTM_LENGTH_UNIT_M,
                           matrix_to_quat(R), True, residual_m)


def _qtm_body_names(xml: str | bytes) -> list[str]:
    """Body names, in stream order, from ``get_parameters(["6d"])`` XML (``*/Body/Name``)."""
    if isinstance(xml, bytes):
        xml = xml.rstrip(b"\x00")
    root = ET.fromstring(xml)
    return [(e.text or "").strip() for e in root.findall("*/Body/Name")]


class QualisysTracker(_StreamingTracker):
    """Qualisys QTM 6DOF bodies through ``qtm-rt`` (asyncio, run on a private thread).

    ``connect()`` starts an event loop thread and there: ``await qtm_rt.connect(host, port=,
    version=, on_disconnect=, timeout=)`` (None = failure), reads the body names with
    ``get_parameters(parameters=["6d"])`` (XML, ``*/Body/Name``, index = stream order), and
    ``stream_frames(components=[component], on_packet=...)``. Each packet's
    ``get_6d_residual()`` (component ``"6dres"``, default) or ``get_6d()`` (``"6d"``) gives, per
    body, position (mm) and column-major rotation matrix, normalised by :func:`_qtm_to_sample`.
    ``close()`` awaits ``stream_frames_stop()`` and calls ``disconnect()``.

    ``qtm_rt_module`` injects a module object instead of importing ``qtm_rt`` (tests).
    """

    system = "Qualisys"

    def __init__(self, host: str = "127.0.0.1", *, port: int = 22223, version: str = "1.25",
                 component: str = "6dres", lost_after_s: float = DEFAULT_LOST_AFTER_S,
                 buffer_len: int = DEFAULT_BUFFER_LEN, timeout_s: float = 5.0,
                 timestamp_unit_s: float = QTM_TIMESTAMP_UNIT_S, qtm_rt_module: Any = None) -> None:
        super().__init__(lost_after_s, buffer_len)
        if component not in ("6d", "6dres"):
            raise ValueError(f"QualisysTracker: component must be '6d' or '6dres', got {component!r}")
        if qtm_rt_module is None:
            try:
                qtm_rt_module = importlib.import_module(QTM_RT_MODULE)
            except ImportError as exc:
                raise TrackerError(
                    f"tracker: Qualisys client {QTM_RT_MODULE!r} is not installed ({exc}); "
                    "`python -m pip install qtm-rt`") from exc
        self._qtm = qtm_rt_module
        self.host, self.port, self.version = str(host), int(port), str(version)
        self.component = component
        self.timeout_s = float(timeout_s)
        self.timestamp_unit_s = float(timestamp_unit_s)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._conn = None
        self._names: list[str] = []
        self._closing = False

    # -- loop thread -------------------------------------------------------------------

    def _run_loop(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_forever()

    def _stop_loop(self) -> None:
        loop, thread = self._loop, self._thread
        self._loop = self._thread = None
        if loop is not None:
            loop.call_soon_threadsafe(loop.stop)
        if thread is not None:
            thread.join(timeout=self.timeout_s)
        if loop is not None and not (thread is not None and thread.is_alive()):
            loop.close()

    def _run(self, coro, timeout: float):
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout=timeout)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise TrackerError(
                f"tracker: QTM at {self.host}:{self.port} did not answer within {timeout:.1f} s") from None

    def connect(self) -> None:
        if self._connected:
            return
        self._closing = False
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run_loop, name="qtm-rt", daemon=True)
        self._thread.start()
        try:
            self._run(self._start(), self.timeout_s + 1.0)
        except Exception as exc:  # noqa: BLE001 - qtm_rt raises its own exception types
            self._abort()
            if isinstance(exc, TrackerError):
                raise
            raise TrackerError(f"tracker: QTM at {self.host}:{self.port}: {type(exc).__name__}: {exc}") from exc
        self._connected = True

    def _abort(self) -> None:
        self._closing = True
        try:
            if self._conn is not None:
                self._run(self._stop(), self.timeout_s)
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass
        self._stop_loop()

    async def _start(self) -> None:
        conn = await self._qtm.connect(self.host, port=self.port, version=self.version,
                                       on_disconnect=self._on_disconnect, timeout=self.timeout_s)
        if conn is None:
            raise TrackerError(
                f"tracker: cannot connect to QTM at {self.host}:{self.port} "
                "(is QTM running, with the real-time server enabled?)")
        self._conn = conn
        xml = await conn.get_parameters(parameters=["6d"])
        self._names = _qtm_body_names(xml)
        await conn.stream_frames(components=[self.component], on_packet=self._on_packet)

    async def _stop(self) -> None:
        conn, self._conn = self._conn, None
        if conn is None:
            return
        try:
            await conn.stream_frames_stop()
        finally:
            conn.disconnect()

    # -- callbacks (loop thread) -------------------------------------------------------

    def _on_disconnect(self, reason=None) -> None:
        if not self._closing:
            self._fail(f"tracker: QTM at {self.host}:{self.port} disconnected ({reason})")

    def _on_packet(self, packet) -> None:
        try:
            host = time.monotonic()
            got = packet.get_6d_residual() if self.component == "6dres" else packet.get_6d()
            if got is None:
                return
            _, bodies = got
            for i, body in enumerate(bodies):
                name = self._names[i] if i < len(self._names) and self._names[i] else f"body{i}"
                pos, rot = body[0], body[1]
                res = body[2] if len(body) > 2 else None
                self._push(_qtm_to_sample(pos, rot, res, body_id=name, host_time=host,
                                          frame=packet.framenumber, timestamp=packet.timestamp,
                                          timestamp_unit_s=self.timestamp_unit_s))
        except Exception as exc:  # noqa: BLE001 - do not let a parse error vanish in asyncio
            self._fail(f"tracker: QTM packet callback failed: {type(exc).__name__}: {exc}")

    def _check_body(self, body_id: str) -> None:
        if body_id not in self._names:
            raise TrackerError(
                f"tracker: body {body_id!r} is not defined in QTM's 6DOF settings "
                f"(defined: {', '.join(self._names) or 'none'})")

    def close(self) -> None:
        if self._loop is not None:
            self._abort()
        self._connected = False


# --------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------


class SimTracker(_TrackerBase):
    """A simulated optical tracker looking at a simulated plant.

    ``plant`` is duck-typed: ``plant.body_pose_tracker()`` returns the true body pose in the
    tracker frame ``(position (3,) m, quat_wxyz (4,))`` and ``plant.time_s`` its clock. Each
    sample adds Gaussian noise: ``noise_pos_m`` per axis to the position, and a rotation
    ``exp(delta)``, ``delta ~ N(0, noise_rot_rad^2 I)`` (body frame: ``q = q_true * q(delta)``).
    ``registration`` is the truth the simulated world was built with, kept for callers
    (``sim.registration.magnet_pose_array(sample)``).

    Faults: each sample is independently invalid with probability ``dropout_prob``; after
    ``lose_after_samples`` samples every sample is invalid (the body is lost), and
    :meth:`latest` raises TrackerLost once no valid sample occurs within ``lost_after_s`` of
    simulated frames. Nothing sleeps: ``read_window(duration_s=d)`` produces
    ``round(d * rate_hz)`` samples at once; ``system_time`` advances by 1/rate_hz per sample
    and never falls behind ``plant.time_s``; ``frame`` counts all samples.
    """

    system = "SimTracker"

    def __init__(self, plant: Any, registration: Registration | None = None, *,
                 noise_pos_m: float = 5e-5, noise_rot_rad: float = 5e-4, rate_hz: float = 380.0,
                 seed: int = 0, dropout_prob: float = 0.0, lose_after_samples: int | None = None,
                 body_id: str = "magnet", lost_after_s: float = DEFAULT_LOST_AFTER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        for name, v in (("noise_pos_m", noise_pos_m), ("noise_rot_rad", noise_rot_rad)):
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"SimTracker: {name} must be >= 0, got {v!r}")
        if not rate_hz > 0:
            raise ValueError(f"SimTracker: rate_hz must be > 0, got {rate_hz!r}")
        if not 0.0 <= dropout_prob <= 1.0:
            raise ValueError(f"SimTracker: dropout_prob must be in [0, 1], got {dropout_prob!r}")
        if lose_after_samples is not None and lose_after_samples < 0:
            raise ValueError(f"SimTracker: lose_after_samples must be >= 0, got {lose_after_samples!r}")
        self.plant = plant
        self.registration = registration
        self.noise_pos_m = float(noise_pos_m)
        self.noise_rot_rad = float(noise_rot_rad)
        self.rate_hz = float(rate_hz)
        self.dropout_prob = float(dropout_prob)
        self.lose_after_samples = lose_after_samples
        self.body_id = body_id
        self.lost_after_s = float(lost_after_s)
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._count = 0
        self._t_next = -math.inf

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _check_body(self, body_id: str) -> None:
        if body_id != self.body_id:
            raise TrackerError(f"tracker: body {body_id!r} is not defined in the simulation "
                               f"(defined: {self.body_id})")

    def _sample(self, k: int = 0) -> RigidBodySample:
        frame = self._count
        self._count += 1
        # the tracker's own clock: frames 1/rate apart, catching up with the plant's clock
        # between windows (in a fast simulation the plant's clock runs ahead of ours)
        t_sys = max(self._t_next, float(self.plant.time_s))
        self._t_next = t_sys + 1.0 / self.rate_hz
        host = self._clock()
        lost = self.lose_after_samples is not None and frame >= self.lose_after_samples
        dropped = self.dropout_prob > 0 and self._rng.random() < self.dropout_prob
        # draw the noise regardless, so the noise stream does not depend on the faults
        dp = self._rng.normal(scale=self.noise_pos_m, size=3) if self.noise_pos_m else np.zeros(3)
        dr = self._rng.normal(scale=self.noise_rot_rad, size=3) if self.noise_rot_rad else np.zeros(3)
        if lost or dropped:
            return _invalid_sample(self.body_id, host, t_sys, frame)
        p, q = self.plant.body_pose_tracker()
        p = np.asarray(p, float) + dp
        q = np.asarray(q, float)
        q = quat_mul(q / np.linalg.norm(q), rotvec_to_quat(dr))
        return RigidBodySample(host, t_sys, frame, self.body_id, p, _canonical(q / np.linalg.norm(q)), True)

    def latest(self, body_id: str) -> RigidBodySample:
        self._require_connected()
        self._check_body(body_id)
        budget = max(1, int(math.ceil(self.lost_after_s * self.rate_hz)))
        for k in range(budget):
            s = self._sample(k)
            if s.valid:
                return s
        raise _lost(body_id, budget / self.rate_hz)

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]:
        _check_window_args(duration_s, n)
        self._require_connected()
        self._check_body(body_id)
        count = n if n is not None else max(1, int(round(duration_s * self.rate_hz)))
        return [self._sample(k) for k in range(count)]


# --------------------------------------------------------------------------------------
# recording and replay
# --------------------------------------------------------------------------------------

CSV_COLUMNS = ("host_time", "system_time", "frame", "body_id",
               "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "valid")
CSV_RESIDUAL_COLUMN = "residual_m"


def _fmt_float(x: float | None) -> str:
    return "" if x is None else repr(float(x))


def record_csv(samples: Iterable[RigidBodySample], path: str | os.PathLike, *,
               include_residual: bool = False) -> None:
    """Write samples as CSV (header :data:`CSV_COLUMNS`) atomically (temp file + ``os.replace``).

    Floats are written with ``repr`` (exact round trip; invalid poses as ``nan``); None
    ``system_time``/``frame`` as empty fields; ``valid`` as 1/0. ``include_residual`` appends a
    ``residual_m`` column (empty when None), which :func:`read_csv` also accepts.
    """
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=d)
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(CSV_COLUMNS + ((CSV_RESIDUAL_COLUMN,) if include_residual else ()))
            for s in samples:
                if not isinstance(s, RigidBodySample):
                    raise TypeError(f"record_csv: expected RigidBodySample, got {type(s).__name__}")
                row = [_fmt_float(s.host_time), _fmt_float(s.system_time),
                       "" if s.frame is None else str(s.frame), s.body_id,
                       *(_fmt_float(v) for v in s.position_m), *(_fmt_float(v) for v in s.quat_wxyz),
                       "1" if s.valid else "0"]
                if include_residual:
                    row.append(_fmt_float(s.residual_m))
                w.writerow(row)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


_TRUE = {"1", "true", "True", "TRUE"}
_FALSE = {"0", "false", "False", "FALSE"}


def read_csv(path: str | os.PathLike) -> list[RigidBodySample]:
    """Read a stream written by :func:`record_csv`; ValueError ``<file>: line N: ...`` on errors.

    Valid rows must carry a finite position and a quaternion of norm 1 ± 1e-3 (normalised on
    reading); the pose of invalid rows is read as written (normally NaN).
    """
    path_s = os.fspath(path)
    out: list[RigidBodySample] = []
    with open(path_s, newline="", encoding="utf-8") as f:
        r = csv.reader(f)
        header = next(r, None)
        if header is None:
            raise ValueError(f"{path_s}: empty file (expected header {','.join(CSV_COLUMNS)})")
        header = [h.strip() for h in header]
        if tuple(header) == CSV_COLUMNS:
            has_res = False
        elif tuple(header) == CSV_COLUMNS + (CSV_RESIDUAL_COLUMN,):
            has_res = True
        else:
            raise ValueError(f"{path_s}: line 1: header must be {','.join(CSV_COLUMNS)}"
                             f"[,{CSV_RESIDUAL_COLUMN}], got {','.join(header)}")
        ncol = len(header)
        for row in r:
            line = r.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != ncol:
                raise ValueError(f"{path_s}: line {line}: {len(row)} fields, expected {ncol}")
            cell = dict(zip(header, (c.strip() for c in row)))

            def num(col, *, optional=False, _cell=cell, _line=line):
                v = _cell[col]
                if v == "" and optional:
                    return None
                try:
                    return float(v)
                except ValueError:
                    raise ValueError(f"{path_s}: line {_line}: column {col!r}: not a number: {v!r}") from None

            host = num("host_time")
            if not math.isfinite(host):
                raise ValueError(f"{path_s}: line {line}: column 'host_time': must be finite")
            sys_t = num("system_time", optional=True)
            fr = cell["frame"]
            try:
                frame = None if fr == "" else int(fr)
            except ValueError:
                raise ValueError(f"{path_s}: line {line}: column 'frame': not an integer: {fr!r}") from None
            body = cell["body_id"]
            if not body:
                raise ValueError(f"{path_s}: line {line}: column 'body_id': empty")
            v = cell["valid"]
            if v in _TRUE:
                valid = True
            elif v in _FALSE:
                valid = False
            else:
                raise ValueError(f"{path_s}: line {line}: column 'valid': expected 1 or 0, got {v!r}")
            p = np.array([num(c) for c in ("x_m", "y_m", "z_m")])
            q = np.array([num(c) for c in ("qw", "qx", "qy", "qz")])
            res = num(CSV_RESIDUAL_COLUMN, optional=True) if has_res else None
            if valid:
                if not np.all(np.isfinite(p)):
                    raise ValueError(f"{path_s}: line {line}: valid row with a non-finite position")
                qn = float(np.linalg.norm(q))
                if not (math.isfinite(qn) and abs(qn - 1.0) <= UNIT_TOL):
                    raise ValueError(f"{path_s}: line {line}: valid row with quaternion norm {qn:.6g} "
                                     f"(expected 1 ± {UNIT_TOL:g})")
                if abs(qn - 1.0) > 1e-12:  # keep written values bit-exact
                    q = q / qn
            out.append(RigidBodySample(host, sys_t, frame, body, p, q, valid, res))
    return out


class ReplayTracker(_TrackerBase):
    """Replays a recorded stream (a CSV path, see :func:`record_csv`, or a list of samples).

    The stream has a cursor that only moves forward. ``read_window(body, n=k)`` returns the next
    ``k`` records of that body after the cursor and moves the cursor past the last;
    ``read_window(body, duration_s=d)`` the records of that body whose ``host_time`` lies within
    ``d`` seconds of the first one after the cursor. ``latest(body)`` is the newest valid record
    of the body at or before the cursor (advancing the cursor to the body's first valid record if
    there is none yet); TrackerLost when that record is more than ``lost_after_s`` (recorded
    host time) older than the record at the cursor. Samples keep their recorded timestamps.
    TrackerError when the recording is exhausted.
    """

    system = "ReplayTracker"

    def __init__(self, source: str | os.PathLike | Iterable[RigidBodySample], *,
                 lost_after_s: float = DEFAULT_LOST_AFTER_S) -> None:
        super().__init__()
        if isinstance(source, (str, os.PathLike)):
            self.source = os.fspath(source)
            self._records = read_csv(source)
        else:
            self.source = "<records>"
            self._records = list(source)
            for s in self._records:
                if not isinstance(s, RigidBodySample):
                    raise TypeError(f"ReplayTracker: expected RigidBodySample records, got {type(s).__name__}")
        self.lost_after_s = float(lost_after_s)
        self._bodies = {s.body_id for s in self._records}
        self._pos = 0  # index of the next unread record

    def __len__(self) -> int:
        return len(self._records)

    @property
    def remaining(self) -> int:
        return len(self._records) - self._pos

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def rewind(self) -> None:
        self._pos = 0

    def _check_body(self, body_id: str) -> None:
        if body_id not in self._bodies:
            raise TrackerError(f"tracker: body {body_id!r} does not occur in {self.source} "
                               f"(bodies: {', '.join(sorted(self._bodies)) or 'none'})")

    def latest(self, body_id: str) -> RigidBodySample:
        self._require_connected()
        self._check_body(body_id)
        recs = self._records
        best = None
        for i in range(self._pos - 1, -1, -1):
            if recs[i].body_id == body_id and recs[i].valid:
                best = recs[i]
                break
        if best is None:  # nothing valid yet: "wait" for the body's first valid record
            for i in range(self._pos, len(recs)):
                if recs[i].body_id == body_id and recs[i].valid:
                    self._pos = i + 1
                    return recs[i]
            since = recs[self._pos - 1].host_time if self._pos else recs[0].host_time
            raise _lost(body_id, recs[-1].host_time - since)
        age = recs[self._pos - 1].host_time - best.host_time
        if age > self.lost_after_s:
            raise _lost(body_id, age)
        return best

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]:
        _check_window_args(duration_s, n)
        self._require_connected()
        self._check_body(body_id)
        recs = self._records
        out: list[RigidBodySample] = []
        i = self._pos
        t_end = None
        while i < len(recs):
            s = recs[i]
            if s.body_id == body_id:
                if duration_s is not None:
                    if t_end is None:
                        t_end = s.host_time + duration_s
                    if s.host_time > t_end:
                        break
                out.append(s)
                if n is not None and len(out) == n:
                    i += 1
                    break
            i += 1
        if n is not None and len(out) < n:
            raise TrackerError(f"tracker: replay {self.source} ended: {len(out)} of {n} samples "
                               f"of body {body_id!r} left")
        if not out:
            raise TrackerError(f"tracker: replay {self.source} ended: no samples of body {body_id!r} left")
        self._pos = i
        return out
