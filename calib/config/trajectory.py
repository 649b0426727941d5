"""Trajectory plans (``procedures/trajectories/*.toml``): a continuous magnet motion, declared.

A trajectory is what the robot drives while the array streams (dynamic tracking, the paper's
§IV-D/E): the magnet's nominal 5-DoF pose as a function of time, in the array frame, SI
(``_m``, ``_s``, ``_hz``; angles ``_deg``). Every problem is one line naming the file and the
key (:mod:`calib.config.loader`)::

    [trajectory]
    name = "circle"
    kind = "circle"            # hold | line | circle | lissajous | withdrawal
    duration_s = 20.0
    sensor_rate_hz = 200.0     # default 200: the QMC5883L's maximum output rate
    tracker_rate_hz = 100.0    # default 100
    ramp_s = 1.0               # smooth start and stop (default min(1 s, duration / 4))

    [trajectory.circle]        # the kind's own table (keys below)
    ...

    [trajectory.axis]
    law = "tangent"            # tangent | fixed (axis) | tumble (axis, about, sweep_deg)

**Motion.** Each kind is a geometric curve ``p(u)``, ``u`` in [0, 1], traversed by a
progression ``s(t)`` from 0 to 1 whose speed rises and falls as a half cosine over ``ramp_s``
at the start and the end and is constant in between: velocity and acceleration are
continuous and finite everywhere (zero at both ends), so no limit of the robot is asked for
an infinite acceleration. ``line`` maps ``s`` to ``u`` back and forth (``passes``) with a
cosine, so the turns are smooth too.

**Kinds** (their table's keys):

* ``hold`` — a static pose (the jitter test): ``position_m``; the axis law must be ``fixed``.
* ``line`` — ``start_m``, ``end_m``, ``passes`` (1: start to end; 2: and back; …).
* ``circle`` — ``centre_m``, ``radius_m``, ``normal`` (default +z), ``turns``, ``start_deg``
  (from the in-plane x direction: +x projected on the plane, or +y when the normal is x).
* ``lissajous`` — ``centre_m``, ``amplitude_m`` (3), ``cycles`` (3: periods per axis over the
  trajectory), ``phase_deg`` (3).
* ``withdrawal`` — the in vivo test: ``points_m`` (waypoints of a curved centreline, a
  natural cubic spline through them, chord-length parametrized), ``wave_amplitude_m``,
  ``wave_cycles`` (a slight sinusoidal waviness across the path) and ``wave_direction`` (the
  direction of the waves, made perpendicular to the path).

**Axis laws**: ``tangent`` — along the curve's tangent (the direction of increasing ``u``;
refused where the curve stops); ``fixed`` — ``axis``; ``tumble`` — ``axis`` turned about
``about`` by ``sweep_deg`` over the trajectory, following the same smooth progression.

:func:`trajectory_as_plan` gives the poses at the tracker rate as a collection
:class:`~calib.config.plan.Plan` (for the checks that take plans) and
:func:`check_trajectory_envelope` runs the robot's envelope check on them with the
trajectory's own peak speed and acceleration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.config.loader import PROCEDURES_DIR, ProcedureError, Table, load_toml
from calib.config.plan import Plan
from calib.config.sim import QMC5883L_MAX_RATE_HZ
from calib.errors import CalibError

TRAJECTORIES_DIR = PROCEDURES_DIR / "trajectories"
KINDS = ("hold", "line", "circle", "lissajous", "withdrawal")
AXIS_LAWS = ("tangent", "fixed", "tumble")
DEFAULT_SENSOR_RATE_HZ = 200.0  # the QMC5883L's maximum output data rate
DEFAULT_TRACKER_RATE_HZ = 100.0
#: a stream's layout on the array's clock, simulated or recorded: the "before" background and
#: the magnet put on take this long, then the motion starts (root attribute ``stream_start_s``)
LEAD_IN_S = 1.0
BACKGROUND_SAMPLES = 50  # readings of each background capture (before and after the motion)
_DIFF_U = 1e-6  # step of the numerical tangent dp/du
_DIFF_T = 1e-4  # s: step of the numerical velocity
_DENSE_HZ = 1000.0  # sampling of the path length and of the peak speed / acceleration

Curve = Callable[[np.ndarray], np.ndarray]  # u (n,) -> positions (n, 3)


# --------------------------------------------------------------------------------------
# the progression: smooth start and stop
# --------------------------------------------------------------------------------------


def progression(t: np.ndarray, duration_s: float, ramp_s: float) -> np.ndarray:
    """``s(t)`` in [0, 1]: speed rising as a half cosine over ``ramp_s``, constant, then
    falling the same way; clamped outside [0, duration]. Velocity and acceleration are
    continuous, both zero at the ends."""
    T, r = float(duration_s), float(ramp_s)
    t = np.clip(np.asarray(t, dtype=float), 0.0, T)

    def area(x: np.ndarray) -> np.ndarray:  # ∫_0^x (1 − cos(π τ / r)) / 2 dτ, for x ≤ r
        return 0.5 * x - r / (2.0 * math.pi) * np.sin(math.pi * np.minimum(x, r) / r)

    total = T - r  # two ramps of r / 2 each and the constant part T − 2r
    S = np.where(t <= r, area(t), np.where(t <= T - r, t - 0.5 * r, total - area(T - t)))
    return S / total


# --------------------------------------------------------------------------------------
# the trajectory
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A loaded trajectory: nominal magnet poses (array frame) as a function of time."""

    name: str
    kind: str
    duration_s: float
    sensor_rate_hz: float
    tracker_rate_hz: float
    ramp_s: float
    axis_law: str
    source: str = ""
    sha256: str = ""
    description: str = ""
    params: dict = field(default_factory=dict)  # the kind's table and the axis table, as read
    _curve: Curve | None = None  # u -> p; None for a hold
    _u_of_s: Callable[[np.ndarray], np.ndarray] | None = None
    _axis: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None  # (s, u) -> axes
    _hold_position: np.ndarray | None = None

    # ---------------------------------------------------------------- poses
    def progression(self, t_s: Any) -> np.ndarray:
        """``s(t)`` in [0, 1] (see :func:`progression`)."""
        return progression(t_s, self.duration_s, self.ramp_s)

    def positions(self, t_s: Any) -> np.ndarray:
        """Magnet centres (n, 3), m, array frame, at times ``t_s`` (n,) s since the start."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if self._curve is None:
            return np.broadcast_to(self._hold_position, (t.size, 3)).copy()
        return self._curve(self._u_of_s(self.progression(t)))

    def poses(self, t_s: Any) -> np.ndarray:
        """Nominal magnet poses (n, 6) ``(x, y, z, ux, uy, uz)``, unit axes, at ``t_s`` (n,)
        s since the start (clamped to [0, duration_s]: the magnet rests at the ends)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        s = self.progression(t)
        u = s if self._u_of_s is None else self._u_of_s(s)
        axes = self._axis(s, u)
        axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        return np.concatenate([self.positions(t), axes], axis=1)

    def velocity(self, t_s: Any) -> np.ndarray:
        """Velocities (n, 3), m/s, at ``t_s`` (central differences of :meth:`positions`)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return (self.positions(t + _DIFF_T) - self.positions(t - _DIFF_T)) / (2 * _DIFF_T)

    def sample_times(self, rate_hz: float) -> np.ndarray:
        """``round(duration_s · rate_hz)`` times ``k / rate_hz`` from 0 (s)."""
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        n = max(1, int(round(self.duration_s * float(rate_hz))))
        return np.arange(n) / float(rate_hz)

    def _dense(self) -> np.ndarray:
        n = max(2001, int(self.duration_s * _DENSE_HZ) + 1)
        return np.linspace(0.0, self.duration_s, n)

    def path_length_m(self) -> float:
        """Length of the path travelled (m), from positions sampled at 1 kHz or finer."""
        p = self.positions(self._dense())
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def max_speed_m_s(self) -> float:
        """Peak speed (m/s) over the trajectory."""
        return float(np.linalg.norm(self.velocity(self._dense()), axis=1).max())

    def max_accel_m_s2(self) -> float:
        """Peak acceleration (m/s²), second differences of positions at 1 kHz."""
        t = self._dense()
        h = t[1] - t[0]
        p = self.positions(t)
        a = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
        return float(np.linalg.norm(a, axis=1).max())

    def max_angular_rate_deg_s(self) -> float:
        """Peak rate (deg/s) at which the axis turns."""
        t = self._dense()
        u = self.poses(t)[:, 3:]
        c = np.clip(np.sum(u[1:] * u[:-1], axis=1), -1.0, 1.0)
        return float(np.degrees(np.arccos(c)).max() / (t[1] - t[0]))


# --------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------


def _unit(t: Table, key: str, default: Any = ...) -> np.ndarray:
    v = t.vector(key, 3, default)
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise t.fail(key, f"expected a non-zero direction, got {v.tolist()}")
    return v / n


def _points(t: Table, key: str) -> np.ndarray:
    raw = t.data.get(key)
    if raw is None:
        raise t.fail(key, "missing")
    try:
        pts = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise t.fail(key, "expected a list of [x, y, z] points") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise t.fail(key, "expected a list of [x, y, z] points")
    if pts.shape[0] < 2:
        raise t.fail(key, f"expected at least 2 points, got {pts.shape[0]}")
    if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) < 1e-6):
        raise t.fail(key, "two consecutive points coincide")
    return pts


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane (e1, e2), e1 = +x projected on the plane (+y when the normal is along x),
    e1 × e2 = normal."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - (ref @ normal) * normal
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def _hold(k: Table) -> dict:
    k.unknown({"position_m"})
    return {"position": k.vector("position_m", 3)}


def _line(k: Table) -> dict:
    k.unknown({"start_m", "end_m", "passes"})
    a, b = k.vector("start_m", 3), k.vector("end_m", 3)
    if np.linalg.norm(b - a) < 1e-6:
        raise k.fail("end_m", "the line's end coincides with its start")
    passes = k.get("passes", int, 1, lo=1, hi=1000)

    def u_of_s(s: np.ndarray) -> np.ndarray:  # back and forth with smooth turns
        return 0.5 * (1.0 - np.cos(math.pi * passes * s)) if passes > 1 else s

    return {"curve": lambda u: a + np.outer(u, b - a), "u_of_s": u_of_s}


def _circle(k: Table) -> dict:
    k.unknown({"centre_m", "radius_m", "normal", "turns", "start_deg"})
    c = k.vector("centre_m", 3)
    r = k.get("radius_m", float, lo=1e-3, hi=1.0)
    e1, e2 = _plane_basis(_unit(k, "normal", [0.0, 0.0, 1.0]))
    turns = k.get("turns", float, 1.0, lo=0.01, hi=1000.0)
    phi0 = math.radians(k.get("start_deg", float, 0.0))

    def curve(u: np.ndarray) -> np.ndarray:
        th = phi0 + 2.0 * math.pi * turns * u
        return c + r * (np.outer(np.cos(th), e1) + np.outer(np.sin(th), e2))

    return {"curve": curve}


def _lissajous(k: Table) -> dict:
    k.unknown({"centre_m", "amplitude_m", "cycles", "phase_deg"})
    c = k.vector("centre_m", 3)
    amp = k.vector("amplitude_m", 3)
    cyc = k.vector("cycles", 3)
    if np.any(amp < 0):
        raise k.fail("amplitude_m", f"amplitudes must be >= 0, got {amp.tolist()}")
    if np.any(cyc < 0):
        raise k.fail("cycles", f"cycles must be >= 0, got {cyc.tolist()}")
    if not np.any((amp > 0) & (cyc > 0)):
        raise k.fail("amplitude_m", "no axis moves (every amplitude or cycle count is 0)")
    ph = np.radians(k.vector("phase_deg", 3, [0.0, 0.0, 0.0]))

    def curve(u: np.ndarray) -> np.ndarray:
        return c + amp * np.sin(2.0 * math.pi * np.outer(u, cyc) + ph)

    return {"curve": curve}


def _withdrawal(k: Table) -> dict:
    from scipy.interpolate import CubicSpline

    k.unknown({"points_m", "wave_amplitude_m", "wave_cycles", "wave_direction"})
    pts = _points(k, "points_m")
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    centre = CubicSpline(chord / chord[-1], pts, axis=0, bc_type="natural")
    d_centre = centre.derivative()
    amp = k.get("wave_amplitude_m", float, 0.0, lo=0.0, hi=0.05)
    cycles = k.get("wave_cycles", float, 0.0, lo=0.0, hi=1000.0)
    wdir = _unit(k, "wave_direction", [0.0, 0.0, 1.0])

    def curve(u: np.ndarray) -> np.ndarray:
        p = centre(u)
        if amp == 0.0 or cycles == 0.0:
            return p
        tan = d_centre(u)
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        across = wdir - (tan @ wdir)[:, None] * tan
        norm = np.linalg.norm(across, axis=1, keepdims=True)
        if np.any(norm < 1e-6):
            raise ProcedureError(f"{k.file}: {k.where('wave_direction')}: the path runs along "
                                 "the wave direction somewhere; waves across it are undefined")
        return p + amp * np.sin(2.0 * math.pi * cycles * u)[:, None] * across / norm

    curve(np.linspace(0.0, 1.0, 2001))  # refuse a wave direction along the path now
    return {"curve": curve}


_KIND_TABLES = {"hold": _hold, "line": _line, "circle": _circle, "lissajous": _lissajous,
                "withdrawal": _withdrawal}


def _rotate(v: np.ndarray, k: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: the vector ``v`` (3,) turned about the unit ``k`` (3,) by ``angle`` (n,)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(k, v) * s + k * (k @ v) * (1.0 - c)


def _axis_law(a: Table, kind: str, curve: Curve | None) -> tuple[str, Callable, dict]:
    law = a.get("law", str, choices=AXIS_LAWS)
    if kind == "hold" and law != "fixed":
        raise a.fail("law", f"a hold has no motion: its axis law must be 'fixed', got {law!r}")
    if law == "fixed":
        a.unknown({"law", "axis"})
        axis = _unit(a, "axis")
        return law, (lambda s, u: np.broadcast_to(axis, (np.size(s), 3)).copy()), {"axis": axis.tolist()}
    if law == "tumble":
        a.unknown({"law", "axis", "about", "sweep_deg"})
        axis, about = _unit(a, "axis"), _unit(a, "about")
        sweep = math.radians(a.get("sweep_deg", float, lo=-3600.0, hi=3600.0))
        if np.linalg.norm(np.cross(axis, about)) < 1e-6:
            raise a.fail("about", "the axis is along the tumble's rotation axis: it would not turn")
        return law, (lambda s, u: _rotate(axis, about, sweep * np.asarray(s))), {
            "axis": axis.tolist(), "about": about.tolist(), "sweep_deg": math.degrees(sweep)}
    a.unknown({"law"})

    def tangent(s: np.ndarray, u: np.ndarray) -> np.ndarray:
        return (curve(u + _DIFF_U) - curve(u - _DIFF_U)) / (2 * _DIFF_U)

    uu = np.linspace(0.0, 1.0, 20001)
    speed = np.linalg.norm(tangent(uu, uu), axis=1)
    if speed.min() < 1e-6 * max(speed.max(), 1e-12):
        raise a.fail("law", f"the path stops at u = {uu[int(np.argmin(speed))]:.4f} of its length: "
                            "its tangent, and so the axis, is undefined there")
    return law, tangent, {}


def is_trajectory_file(path: str | Path) -> bool:
    """True when ``path`` is a trajectory file (its top-level table is ``[trajectory]``), not
    a collection plan (``[plan]``); ProcedureError when it cannot be read as TOML."""
    return "trajectory" in load_toml(path).data


def load_trajectory(path: str | Path) -> Trajectory:
    """Read and check a trajectory file; :class:`~calib.config.loader.ProcedureError` (one
    line naming the file and the key) for anything that cannot be used."""
    from calib.data.files import sha256_file

    root = load_toml(path)
    root.unknown({"trajectory"})
    t = root.table("trajectory")
    kind = t.get("kind", str, choices=KINDS)
    t.unknown({"name", "description", "kind", "duration_s", "sensor_rate_hz", "tracker_rate_hz",
               "ramp_s", "axis", kind})
    duration = t.get("duration_s", float, lo=0.1, hi=24 * 3600.0)
    ramp = t.get("ramp_s", float, min(1.0, duration / 4.0), lo=0.01)
    if 2.0 * ramp > duration:
        raise t.fail("ramp_s", f"the start and stop ramps ({2 * ramp:g} s together) must fit in "
                               f"duration_s = {duration:g}")
    sensor = t.get("sensor_rate_hz", float, DEFAULT_SENSOR_RATE_HZ, lo=1.0, hi=1000.0)
    tracker = t.get("tracker_rate_hz", float, DEFAULT_TRACKER_RATE_HZ, lo=1.0, hi=1000.0)
    k = t.table(kind)
    parts = _KIND_TABLES[kind](k)
    curve = parts.get("curve")
    law, axis_fn, axis_params = _axis_law(t.table("axis"), kind, curve)
    traj = Trajectory(
        name=t.get("name", str, Path(path).stem), kind=kind, duration_s=duration,
        sensor_rate_hz=sensor, tracker_rate_hz=tracker, ramp_s=ramp, axis_law=law,
        source=str(path), sha256=sha256_file(path), description=t.get("description", str, ""),
        params={kind: dict(k.data), "axis": {"law": law, **axis_params}},
        _curve=curve, _u_of_s=parts.get("u_of_s", (lambda s: s) if curve is not None else None),
        _axis=axis_fn, _hold_position=parts.get("position"),
    )
    return traj


# --------------------------------------------------------------------------------------
# the robot's envelope
# --------------------------------------------------------------------------------------


def trajectory_as_plan(traj: Trajectory, rate_hz: float | None = None) -> Plan:
    """The trajectory's poses at ``rate_hz`` (default its tracker rate) as a collection
    :class:`~calib.config.plan.Plan` (one reading per pose; no backgrounds), for the checks
    that take a plan (``calib simulate``'s and ``calib collect``'s envelope check)."""
    t = traj.sample_times(traj.tracker_rate_hz if rate_hz is None else rate_hz)
    return Plan(name=traj.name, poses=traj.poses(t), samples_per_config=1, settle_s=0.0,
                background=(), background_samples=1, source=traj.source,
                description=traj.description,
                meta={"trajectory_sha256": traj.sha256, "rate_hz": 1.0 / (t[1] - t[0]) if t.size > 1 else 0.0})


def check_trajectory_envelope(traj: Trajectory, cfg) -> None:
    """Every pose at the tracker rate, each straight move between them, and the trajectory's
    peak speed and acceleration against the bench's safety envelope (``cfg``: a
    :class:`~calib.config.bench.BenchConfig`), as ``calib collect`` checks a plan, and the
    bench's park pose (the background captures'); raises
    :class:`~calib.bench.devices.robot.envelope.EnvelopeError` listing every violation
    (:class:`~calib.bench.devices.robot.envelope.ParkPoseError` for the park pose)."""
    from calib.bench.devices.robot.envelope import park_tcp_target, plan_tcp_targets

    plan = trajectory_as_plan(traj)
    speed, accel = traj.max_speed_m_s(), traj.max_accel_m_s2()
    plan_tcp_targets(plan.poses, cfg.geometry, cfg.envelope,
                     speed=speed if speed > 0 else None, accel=accel if accel > 0 else None)
    park_tcp_target(cfg.park_pose, cfg.geometry, cfg.envelope, source=str(cfg.path))  # the background captures


class StreamError(CalibError, ValueError):
    """A stream that cannot be simulated or recorded as asked (one line)."""


def check_sim_rates(cfg, traj: Trajectory) -> None:
    """The rates a simulated bench can give a trajectory: the sensor's at most the QMC5883L's
    maximum output rate, the tracker's at most the bench's (:class:`StreamError`)."""
    if (cfg.array.sensor_model or "").upper() == "QMC5883L" and traj.sensor_rate_hz > QMC5883L_MAX_RATE_HZ:
        raise StreamError(f"{traj.source}: trajectory.sensor_rate_hz: {traj.sensor_rate_hz:g} Hz is beyond "
                          f"the QMC5883L's maximum output rate ({QMC5883L_MAX_RATE_HZ:g} Hz)")
    if traj.tracker_rate_hz > cfg.tracker_rate_hz:
        raise StreamError(f"{traj.source}: trajectory.tracker_rate_hz: {traj.tracker_rate_hz:g} Hz is beyond "
                          f"the bench's tracker rate ({cfg.tracker_rate_hz:g} Hz, {cfg.path})")
