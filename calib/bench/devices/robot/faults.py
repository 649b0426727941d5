"""Robot faults: the robot cannot go on. Each message is one line ending with a hint."""

from __future__ import annotations


class RobotFault(RuntimeError):
    """The robot cannot go on. ``str()`` is one line: what happened, then a hint.

    ``target_index``/``n_targets`` are set by :func:`~calib.bench.devices.robot.base.execute_plan`
    to the plan target that was being approached.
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
