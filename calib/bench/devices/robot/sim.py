"""A simulated arm with the :class:`~calib.bench.devices.robot.base.Robot` interface."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from calib.bench.devices.robot.base import FollowResult, ServoPath, check_path, stop_requested
from calib.bench.devices.robot.envelope import check_move, checked_motion
from calib.bench.devices.robot.faults import ConnectionLost, ProtectiveStop, RobotFault
from calib.bench.devices.robot.mapping import magnet_pose_for_tcp, tcp_for_magnet, to_array, to_base
from calib.config.devices import RobotGeometry, SafetyEnvelope, number
from pirnet.pose import matrix_to_rotvec, quat_slerp, quat_to_rotvec, rotvec_to_matrix, rotvec_to_quat


class SimRobot:
    """A simulated arm with the :class:`Robot` interface, for the simulated bench and tests.

    Moves are instant; :attr:`sim_time_s` advances by the duration of a trapezoidal-speed
    linear move (distance of the TCP origin, ``speed``, ``accel``). The reached pose is the
    target plus Gaussian position noise of ``repeatability_m`` per axis (and, optionally,
    ``angular_repeatability_rad`` per rotation-vector axis). After each move the plant, if
    given, receives the pose actually reached: ``plant.set_body_pose_array(R, t)`` (the magnet
    frame of :attr:`RobotGeometry.magnet_in_tcp`, in the array frame) when it has that method,
    else ``plant.set_magnet_pose_array(pose6)``.

    Fault injection (0-based move index, counting move_to and follow calls that started a
    motion): ``protective_stop_at_move=k`` / ``connection_lost_at_move=k`` stop the arm halfway
    on move k (a followed path: halfway through its duration) and raise ProtectiveStop /
    ConnectionLost; the fault then stays (every call raises it) until :meth:`reset_faults`,
    as a real arm waits for the operator.

    :meth:`follow` drives a :class:`~calib.bench.devices.robot.base.ServoPath` on the plant's
    clock (:attr:`clock` ``"array"``: the firmware emulator samples the plant at its frame
    times, so that clock is the array's): the plant moves the body along the path
    (:meth:`Plant.follow <calib.sim.plant.Plant.follow>`) and the call returns once the plant
    has produced readings past the path's end — call it from another thread than the one
    reading the array. Without a plant the path takes no time to play and the clock is
    :attr:`sim_time_s`.

    ``world_base_to_array`` is where the array really is for the arm (the simulated bench's
    truth, :mod:`calib.sim.world`; default: where ``geometry`` says): the arm plans with
    ``geometry``, the plant receives the body where the truth puts it. :meth:`jog_to` is the
    operator moving the arm by hand (pendant or freedrive), which no command sends.
    """

    #: how far ahead of the last reading produced a followed path starts, at least (s)
    FOLLOW_LEAD_S = 0.05

    def __init__(self, geometry: RobotGeometry, envelope: SafetyEnvelope, plant: Any = None,
                 repeatability_m: float = 3e-5, seed: int = 0, *, speed: float = 0.05, accel: float = 0.3,
                 angular_repeatability_rad: float = 0.0, start_tcp_base: Any = None,
                 protective_stop_at_move: int | None = None, connection_lost_at_move: int | None = None,
                 world_base_to_array: Any = None):
        self.geometry = geometry
        self.world = geometry if world_base_to_array is None else RobotGeometry(
            world_base_to_array, geometry.magnet_offset_tcp, geometry.magnet_axis_tcp)
        self.envelope = envelope
        self.plant = plant
        self.repeatability_m = number(repeatability_m, "SimRobot: repeatability_m", lo=0.0)
        self.angular_repeatability_rad = number(angular_repeatability_rad, "SimRobot: angular_repeatability_rad",
                                                lo=0.0)
        self.speed, self.accel = checked_motion(envelope, speed, accel)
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
        target, speed, accel = check_move(self, tcp_base_pose6, speed, accel)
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

    @property
    def clock(self) -> str:
        """The clock :meth:`follow`'s times are on: ``"array"`` (the plant's) or ``"sim"``."""
        return "array" if self.plant is not None and hasattr(self.plant, "follow") else "sim"

    def follow(self, path: ServoPath, *, start_s: float | None = None, stop: Any = None,
               started: Callable[[float], Any] | None = None, poll_s: float = 1e-3) -> FollowResult:
        """Drive ``path`` from where the arm is (its first target, within 1 mm; else
        RobotFault, nothing moves) on the plant's clock: from ``t0`` on (``start_s``, or
        :attr:`FOLLOW_LEAD_S` after the plant's last reading, whichever is later) a reading
        at ``t`` sees the body on the path at ``t - t0``, the arm keeping the position error
        it reached the start with. Blocks until the plant's readings pass the end; ``stop``
        holds the body where the path has it at the plant's last reading (the arm stopped)
        and returns ``stopped=True``. An injected fault stops the arm halfway through the
        path's duration and raises it once the readings pass that time."""
        check_path(path, self.geometry, self.envelope)
        self.check_ok()
        start = path.tcp_base[0]
        miss = float(np.linalg.norm(self._pose[:3] - start[:3]))
        if miss > 1e-3:
            raise RobotFault(f"follow: the arm is {miss * 1e3:.1f} mm from the path's first target",
                             "move_to the path's first target first")
        k = self.n_moves
        self.n_moves += 1
        self.commanded.append(path.tcp_base[-1].copy())
        offset = self._pose[:3] - start[:3]  # the repeatability error the arm arrived with
        fault = k in (self.protective_stop_at_move, self.connection_lost_at_move)
        t_stop = path.duration_s / 2.0 if fault else path.duration_s

        def tcp(tau: float) -> np.ndarray:
            pose = path.tcp_at(min(max(tau, 0.0), t_stop))
            pose[:3] += offset
            return pose

        plant = self.plant if self.clock == "array" else None
        if plant is None:  # nothing samples the motion: it plays out at once
            t0 = self.sim_time_s if start_s is None else max(float(start_s), self.sim_time_s)
            if started is not None:
                started(t0)
            self.sim_time_s = t0 + t_stop
            self._pose = tcp(t_stop)
            self._inform_plant()
            return self._follow_end(k, t0, t_stop, len(path), fault, stopped=False)

        magnet = self.geometry.magnet_in_tcp

        def body(tau: float) -> tuple[np.ndarray, np.ndarray]:
            T = to_array(tcp(tau), self.world) @ magnet
            return T.R, T.t

        t0 = plant.follow(body, start_s=start_s, lead_s=max(self.FOLLOW_LEAD_S, 0.0))
        if started is not None:
            started(t0)
        end = t0 + t_stop
        stopped = False
        while plant.time_s < end:
            if stop_requested(stop):
                stopped = True
                break
            if isinstance(stop, threading.Event):
                stop.wait(poll_s)
            else:
                time.sleep(poll_s)
        # the body stays where the arm stopped: at the plant's last reading (nothing later
        # has been produced yet), or at the end of what it played
        t_here = min(plant.hold(), end) if stopped else plant.hold(end)
        played = max(t_here - t0, 0.0)  # a stop before the start: the arm never left
        self._pose = tcp(played)
        if stopped:
            self.stops += 1
        self.sim_time_s += played
        n_sent = int(round(played * path.rate_hz)) + 1
        return self._follow_end(k, t0, played, min(n_sent, len(path)), fault and not stopped,
                                stopped=stopped)

    def _follow_end(self, k: int, t0: float, played_s: float, n_sent: int, fault: bool, *,
                    stopped: bool) -> FollowResult:
        if fault:
            if k == self.protective_stop_at_move:
                self._fault = ProtectiveStop(f"simulated protective stop on move {k} "
                                             f"({played_s:.3f} s into the path)")
            else:
                self._fault = ConnectionLost(f"simulated loss of connection on move {k} "
                                             f"({played_s:.3f} s into the path)")
                self.connected = False
            self._fault.at_s = t0 + played_s  # when, on the robot's clock
            raise self._fault
        return FollowResult(t0, t0 + played_s, n_sent, stopped)

    def _inform_plant(self) -> None:
        """Tell the plant where the tool is: the full body pose (TCP ∘ magnet frame) when it
        takes one, so the roll about the magnet axis is known too; else the magnet pose."""
        if self.plant is None:
            return
        if hasattr(self.plant, "set_body_pose_array"):
            body = to_array(self._pose, self.world) @ self.geometry.magnet_in_tcp
            self.plant.set_body_pose_array(body.R, body.t)
        else:
            self.plant.set_magnet_pose_array(magnet_pose_for_tcp(to_array(self._pose, self.world), self.geometry))

    def jog_to(self, tcp_base_pose6: Any) -> np.ndarray:
        """The operator jogs the arm to a TCP pose (base frame) by hand: no envelope check (our
        code sends nothing; the operator watches the arm), no fault injection. The arm gets
        there within its repeatability, as after a move; returns the pose reached."""
        self.check_ok()
        reached = np.asarray(tcp_base_pose6, dtype=float).reshape(6).copy()
        if self.repeatability_m > 0:
            reached[:3] += self._rng.normal(0.0, self.repeatability_m, 3)
        self._pose = reached
        self._inform_plant()
        return reached.copy()

    def reset_faults(self) -> None:
        """The operator cleared the fault (and the connection is back)."""
        self._fault = None
        self.connected = True

    def stop(self) -> None:
        self.stops += 1

    def close(self) -> None:
        self.connected = False


def _halfway(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The UR pose half-way between two: mid-point, and orientation half-way along the geodesic."""
    q = quat_slerp(rotvec_to_quat(a[3:]), rotvec_to_quat(b[3:]), 0.5)
    return np.concatenate([(a[:3] + b[:3]) / 2.0, quat_to_rotvec(q)])
