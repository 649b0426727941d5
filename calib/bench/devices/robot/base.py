"""What the workflows need of a robot: the plan loop over moves, and the servo path a
trajectory becomes (:class:`ServoPath`, :func:`servo_path`) for :meth:`Robot.follow`."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from calib.bench.devices.robot.envelope import EnvelopeError, check_motion, check_targets, plan_tcp_targets
from calib.bench.devices.robot.faults import RobotFault
from calib.config.devices import RobotGeometry, SafetyEnvelope
from pirnet.pose import (
    matrix_to_quat,
    matrix_to_rotvec,
    quat_slerp,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_matrix,
    rotvec_to_quat,
)

#: the rate a trajectory is sampled at for the arm: a UR e-series controller's (500 Hz); a
#: CB-series controller (125 Hz) takes every fourth target
SERVO_RATE_HZ = 500.0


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

    def follow(self, path: ServoPath, *, start_s: float | None = None, stop: Any = None,
               started: Callable[[float], Any] | None = None) -> FollowResult:
        """Drive the servo path (the arm must be at its first pose: :meth:`move_to` it);
        blocks until the path ends, ``stop`` (a ``threading.Event`` or a callable returning
        True) asks for a stop (the arm decelerates; ``FollowResult.stopped``), or a fault
        (RobotFault, the arm stopped). Every target is checked against the envelope before
        the first is sent (EnvelopeError, nothing sent). ``started(t0)`` is called when the
        motion starts, ``t0`` on the robot's :attr:`clock`; ``start_s`` asks for a start
        time on that clock where the robot can honour it (the simulated arm)."""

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


# --------------------------------------------------------------------------------------
# trajectories: the servo path
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ServoPath:
    """A trajectory as the arm drives it: TCP targets ``tcp_base`` (K, 6) (UR pose vectors,
    base frame) at ``t = k / rate_hz`` s from the start, and the magnet poses (K, 6) (array
    frame) they carry. Built (and checked against the envelope) by :func:`servo_path`; the
    drivers check every target again before sending one."""

    tcp_base: np.ndarray
    magnet: np.ndarray
    rate_hz: float
    name: str = ""

    def __post_init__(self) -> None:
        tcp = np.asarray(self.tcp_base, dtype=float)
        mag = np.asarray(self.magnet, dtype=float)
        if tcp.ndim != 2 or tcp.shape[1] != 6 or tcp.shape[0] < 1 or mag.shape != tcp.shape:
            raise ValueError(f"ServoPath: expected tcp_base and magnet of shape (K, 6), got "
                             f"{tcp.shape} and {mag.shape}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"ServoPath: rate_hz must be > 0, got {self.rate_hz}")
        object.__setattr__(self, "tcp_base", tcp)
        object.__setattr__(self, "magnet", mag)
        object.__setattr__(self, "rate_hz", float(self.rate_hz))

    def __len__(self) -> int:
        return int(self.tcp_base.shape[0])

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def duration_s(self) -> float:
        return (len(self) - 1) / self.rate_hz

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(len(self)) / self.rate_hz

    def tcp_at(self, t_s: Any) -> np.ndarray:
        """TCP poses (..., 6) at times ``t_s`` (clamped to the path): positions interpolated
        linearly, orientations along the geodesic (slerp) between neighbouring targets."""
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)
        x = t * self.rate_hz
        i = np.minimum(np.floor(x).astype(int), len(self) - 2) if len(self) > 1 else np.zeros(t.shape, int)
        if len(self) == 1:
            return np.broadcast_to(self.tcp_base[0], t.shape + (6,)).copy()
        f = x - i
        a, b = self.tcp_base[i], self.tcp_base[i + 1]
        pos = a[..., :3] + f[..., None] * (b[..., :3] - a[..., :3])
        q = quat_slerp(rotvec_to_quat(a[..., 3:]), rotvec_to_quat(b[..., 3:]), f)
        return np.concatenate([pos, quat_to_rotvec(q)], axis=-1)

    def resampled(self, rate_hz: float, geometry: RobotGeometry) -> ServoPath:
        """The path at another controller rate: every k-th target when ``rate_hz`` divides
        this one, else interpolated (:meth:`tcp_at`); the magnet poses follow the TCP."""
        rate_hz = float(rate_hz)
        if math.isclose(rate_hz, self.rate_hz, rel_tol=1e-9):
            return self
        step = self.rate_hz / rate_hz
        if abs(step - round(step)) < 1e-9 and round(step) >= 1:
            k = int(round(step))
            idx = np.arange(0, len(self), k)
            if idx[-1] != len(self) - 1:  # keep the end: the arm stops where the path does
                idx = np.r_[idx, len(self) - 1]
            return ServoPath(self.tcp_base[idx], self.magnet[idx], rate_hz, self.name)
        tcp = self.tcp_at(_grid(self.duration_s, rate_hz))
        return ServoPath(tcp, magnet_poses(tcp, geometry), rate_hz, self.name)

    def peak_speed_accel(self) -> tuple[float, float]:
        """The TCP origin's peak speed (m/s) and acceleration (m/s²), by differences of the
        targets."""
        p = self.tcp_base[:, :3]
        if len(p) < 2:
            return 0.0, 0.0
        v = np.diff(p, axis=0) * self.rate_hz
        speed = float(np.linalg.norm(v, axis=1).max())
        accel = float(np.linalg.norm(np.diff(v, axis=0), axis=1).max() * self.rate_hz) if len(v) > 1 else 0.0
        return speed, accel


def tcp_array_frames(tcp_base: Any, geometry: RobotGeometry) -> np.ndarray:
    """TCP poses (K, 6) (UR pose vectors, base frame) as (K, 4, 4) matrices in the array
    frame: :func:`~calib.bench.devices.robot.mapping.to_array`, batched."""
    tcp = np.asarray(tcp_base, dtype=float).reshape(-1, 6)
    b2a = geometry.base_to_array
    M = np.zeros((len(tcp), 4, 4))
    M[:, :3, :3] = b2a.R @ rotvec_to_matrix(tcp[:, 3:])
    M[:, :3, 3] = tcp[:, :3] @ b2a.R.T + b2a.t
    M[:, 3, 3] = 1.0
    return M


def magnet_poses(tcp_base: Any, geometry: RobotGeometry) -> np.ndarray:
    """The magnet poses (K, 6) (array frame) that TCP poses (K, 6) (base frame) carry:
    :func:`~calib.bench.devices.robot.mapping.magnet_pose_for_tcp`, batched."""
    M = tcp_array_frames(tcp_base, geometry)
    R, t = M[:, :3, :3], M[:, :3, 3]
    return np.concatenate([R @ geometry.magnet_offset_tcp + t, R @ geometry.magnet_axis_tcp], axis=1)


def check_path(path: ServoPath, geometry: RobotGeometry, envelope: SafetyEnvelope) -> None:
    """Every target of ``path`` (the magnet pose recomputed from the TCP, as ``move_to``
    checks a target) and its peak speed and acceleration against the envelope:
    EnvelopeError (``what = "servo path"``) listing every violation."""
    v = check_targets(envelope, tcp_array_frames(path.tcp_base, geometry), magnet_poses(path.tcp_base, geometry))
    speed, accel = path.peak_speed_accel()
    v += check_motion(envelope, speed if speed > 0 else None, accel if accel > 0 else None)
    if v:
        raise EnvelopeError(v, len(path), "servo path")


#: the rate the TCP targets of a trajectory are computed at (:func:`servo_path`); the servo
#: path interpolates between them
MAP_RATE_HZ = 100.0


def _grid(duration_s: float, rate_hz: float) -> np.ndarray:
    """``k / rate_hz`` for t in [0, duration_s], the end included."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    t = np.arange(n) / float(rate_hz)
    return t if t[-1] >= duration_s - 1e-12 else np.r_[t, duration_s]


def servo_path(magnet_poses_at: Callable[[np.ndarray], np.ndarray], duration_s: float,
               geometry: RobotGeometry, envelope: SafetyEnvelope, *, rate_hz: float = SERVO_RATE_HZ,
               map_rate_hz: float = MAP_RATE_HZ, roll_hint: Any = None, name: str = "") -> ServoPath:
    """A trajectory's servo path at ``rate_hz`` for ``t`` in [0, duration_s] (the end
    included), from the magnet poses ``magnet_poses_at(t)`` (t (K,) s -> (K, 6), array frame;
    e.g. ``Trajectory.poses``): the TCP orientations of minimum tilt
    (:func:`plan_tcp_targets`, every target against the envelope) at ``map_rate_hz``, turned
    along the geodesic between them (slerp) at ``rate_hz``, and the TCP placed so that the
    magnet centre is exactly on the trajectory at every target (its axis within the
    interpolation's ~1e-5); every target of that, with the TCP's peak speed and
    acceleration, checked again (:func:`check_path`). One :class:`EnvelopeError` listing
    every violation, before anything is sent."""
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise ValueError(f"servo_path: duration_s must be >= 0, got {duration_s}")
    map_rate_hz = min(float(map_rate_hz), float(rate_hz))
    tc = _grid(duration_s, map_rate_hz)
    # the straight moves between targets are checked by the caller's plan check
    # (calib.config.trajectory.check_trajectory_envelope) at the tracker rate
    _, tcp_array = plan_tcp_targets(np.asarray(magnet_poses_at(tc), dtype=float), geometry, envelope,
                                    roll_hint=roll_hint, check_moves=False)
    qc = matrix_to_quat(np.stack([T.R for T in tcp_array]))
    tf = _grid(duration_s, rate_hz)
    if tc.size > 1:
        i = np.clip(np.searchsorted(tc, tf, side="right") - 1, 0, tc.size - 2)
        f = np.clip((tf - tc[i]) / (tc[i + 1] - tc[i]), 0.0, 1.0)
        R = quat_to_matrix(quat_slerp(qc[i], qc[i + 1], f))
    else:
        R = np.broadcast_to(quat_to_matrix(qc[0]), (tf.size, 3, 3))
    centre = np.asarray(magnet_poses_at(tf), dtype=float)[:, :3]
    p_tcp = centre - R @ geometry.magnet_offset_tcp  # the magnet centre exactly on the trajectory
    a2b = geometry.array_to_base
    tcp_base = np.concatenate([p_tcp @ a2b.R.T + a2b.t, matrix_to_rotvec(a2b.R @ R)], axis=1)
    path = ServoPath(tcp_base, magnet_poses(tcp_base, geometry), float(rate_hz), name)
    check_path(path, geometry, envelope)
    return path


@dataclass
class FollowResult:
    """What :meth:`Robot.follow` did: ``t0_s``/``t_end_s`` on the robot's clock (the motion's
    start and where it ended), ``n_sent`` targets sent (the simulated arm: the path's
    length when complete), ``stopped`` True when a stop request ended it early."""

    t0_s: float
    t_end_s: float
    n_sent: int
    stopped: bool = False


def stop_requested(stop: Any) -> bool:
    """``stop`` as :meth:`Robot.follow` takes it: None, a ``threading.Event`` or a callable."""
    if stop is None:
        return False
    if isinstance(stop, threading.Event):
        return stop.is_set()
    return bool(stop())
