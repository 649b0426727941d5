"""`calib bench check`: connect to each device and report whether the bench is ready.

Reports the registrations' age and residuals (their records in the bench file), the array
link's frame rate and health, the noise of every sensor and the
background field (with the magnet parked), the saturation margin at the plan's closest
pose, the tracker's rate and jitter, and whether the plan fits the safety envelope.
"""

from __future__ import annotations

import datetime as dt
import time
from dataclasses import dataclass, field

import numpy as np

from calib.bench.connect import open_bench
from calib.bench.devices.array_link import ArrayLinkError
from calib.bench.devices.robot.envelope import EnvelopeError, park_tcp_target, plan_tcp_targets
from calib.bench.devices.robot.faults import RobotFault
from calib.bench.devices.tracker.base import TrackerError
from calib.config.bench import BenchConfig
from calib.config.plan import Plan
from calib.config.registrations import REGISTRATIONS
from calib.errors import CalibError
from calib.messages import one_line
from pirnet.forward import DipoleModel
from pirnet.rigid import Transform


class BenchUnreachable(CalibError):
    """A device of the bench that cannot be opened or read (exit 3, as a collection the bench
    stopped); one line."""

    exit_code = 3


@dataclass
class Check:
    name: str
    ok: bool
    value: str
    detail: str = ""


@dataclass
class BenchReport:
    checks: list[Check] = field(default_factory=list)
    noise_T: np.ndarray | None = None  # (N, 3) per sensor and axis
    background_T: np.ndarray | None = None  # (N, 3)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def add(self, *a, **kw) -> None:
        self.checks.append(Check(*a, **kw))


#: a registration older than this is flagged: arrays, trackers and tools get knocked and moved
REGISTRATION_MAX_AGE_DAYS = 90.0


def registration_checks(cfg: BenchConfig, now: dt.datetime | None = None) -> list[Check]:
    """One row per registration: its age, method and residuals from its record, whether the
    file's value is still the one recorded (a later hand edit is flagged), and, with no
    record, that it was entered by hand (a fault on a real bench, where nothing else checks
    it)."""
    rows = []
    values = {"robot_array": lambda: _robot_value(cfg), "tracker_array": lambda: _tracker_value(cfg),
              "body_magnet": lambda: _magnet_value(cfg)}
    for name, (what, key, command) in REGISTRATIONS.items():
        rec = cfg.registrations.get(name)
        label = f"registration {name} ({key})"
        if rec is None:
            sim = cfg.kind == "sim"
            rows.append(Check(label, sim, "no record: entered by hand",
                              "" if sim else f"measure {what} with {command}"))
            continue
        age = rec.age_days(now)
        res = []
        if rec.rms_m is not None:
            res.append(f"RMS {rec.rms_m * 1e3:.3f} mm")
        if rec.worst_m is not None:
            res.append(f"worst {rec.worst_point or '?'} {rec.worst_m * 1e3:.3f} mm")
        if rec.n_points is not None:
            res.append(f"{rec.n_points} points")
        edited = rec.value is not None and not _same_value(rec.value, values[name]())
        ok = age <= REGISTRATION_MAX_AGE_DAYS and not edited
        detail = []
        if age > REGISTRATION_MAX_AGE_DAYS:
            detail.append(f"older than {REGISTRATION_MAX_AGE_DAYS:g} days: measure it again ({command})")
        if edited:
            detail.append(f"{key} was edited after this registration: measure it again, or remove the record")
        rows.append(Check(label, ok, f"{_age_text(age)} old, {rec.method or 'method not recorded'}"
                          + (f"; {', '.join(res)}" if res else ""), "; ".join(detail)))
    return rows


def _age_text(days: float) -> str:
    if days < 1.0 / 24:
        return f"{max(days * 1440, 0):.0f} min"
    if days < 2:
        return f"{days * 24:.1f} h"
    return f"{days:.0f} days"


def _robot_value(cfg: BenchConfig) -> dict:
    b2a = cfg.geometry.base_to_array
    return {"base_to_array": b2a.to_pose6(), "array_in_base": b2a.inverse().to_pose6(),
            "base_to_array_matrix": b2a.matrix, "array_in_base_matrix": b2a.inverse().matrix}


def _tracker_value(cfg: BenchConfig) -> dict:
    T = cfg.registration.tracker_to_array
    return {"translation_m": T.t, "quat_wxyz": T.quat_wxyz, "rotation_matrix": T.R}


def _magnet_value(cfg: BenchConfig) -> dict:
    r = cfg.registration
    return {"offset_m": r.magnet_offset_body_m, "axis": r.magnet_axis_body}


def _same_value(recorded: object, now: dict, tol: float = 1e-8) -> bool:
    """Whether every key of the recorded value still holds in the file (a quaternion up to
    its sign; a pose vector or a matrix as the file's form)."""
    if not isinstance(recorded, dict):
        return False
    for k, v in recorded.items():
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            return False
        ref = now.get(f"{k}_matrix") if a.shape == (4, 4) else now.get(k)
        if ref is None:
            return False
        ref = np.asarray(ref, dtype=float)
        if a.shape != ref.shape:
            return False
        if k == "quat_wxyz" and np.allclose(a, -ref, atol=tol):
            continue
        if k in ("base_to_array", "array_in_base"):  # the same rotation, any rotation-vector form
            A, B = Transform.from_pose6(a), Transform.from_pose6(ref)
            if np.allclose(A.matrix, B.matrix, atol=tol):
                continue
            return False
        if not np.allclose(a, ref, atol=tol):
            return False
    return True


def check_bench(cfg: BenchConfig, plan: Plan, *, frames: int = 200) -> BenchReport:
    rep = BenchReport()
    rep.checks.extend(registration_checks(cfg))
    # the plan first: nothing moves for a plan that leaves the envelope
    try:
        tcp, _ = plan_tcp_targets(plan.poses, cfg.geometry, cfg.envelope, speed=cfg.speed_m_s,
                                  accel=cfg.accel_m_s2)
        park = park_tcp_target(cfg.park_pose, cfg.geometry, cfg.envelope, source=str(cfg.path))
        rep.add("plan fits the safety envelope", True, f"{plan.n_configs} targets")
    except EnvelopeError as e:
        rep.add("plan fits the safety envelope", False, f"{len(e.violations)} violations", str(e))
        park = None
    # saturation margin at the closest pose, from the nominal model
    model = DipoleModel.for_magnet(cfg.array, cfg.magnet)
    B = model.field(plan.poses)
    peak = np.abs(B).max(axis=(1, 2))
    k = int(np.argmax(peak))
    fs = cfg.array.full_scale_T
    margin = 1.0 - peak[k] / fs
    rep.add("saturation margin at the closest pose", margin > 0.1,
            f"{margin * 100:.0f} % (peak {peak[k] * 1e6:.0f} µT of {fs * 1e6:.0f} µT)",
            f"configuration {k} at z = {plan.poses[k, 2] * 1e3:.0f} mm"
            + ("" if margin > 0 else ": readings will saturate; use the ±8 G range or a higher plan"))
    try:
        _device_checks(cfg, rep, park, frames)
    except (RobotFault, TrackerError, ArrayLinkError) as e:
        raise BenchUnreachable(f"--bench {cfg.path}: the bench could not be checked: {one_line(e)}") from None
    return rep


def _device_checks(cfg: BenchConfig, rep: BenchReport, park, frames: int) -> None:
    """The checks that talk to the devices: the link's rate, integrity and noise, the
    background field, the tracker, the robot."""
    fs = cfg.array.full_scale_T
    with open_bench(cfg) as bench:
        if park is not None:
            bench.robot.move_to(park)
        link = bench.link
        link.flush_input()
        t0 = time.monotonic()
        burst = link.read_burst(frames, timeout_s=max(5.0, 3 * frames / cfg.rate_hz))
        wall = time.monotonic() - t0
        span = float(burst.mcu_time_s[-1] - burst.mcu_time_s[0])
        rate = (frames - 1) / span if span > 0 else float("nan")
        rep.add("array frame rate (MCU clock)", abs(rate - cfg.rate_hz) < 0.05 * cfg.rate_hz,
                f"{rate:.1f} Hz (configured {cfg.rate_hz:g} Hz)",
                f"{frames} frames read in {wall:.2f} s of host time")
        st = link.stats.as_dict()
        bad = st["crc_errors"] + st["header_errors"]
        rep.add("serial link integrity", bad == 0 and st["frames_lost"] == 0,
                f"{st['frames_ok']} frames, {bad} bad, {st['frames_lost']} lost, "
                f"{st['duplicates']} duplicates")
        noise = burst.B_T.std(axis=0, ddof=1)
        rep.noise_T = noise
        rep.background_T = burst.B_T.mean(axis=0)
        worst = np.unravel_index(np.argmax(noise), noise.shape)
        med = float(np.median(noise))
        rep.add("sensor noise (magnet parked)", bool(noise.max() < 5 * med and med < 2e-6),
                f"median {med * 1e6:.2f} µT, worst {noise.max() * 1e6:.2f} µT "
                f"(sensor {cfg.array.label(worst[0])}, axis {'xyz'[worst[1]]})")
        stuck = np.flatnonzero((noise == 0).all(axis=1))
        if stuck.size:
            rep.add("sensors responding", False, f"{stuck.size} sensor(s) with constant output",
                    f"sensors {', '.join(cfg.array.label(i) for i in stuck)}")
        bg = np.linalg.norm(rep.background_T, axis=1)
        rep.add("background field (magnet parked)", bool(bg.max() < 0.5 * fs),
                f"|B| median {np.median(bg) * 1e6:.1f} µT, max {bg.max() * 1e6:.1f} µT")
        samples = bench.tracker.read_window(cfg.tracker_body, n=100)
        good = [s for s in samples if s.valid]
        if good:
            pos = np.stack([s.position_m for s in good])
            jitter = float(np.linalg.norm(pos.std(axis=0, ddof=1)))
            ts = [s.system_time for s in good if s.system_time is not None]
            steps = np.diff(ts)
            steps = steps[steps > 0]
            trate = 1.0 / float(np.median(steps)) if steps.size else float("nan")
            rate_txt = (f"{trate:.0f} Hz" if cfg.kind == "real"
                        else f"simulated at {cfg.tracker_rate_hz:g} Hz")
            rep.add("tracker", len(good) >= 90, f"{len(good)}/100 valid samples, {rate_txt}, "
                    f"jitter {jitter * 1e3:.3f} mm")
        else:
            rep.add("tracker", False, "no valid sample", f"is body {cfg.tracker_body!r} visible?")
        bench.robot.check_ok()
        rep.add("robot", True, "connected, no protective stop")
