"""Universal Robots arm over ur-rtde (``rtde_control`` / ``rtde_receive``), see docs/robot.md §6."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from calib.bench.devices.robot.base import FollowResult, ServoPath, check_path, stop_requested
from calib.bench.devices.robot.envelope import check_move, checked_motion
from calib.bench.devices.robot.faults import (
    ConnectionLost,
    EmergencyStop,
    MoveFailed,
    PoseMismatch,
    ProtectiveStop,
    RobotFault,
)
from calib.config.devices import RobotGeometry, SafetyEnvelope, integer, number
from calib.messages import one_line
from pirnet.pose import rotation_angle, rotvec_to_matrix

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
# servoL's smoothing and gain (ur-rtde's ranges: [0.03, 0.2] s, [100, 2000]; its examples' values)
SERVO_LOOKAHEAD_S = 0.1
SERVO_GAIN = 300.0


def _rotation_angle_deg(rv_a: Any, rv_b: Any) -> float:
    """Angle (deg) between the orientations of two UR rotation vectors."""
    Ra, Rb = rotvec_to_matrix(np.asarray(rv_a, float)), rotvec_to_matrix(np.asarray(rv_b, float))
    return math.degrees(float(rotation_angle(Ra.T @ Rb)))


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

    :meth:`follow` streams a servo path with ``servoL`` at the controller's rate
    (``getStepTime()``: 500 Hz e-series, 125 Hz CB-series), one target per period
    (``initPeriod`` / ``waitPeriod``); every target is checked against the envelope before
    the first is sent, the safety state after each, and the arm is decelerated with
    ``servoStop(stop_accel)`` (``stopL``, then ``stopScript``, if that fails) at the end, on a
    stop request, a fault or Ctrl-C. A lost connection during a path is not resumed (the
    path is timed): ConnectionLost.

    ``receive_only=True`` connects only the receive interface: the arm can be read (its TCP
    pose, its safety state) while the operator jogs it on the pendant, and nothing can be
    sent (no control script runs on the controller); a move raises RobotFault.
    """

    clock = "host"  # follow's times: time.monotonic() on this computer

    def __init__(self, host: str, geometry: RobotGeometry, envelope: SafetyEnvelope, speed: float = 0.05,
                 accel: float = 0.3, control_factory: Callable[[str], Any] | None = None,
                 receive_factory: Callable[[str], Any] | None = None, reconnect_attempts: int = 3, *,
                 reconnect_delay_s: float = 1.0, pos_tol_m: float = 5e-4, angle_tol_deg: float = 0.5,
                 stop_accel: float = 10.0, sleep: Callable[[float], Any] = time.sleep,
                 receive_only: bool = False):
        self.host = host
        self.receive_only = bool(receive_only)
        self.geometry = geometry
        self.envelope = envelope
        self.speed, self.accel = checked_motion(envelope, speed, accel)
        self._control_factory = control_factory
        self._receive_factory = receive_factory
        self.reconnect_attempts = integer(reconnect_attempts, "URRobot: reconnect_attempts", lo=0)
        self.reconnect_delay_s = number(reconnect_delay_s, "URRobot: reconnect_delay_s", lo=0.0)
        self.pos_tol_m = number(pos_tol_m, "URRobot: pos_tol_m", above=0.0)
        self.angle_tol_deg = number(angle_tol_deg, "URRobot: angle_tol_deg", above=0.0)
        self.stop_accel = number(stop_accel, "URRobot: stop_accel", above=0.0)
        self._sleep = sleep
        self._ctrl: Any = None
        self._recv: Any = None
        self.reconnects = 0  # successful reconnections so far

    # connection -----------------------------------------------------------------------
    def connect(self) -> None:
        if self._recv is not None:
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
            if not self.receive_only:
                self._ctrl = cf(self.host)
        except RuntimeError as e:
            self._close_quietly()
            raise ConnectionLost(f"cannot connect to the UR controller at {self.host}: {one_line(e)}",
                                 "check the address, that the arm is powered on and in remote control "
                                 "mode, and that no other program holds the RTDE interface") from e

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require(self) -> None:
        if self._recv is None or (self._ctrl is None and not self.receive_only):
            raise RobotFault(f"UR robot at {self.host} is not connected", "call connect() first")

    def _require_control(self) -> None:
        if self.receive_only:
            raise RobotFault(f"UR robot at {self.host} is connected to be read only: nothing can be sent")

    def _interfaces(self) -> tuple:
        return tuple(i for i in (self._recv, self._ctrl) if i is not None)

    def _connected(self) -> bool:
        try:
            return all(bool(i.isConnected()) for i in self._interfaces())
        except RuntimeError:
            return False

    def _reconnect(self, cause: BaseException | None = None) -> None:
        last: BaseException | None = cause
        for attempt in range(self.reconnect_attempts):
            try:
                for iface in self._interfaces():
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
        why = f" (last error: {one_line(last)})" if last is not None else ""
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
                raise RobotFault(f"{name}() failed: {one_line(e)}") from e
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
        pose, speed, accel = check_move(self, tcp_base_pose6, speed, accel)
        self._require_control()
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
                    raise MoveFailed(f"moveL to {_fmt_pose(target)} raised: {one_line(e)}") from e
                if attempt:
                    raise ConnectionLost(f"lost the connection to the UR controller at {self.host} "
                                         "again while resending the move") from e
                self._reconnect(e)
                self.check_ok()
        raise AssertionError("unreachable")

    # trajectories ------------------------------------------------------------------------
    def step_time_s(self) -> float:
        """The controller's period (s): ``getStepTime()`` (0.002 on e-series, 0.008 on CB3)."""
        self._ensure_connection()
        try:
            dt = float(self._ctrl.getStepTime())
        except RuntimeError as e:
            raise RobotFault(f"getStepTime() failed: {one_line(e)}") from e
        if not (math.isfinite(dt) and 0.0 < dt <= 0.1):
            raise RobotFault(f"getStepTime() returned {dt!r}, not the controller's period",
                             "check the ur-rtde control interface (reconnect and resume)")
        return dt

    def follow(self, path: ServoPath, *, start_s: float | None = None, stop: Any = None,
               started: Callable[[float], Any] | None = None, lookahead_time: float = SERVO_LOOKAHEAD_S,
               gain: float = SERVO_GAIN) -> FollowResult:
        """Stream ``path`` with servoL, one target per controller period, from the arm's
        pose (it must be at the first target within ``pos_tol_m`` / ``angle_tol_deg``:
        :meth:`move_to` it first). The path is resampled to the controller's rate and every
        target checked against the envelope before the first is sent (EnvelopeError, nothing
        sent). ``start_s`` (``time.monotonic()``) waits until then; ``started(t0)`` is called
        just before the first servoL. Returns when the last target was sent (the arm then
        decelerated to rest), or ``stopped=True`` at a stop request; a fault stops the arm
        and raises (``e.at_s``: when, on this computer's clock)."""
        self._require_control()
        dt = self.step_time_s()
        path = path.resampled(1.0 / dt, self.geometry)
        check_path(path, self.geometry, self.envelope)  # the robot never receives a pose outside
        self.check_ok()
        here = self.actual_tcp_pose()
        first = path.tcp_base[0]
        dpos = float(np.linalg.norm(here[:3] - first[:3]))
        dang = _rotation_angle_deg(here[3:], first[3:])
        if dpos > self.pos_tol_m or dang > self.angle_tol_deg:
            raise RobotFault(f"follow: the arm is {dpos * 1e3:.2f} mm / {dang:.2f}° from the path's first "
                             "target", "move_to the path's first target first")
        if start_s is not None:
            while (wait := float(start_s) - time.monotonic()) > 0:
                self._sleep(min(wait, 0.05))
        ctrl = self._ctrl
        sent, stopped = 0, False
        t0 = time.monotonic()
        if started is not None:
            started(t0)
        try:
            for pose in path.tcp_base:
                if stop_requested(stop):
                    stopped = True
                    break
                period = ctrl.initPeriod()
                ok = ctrl.servoL([float(x) for x in pose], self.speed, self.accel, dt, lookahead_time, gain)
                sent += 1
                if not self._connected():
                    raise ConnectionLost(f"lost the connection to the UR controller at {self.host} after "
                                         f"{sent} of {len(path)} servo targets (a timed path is not resumed)")
                self.check_ok()  # a protective or emergency stop ends the path here
                if not ok:
                    raise MoveFailed(f"servoL returned False after {sent} of {len(path)} targets with the arm "
                                     "in a normal safety mode (the ur-rtde control script stopped)")
                ctrl.waitPeriod(period)
        except BaseException as e:
            self._servo_stop()
            if isinstance(e, RobotFault):
                e.at_s = time.monotonic()
                raise
            if isinstance(e, RuntimeError):
                fault = (ConnectionLost if not self._connected() else MoveFailed)(
                    f"servoL failed after {sent} of {len(path)} targets: {one_line(e)}")
                fault.at_s = time.monotonic()
                raise fault from e
            raise
        self._servo_stop()
        return FollowResult(t0, time.monotonic(), sent, stopped)

    def _servo_stop(self) -> None:
        """Leave servo mode decelerating at ``stop_accel``; stopL / stopScript if that fails."""
        try:
            if self._ctrl.servoStop(self.stop_accel) is not False:
                return
        except Exception:
            pass
        self.stop()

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


def _fmt_pose(p: Any) -> str:
    p = np.asarray(p, dtype=float)
    return "[" + ", ".join(f"{x:.4f}" for x in p) + "]"

