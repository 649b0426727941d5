"""The person at the simulated bench, for the registrations (docs/registration.md): the
:class:`calib.register.touch.Operator` of the simulated bench.

On a real bench the operator jogs the robot's touch probe onto each fiducial of the array
and holds the tracker's pointer on it; the commands only read where the devices say they
are. On the simulated bench this operator does the same against the truth
(:mod:`calib.sim.world`): the arm is jogged so that its probe tip sits on the fiducial where
the array really is (within the arm's repeatability, :meth:`SimRobot.jog_to`), and the
pointer is held on it at a tilt drawn from the seed, seen by a simulated tracker with the
bench's tracker noise.
"""

from __future__ import annotations

import numpy as np

from calib.bench.connect import Bench
from calib.bench.devices.tracker.sim import SimTracker
from pirnet.pose import matrix_to_quat, matrix_to_rotvec, rotvec_to_matrix

#: the TCP (and the pointer) pointing straight down at the array: x along the array's x
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])
#: how far the operator tilts the pointer from straight down (rad), at most
POINTER_TILT_RAD = np.radians(20.0)


class HeldPointer:
    """The tracker's pointer body held still with its tip on a point: the duck type
    :class:`SimTracker` reads (``time_s``, ``body_pose_tracker()``)."""

    def __init__(self, bench: Bench, point_array_m: np.ndarray, tip_m: np.ndarray, rng: np.random.Generator):
        self._plant = bench.plant
        w = rng.normal(size=2)
        w *= rng.uniform(0.0, POINTER_TILT_RAD) / max(np.linalg.norm(w), 1e-12)
        R = rotvec_to_matrix(np.r_[w, rng.uniform(-np.pi, np.pi)]) @ TOOL_DOWN  # body -> array
        origin = np.asarray(point_array_m, float) - R @ np.asarray(tip_m, float)
        array_to_tracker = bench.world.tracker_to_array.inverse()
        self._p = array_to_tracker.apply(origin)
        self._q = matrix_to_quat(array_to_tracker.R @ R)

    @property
    def time_s(self) -> float:
        return float(self._plant.time_s)

    def body_pose_tracker(self) -> tuple[np.ndarray, np.ndarray]:
        return self._p.copy(), self._q.copy()


class SimOperator:
    """Moves the simulated bench's arm and pointer onto fiducials (see the module)."""

    def __init__(self, bench: Bench, seed: int = 0):
        if bench.world is None:
            raise ValueError("SimOperator needs a simulated bench")
        self.bench = bench
        self._rng = np.random.default_rng([bench.cfg.sim.seed, 16, seed])

    def robot_probe_on(self, name: str, point_array_m: np.ndarray) -> bool:
        """Jog the arm until its probe tip ([robot] probe_tip_tcp_m) is on the point (array
        frame, where the array really is), the tool pointing straight down."""
        cfg, world = self.bench.cfg, self.bench.world
        self.bench.plant.set_magnet_present(False)  # the touch probe is on the tool, not the magnet
        origin = np.asarray(point_array_m, float) - TOOL_DOWN @ cfg.robot_probe_tip_tcp_m
        array_to_base = world.base_to_array.inverse()
        pose = np.r_[array_to_base.apply(origin), matrix_to_rotvec(array_to_base.R @ TOOL_DOWN)]
        self.bench.robot.jog_to(pose)
        return True

    def pointer_on(self, name: str, point_array_m: np.ndarray, attempt: int = 0) -> SimTracker:
        """The pointer held with its tip ([tracker] probe_tip_m) on the point: a simulated
        tracker that sees it (body ``[tracker] probe_id``) with the bench's tracker noise."""
        cfg = self.bench.cfg
        held = HeldPointer(self.bench, point_array_m, cfg.tracker_probe_tip_m, self._rng)
        tracker = SimTracker(held, noise_pos_m=cfg.sim.tracker_noise_m, noise_rot_rad=cfg.sim.tracker_noise_rad,
                             rate_hz=cfg.tracker_rate_hz, seed=int(self._rng.integers(2**31)),
                             body_id=cfg.tracker_probe_id or "probe")
        tracker.connect()
        return tracker
