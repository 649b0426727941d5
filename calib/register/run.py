"""The three `calib register` commands' work: devices opened, points taken, fitted.

Each returns the :class:`~calib.register.outcome.Outcome` list to write and notes to show;
a refusal is a :class:`~calib.register.RegistrationError` and nothing is written. The
operator is the person at a real bench (``ask(message) -> the line typed``) or, on the
simulated bench, :class:`calib.sim.operator.SimOperator`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from calib.bench.connect import open_for_registration
from calib.bench.devices.robot.envelope import EnvelopeError
from calib.bench.devices.robot.faults import RobotFault
from calib.bench.devices.tracker.base import TrackerError
from calib.config.bench import BenchConfig
from calib.config.loader import load_toml
from calib.config.registrations import Fiducials, parse_fiducials
from calib.errors import UserError
from calib.register import RegistrationError
from calib.register.fits import fit_loop, fit_points, hand_eye_targets, record_hand_eye
from calib.register.outcome import Outcome, robot_array_outcome, tracker_array_outcome
from calib.register.touch import PromptOperator, touch_with_pointer, touch_with_robot
from pirnet.pose import axis_angle_between


def _operator(bench, ask: Callable[[str], str] | None) -> Any:
    if bench.world is not None:
        from calib.sim.operator import SimOperator

        return SimOperator(bench)
    if ask is None:
        raise RegistrationError("a real bench needs the operator at each fiducial: run the command "
                                "interactively")
    return PromptOperator(ask, bench.tracker)


class _devices:
    """Open the devices; device faults become one-line refusals (nothing written)."""

    def __init__(self, cfg: BenchConfig, **kw):
        self.cfg, self.kw = cfg, kw

    def __enter__(self):
        try:
            self.bench = open_for_registration(self.cfg, **self.kw)
        except (RobotFault, TrackerError) as e:
            raise RegistrationError(f"{e}; nothing written") from None
        return self.bench

    def __exit__(self, kind, e, tb):
        self.bench.close()
        if isinstance(e, (RobotFault, TrackerError)):
            raise RegistrationError(f"{e}; the arm is stopped; nothing written") from None
        if isinstance(e, EnvelopeError):
            raise RegistrationError(f"{e}; nothing written") from None
        return False


def fiducials_for(cfg: BenchConfig, path=None) -> Fiducials:
    """The array's fiducials: the [fiducials] table of the file ``path`` (--fiducials), else
    the bench file's."""
    if path is not None:
        t = load_toml(path)
        t.unknown({"fiducials"})
        return parse_fiducials(t.table("fiducials"))
    if cfg.fiducials is None:
        raise UserError(f"{cfg.path}: no [fiducials] table: list the array's fiducials there (names, points_m in "
                        "the array frame), or give --fiducials FILE.toml")
    return cfg.fiducials


#: --method hand-eye's --poses and --max-tilt-deg when not given
HAND_EYE_POSES, HAND_EYE_TILT_DEG = 15, 30.0


def tracker_array_method(method: str, *, fiducials, poses: int | None, max_tilt_deg: float | None
                         ) -> tuple[int, float]:
    """``calib register tracker-array``'s options for the method it runs: each option of the
    other method refused in one line (none is silently ignored); hand-eye's poses and tilt."""
    if method == "probe":
        for option, value in (("--poses", poses), ("--max-tilt-deg", max_tilt_deg)):
            if value is not None:
                raise UserError(f"{option} is for --method hand-eye; --method probe measures the fiducials")
        return HAND_EYE_POSES, HAND_EYE_TILT_DEG
    if fiducials is not None:
        raise UserError("--fiducials is for --method probe; hand-eye uses no fiducials")
    return (HAND_EYE_POSES if poses is None else poses,
            HAND_EYE_TILT_DEG if max_tilt_deg is None else max_tilt_deg)


def register_robot_array(cfg: BenchConfig, fiducials: Fiducials, *, max_rms_m: float,
                         ask: Callable[[str], str] | None = None,
                         say: Callable[[str], None] | None = None) -> tuple[list[Outcome], list[str]]:
    """The operator puts the robot's touch probe on each fiducial; Kabsch of the tips (base)
    onto the fiducials (array) gives ``base_to_array``."""
    with _devices(cfg, robot="read") as bench:
        touched = touch_with_robot(bench.robot, cfg.robot_probe_tip_tcp_m, fiducials, _operator(bench, ask), say)
    T, rec = fit_points(touched, "base", max_rms_m, "--max-rms-mm")
    return [robot_array_outcome(cfg, T, "fiducials (robot touch probe)", rec)], []


def register_tracker_probe(cfg: BenchConfig, fiducials: Fiducials, *, max_rms_m: float, samples: int,
                           ask: Callable[[str], str] | None = None,
                           say: Callable[[str], None] | None = None) -> tuple[list[Outcome], list[str]]:
    """The operator holds the tracker's pointer on each fiducial; Kabsch of the tips
    (tracker frame) onto the fiducials gives ``tracker_to_array``."""
    if cfg.tracker_probe_id is None:
        raise RegistrationError(f"{cfg.path}: [tracker] probe_id is not set: name the pointer's rigid body "
                                "(and probe_tip_m, its tip in the body's frame), or use --method hand-eye")
    with _devices(cfg, tracker=True) as bench:
        touched = touch_with_pointer(cfg.tracker_probe_id, cfg.tracker_probe_tip_m, fiducials,
                                     _operator(bench, ask), samples=samples, progress=say)
    T, rec = fit_points(touched, "tracker", max_rms_m, "--max-rms-mm")
    rec["tip_scatter_m"] = touched.scatter_m.tolist()
    return [tracker_array_outcome(cfg, T, "fiducials (tracker pointer)", rec)], []


def register_hand_eye(cfg: BenchConfig, *, n_poses: int, max_tilt_rad: float, samples: int, max_rms_m: float,
                      say: Callable[[str], None] | None = None,
                      progress: Callable[[int, int], None] | None = None) -> tuple[list[Outcome], list[str]]:
    """The robot carries the tracked body through ``n_poses`` poses (checked whole against
    the envelope first); the hand–eye loop gives the tracker in the robot base and the body
    on the TCP, and through ``[robot] array_in_base`` the tracker in the array."""
    if max_tilt_rad > math.radians(cfg.envelope.max_tilt_deg):
        raise RegistrationError(f"--max-tilt-deg {math.degrees(max_tilt_rad):g} is over the envelope's "
                                f"max_tilt_deg {cfg.envelope.max_tilt_deg:g} in {cfg.path}")
    try:
        targets = hand_eye_targets(cfg, n_poses, max_tilt_rad)
    except EnvelopeError as e:
        raise RegistrationError(f"{e}; nothing moved") from None
    notes = []
    rec_robot = cfg.registrations.get("robot_array")
    if rec_robot is None:
        notes.append(f"[robot] array_in_base of {cfg.path} has no registration record: the tracker's "
                     "registration is only as good as it (calib register robot-array first)")
    with _devices(cfg, robot="drive", tracker=True) as bench:
        if say:
            say(f"moving the arm through {len(targets)} poses (tilts up to {math.degrees(max_tilt_rad):.0f}°)")
        tcp, body, rec = record_hand_eye(bench.robot, bench.tracker, cfg.tracker_body, targets,
                                         samples=samples, progress=progress)
    fit, rec_fit = fit_loop(tcp, body, max_rms_m, "--max-rms-mm")
    rec.update(rec_fit)
    rec["uses_base_to_array"] = cfg.geometry.base_to_array.to_pose6().tolist()
    T = cfg.geometry.base_to_array @ fit.tracker_to_base
    # the magnet on the TCP the fit implies, against the robot's own idea of it
    reg = cfg.registration
    centre = fit.body_to_tcp.apply(reg.magnet_offset_body_m)
    axis = fit.body_to_tcp.apply_vector(reg.magnet_axis_body)
    d = float(np.linalg.norm(centre - cfg.geometry.magnet_offset_tcp))
    a = math.degrees(float(axis_angle_between(axis, cfg.geometry.magnet_axis_tcp)))
    notes.append(f"the body on the TCP and [tracker.body_to_magnet] put the magnet at "
                 f"({', '.join(f'{x * 1e3:.3f}' for x in centre)}) mm, axis "
                 f"({', '.join(f'{x:.4f}' for x in axis)}) in the TCP frame: {d * 1e3:.3f} mm and {a:.3f}° from "
                 "[robot] magnet_offset_tcp_m / magnet_axis_tcp (left as they are: they only aim the arm)")
    return [tracker_array_outcome(cfg, T, f"hand-eye ({len(tcp)} poses)", rec)], notes
