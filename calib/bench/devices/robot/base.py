"""What the collection workflow needs of a robot, and the plan loop over it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from calib.bench.devices.robot.envelope import plan_tcp_targets
from calib.bench.devices.robot.faults import RobotFault
from calib.config.devices import RobotGeometry, SafetyEnvelope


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
