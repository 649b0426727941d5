"""The points of a registration: a probe on each fiducial, where the devices say it is.

The operator puts a probe on each fiducial in turn, and the command reads where the
device says it is:

* the robot's touch probe: the TCP pose over RTDE (``getActualTCPPose``), with the tip at
  ``[robot] probe_tip_tcp_m`` in the TCP frame (0 when the controller's TCP is the tip);
* the tracker's pointer (``[tracker] probe_id``): the mean of a window of samples, with the
  tip at ``[tracker] probe_tip_m`` in the pointer's frame; a pointer that moved while it was
  read is read again.

The operator is a :class:`PromptOperator` at a real bench (Enter when the probe is on the
fiducial, ``s`` to skip it, ``q`` to stop) or :class:`calib.sim.operator.SimOperator` on
the simulated one. Nothing here moves the arm: the operator jogs it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from calib.bench.devices.tracker.base import RigidBodySample, average_pose
from calib.config.registrations import Fiducials
from calib.register import RegistrationError
from pirnet.rigid import Transform

#: a pointer read with a tip scatter above this (RMS, m) was moving: read again (held still,
#: the tip scatters by the tracker's own noise, 0.1–0.3 mm for an optical system at 1–2 m)
POINTER_STILL_M = 1e-3
#: at most this many reads of one fiducial before the registration is refused
POINTER_TRIES = 3


class Operator(Protocol):
    def robot_probe_on(self, name: str, point_array_m: np.ndarray) -> bool:
        """Put the robot's probe tip on the fiducial; False: skip it."""

    def pointer_on(self, name: str, point_array_m: np.ndarray, attempt: int) -> Any:
        """Hold the tracker's pointer on the fiducial; returns the tracker to read (None: skip)."""


@dataclass
class Touched:
    """The fiducials touched: names, where they are (array frame) and where the device saw
    the probe tip (its own frame: the robot base, or the tracker's)."""

    names: list[str]
    array_m: np.ndarray  # (K, 3)
    device_m: np.ndarray  # (K, 3)
    scatter_m: np.ndarray  # (K,) the tip's RMS scatter while it was read (0 for the robot)

    def record(self, device: str) -> dict:
        return {"n_points": len(self.names), "points": list(self.names),
                "points_array_m": self.array_m.tolist(), f"points_{device}_m": self.device_m.tolist()}


def touch_with_robot(robot: Any, tip_tcp_m: np.ndarray, fiducials: Fiducials, operator: Operator,
                     progress: Callable[[str], None] | None = None) -> Touched:
    """Each fiducial: the operator puts the probe on it, the robot says where its tip is."""
    names, arr, dev = [], [], []
    for name, p in zip(fiducials.names, fiducials.points_m):
        if not operator.robot_probe_on(name, p):
            continue
        tcp = Transform.from_pose6(robot.actual_tcp_pose())
        names.append(name)
        arr.append(p)
        dev.append(tcp.apply(tip_tcp_m))
        if progress:
            progress(f"{name}: tip at ({', '.join(f'{x * 1e3:.3f}' for x in dev[-1])}) mm in the robot base")
    return _touched(names, arr, dev, np.zeros(len(names)))


def touch_with_pointer(body_id: str, tip_m: np.ndarray, fiducials: Fiducials, operator: Operator, *,
                       samples: int = 100, progress: Callable[[str], None] | None = None) -> Touched:
    """Each fiducial: the operator holds the pointer on it, the tracker's mean pose of
    ``samples`` says where its tip is; a moving pointer is read again."""
    names, arr, dev, scat = [], [], [], []
    for name, p in zip(fiducials.names, fiducials.points_m):
        for attempt in range(POINTER_TRIES):
            tracker = operator.pointer_on(name, p, attempt)
            if tracker is None:
                break
            got = [s for s in tracker.read_window(body_id, n=samples) if s.valid]
            if len(got) < max(3, samples // 2):
                why = f"the pointer (body {body_id!r}) was seen in {len(got)} of {samples} samples"
            else:
                tips = np.stack([s.point_tracker(tip_m) for s in got])
                spread = float(np.sqrt(np.mean(np.sum((tips - tips.mean(axis=0)) ** 2, axis=1))))
                if spread <= POINTER_STILL_M:
                    avg = average_pose(got)
                    names.append(name)
                    arr.append(p)
                    dev.append(RigidBodySample(0.0, None, None, body_id, avg.position_m, avg.quat_wxyz,
                                               True).point_tracker(tip_m))
                    scat.append(spread)
                    if progress:
                        progress(f"{name}: tip at ({', '.join(f'{x * 1e3:.3f}' for x in dev[-1])}) mm in the "
                                 f"tracker frame, scatter {spread * 1e3:.3f} mm")
                    break
                why = f"the pointer moved while it was read (tip scatter {spread * 1e3:.2f} mm)"
            if progress:
                progress(f"{name}: {why}; hold it still on the fiducial")
        else:
            raise RegistrationError(f"fiducial {name}: {why}, {POINTER_TRIES} times; nothing written")
    return _touched(names, arr, dev, np.asarray(scat))


def _touched(names, arr, dev, scat) -> Touched:
    z = np.zeros((0, 3))
    return Touched(names, np.asarray(arr, float).reshape(-1, 3) if arr else z,
                   np.asarray(dev, float).reshape(-1, 3) if dev else z, scat)


class PromptOperator:
    """The person at a real bench, asked at each fiducial; ``ask(message)`` returns the line
    they typed (Enter: the probe is on it; ``s``: skip; ``q``: stop, nothing is written)."""

    def __init__(self, ask: Callable[[str], str], tracker: Any = None):
        self.ask = ask
        self.tracker = tracker

    def _prompt(self, what: str, name: str, p: np.ndarray) -> bool:
        where = ", ".join(f"{x * 1e3:.1f}" for x in p)
        answer = self.ask(f"{what} fiducial {name} ({where}) mm, then press Enter (s: skip, q: stop)")
        answer = (answer or "").strip().lower()
        if answer == "q":
            raise RegistrationError(f"stopped by the operator at fiducial {name}; nothing written")
        return answer != "s"

    def robot_probe_on(self, name: str, point_array_m: np.ndarray) -> bool:
        return self._prompt("Jog the robot's probe tip onto", name, point_array_m)

    def pointer_on(self, name: str, point_array_m: np.ndarray, attempt: int) -> Any:
        what = "Hold the tracker's pointer tip on" if attempt == 0 else "Hold the pointer still on"
        return self.tracker if self._prompt(what, name, point_array_m) else None
