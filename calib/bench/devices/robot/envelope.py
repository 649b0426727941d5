"""Safety: every robot target is checked against the :class:`SafetyEnvelope` before it is sent.

:func:`plan_tcp_targets` checks the whole plan and refuses it with one :class:`EnvelopeError`
before anything is sent; every driver's ``move_to`` checks its target again
(:func:`check_move`). The envelope's limits are configuration
(:class:`calib.config.devices.SafetyEnvelope`); the checks are here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.bench.devices.robot.mapping import magnet_pose_for_tcp, tcp_for_magnet, tcp_tilt_deg, to_array
from calib.config.devices import RIGID_TOL, RobotGeometry, SafetyEnvelope
from pirnet.pose import matrix_to_quat, quat_slerp, quat_to_matrix
from pirnet.rigid import Transform

_POS_TOL_M = 1e-9  # numerical slack of the envelope comparisons
_ANG_TOL_DEG = 1e-9


@dataclass(frozen=True)
class Violation:
    """One limit broken by one target (or by the straight move onto it, ``segment=True``).

    ``value`` and ``limit`` are in the display unit ``unit`` (mm, deg, mm/s, mm/s^2):
    this object exists to be shown. ``index`` is the plan index (None for a motion limit,
    0 for a single ``move_to``). ``relation`` is "<" or ">" (value below/above limit) or
    "not finite".
    """

    index: int | None
    quantity: str
    value: float
    limit: float
    unit: str
    relation: str
    segment: bool = False

    def __str__(self) -> str:
        if self.index is None:
            where = ""
        elif self.segment:
            where = f"#{self.index - 1}->#{self.index} (during the move) "
        else:
            where = f"#{self.index} "
        if self.relation == "not finite":
            return f"{where}{self.quantity} is not finite"

        def fmt(v: float) -> str:
            return f"{v:.1f}°" if self.unit == "deg" else f"{v:.1f} {self.unit}"

        return f"{where}{self.quantity}={fmt(self.value)} {self.relation} {fmt(self.limit)}"


class EnvelopeError(Exception):
    """A plan or a move that leaves the safety envelope; nothing was sent.

    ``violations`` lists every violation; the message summarises them by limit (how many
    break it, the worst value, the first target) and then lists up to ``max_listed``.
    """

    def __init__(self, violations: Sequence[Violation], n_targets: int = 1, what: str = "plan",
                 max_listed: int = 5):
        self.violations = list(violations)
        self.n_targets = n_targets
        self.what = what
        targets = {v.index for v in self.violations if v.index is not None and not v.segment}
        moves = {v.index for v in self.violations if v.index is not None and v.segment}
        parts = []
        if targets:
            parts.append(f"{len(targets)} of {n_targets} targets" if what != "move" else "the target")
        if moves:
            parts.append(f"{len(moves)} of {max(n_targets - 1, 0)} moves between targets")
        if any(v.index is None for v in self.violations):
            parts.append("the speed/acceleration")
        subject = " and ".join(parts)
        verb = "leaves" if subject in ("the target", "the speed/acceleration") else "leave"
        listed = "; ".join(str(v) for v in self.violations[:max_listed])
        if len(self.violations) > max_listed:
            listed += f"; ... and {len(self.violations) - max_listed} more"
        summary = ""
        if len(self.violations) > max_listed:
            summary = _summarise(self.violations) + "; first: "
        super().__init__(f"{what} refused: {subject} {verb} the safety envelope: {summary}{listed}")


def _summarise(violations: Sequence[Violation]) -> str:
    """One clause per broken limit: '60 targets with z > 500.0 mm (worst 900.0 mm)'."""
    groups: dict = {}
    for v in violations:
        if v.index is None or v.relation == "not finite":
            continue
        key = (v.quantity, v.relation, v.limit, v.unit, v.segment)
        g = groups.setdefault(key, [0, v.value])
        g[0] += 1
        if abs(v.value - v.limit) > abs(g[1] - v.limit):
            g[1] = v.value
    parts = []
    for (q, rel, lim, unit, seg), (n, worst) in groups.items():
        def f(x: float, unit: str = unit) -> str:
            return f"{x:.1f}°" if unit == "deg" else f"{x:.1f} {unit}"

        parts.append(f"{n} {'moves' if seg else 'targets'} with {q} {rel} {f(lim)} (worst {f(worst)})")
    return ", ".join(parts)


def _stack_transforms(ts: Sequence[Transform] | Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(ts, Transform):
        ts = [ts]
    if isinstance(ts, np.ndarray):
        M = ts.reshape(-1, 4, 4).astype(float)
        return M[:, :3, :3], M[:, :3, 3]
    ts = list(ts)
    if not ts:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack([T.R for T in ts]), np.stack([T.t for T in ts])


def check_targets(envelope: SafetyEnvelope, tcp_targets_array_frame: Sequence[Transform] | Any,
                  magnet_targets: Any, first_index: int = 0) -> list[Violation]:
    """Violations of the C targets: TCP poses in the array frame (Transforms or (C, 4, 4))
    and the magnet poses ``(C, 6)`` they carry. Empty list: all inside."""
    Rs, ts = _stack_transforms(tcp_targets_array_frame)
    m = np.asarray(magnet_targets, dtype=float).reshape(-1, 6)
    if len(m) != len(ts):
        raise ValueError(f"check_targets: {len(ts)} TCP targets but {len(m)} magnet targets")
    out: list[Violation] = []
    clr = envelope.min_clearance_m
    for i in range(len(m)):
        idx = first_index + i
        if not (np.all(np.isfinite(m[i])) and np.all(np.isfinite(Rs[i])) and np.all(np.isfinite(ts[i]))):
            out.append(Violation(idx, "pose", math.nan, math.nan, "", "not finite"))
            continue
        for k, (name, (lo, hi)) in enumerate(zip("xyz", (envelope.x_m, envelope.y_m, envelope.z_m))):
            v = m[i, k]
            if v < lo - _POS_TOL_M:
                out.append(Violation(idx, name, v * 1e3, lo * 1e3, "mm", "<"))
            elif v > hi + _POS_TOL_M:
                out.append(Violation(idx, name, v * 1e3, hi * 1e3, "mm", ">"))
        if m[i, 2] < clr - _POS_TOL_M:
            out.append(Violation(idx, "magnet height", m[i, 2] * 1e3, clr * 1e3, "mm", "<"))
        if ts[i, 2] < clr - _POS_TOL_M:
            out.append(Violation(idx, "TCP height", ts[i, 2] * 1e3, clr * 1e3, "mm", "<"))
        tilt = tcp_tilt_deg(Rs[i])
        if tilt > envelope.max_tilt_deg + _ANG_TOL_DEG:
            out.append(Violation(idx, "tilt", tilt, envelope.max_tilt_deg, "deg", ">"))
    return out


def check_motion(envelope: SafetyEnvelope, speed: float | None, accel: float | None) -> list[Violation]:
    """Violations of the speed/acceleration caps (and non-positive values); None: unchecked."""
    out = []
    for name, v, cap, unit in (("speed", speed, envelope.max_speed_m_s, "mm/s"),
                               ("accel", accel, envelope.max_accel_m_s2, "mm/s^2")):
        if v is None:
            continue
        v = float(v)
        if not math.isfinite(v):
            out.append(Violation(None, name, v, math.nan, unit, "not finite"))
        elif v <= 0:
            out.append(Violation(None, name, v * 1e3, 0.0, unit, "<"))
        elif cap is not None and v > cap * (1 + 1e-12):
            out.append(Violation(None, name, v * 1e3, cap * 1e3, unit, ">"))
    return out


def checked_motion(envelope: SafetyEnvelope, speed: float, accel: float) -> tuple[float, float]:
    """A robot's default speed and acceleration, refused if they break the envelope's caps."""
    v = check_motion(envelope, speed, accel)
    if v:
        raise EnvelopeError(v, 1, "robot settings")
    return float(speed), float(accel)


def _segment_violations(tcp_array: Sequence[Transform], geometry: RobotGeometry,
                        envelope: SafetyEnvelope, skip: set[int], n_samples: int = 16) -> list[Violation]:
    """Magnet clearance along each straight moveL between consecutive targets.

    moveL moves the TCP origin on a straight line (so the TCP stays above the clearance plane
    when both ends are) while the orientation turns; the magnet, off the TCP, then follows a
    curve that can dip. We sample it with the orientation interpolated along the geodesic
    (slerp; UR's interpolation is close to that). Segments touching a target that already
    fails are skipped (``skip``): that target is reported anyway.
    """
    if len(tcp_array) < 2:
        return []
    Rs, ts = _stack_transforms(tcp_array)
    q = matrix_to_quat(Rs)
    s = np.linspace(0.0, 1.0, n_samples + 2)[1:-1, None]  # (S, 1): interior samples
    R = quat_to_matrix(quat_slerp(q[:-1], q[1:], s))  # (S, C - 1, 3, 3)
    z = (R @ geometry.magnet_offset_tcp)[..., 2] + (1 - s) * ts[:-1, 2] + s * ts[1:, 2]
    zmin = z.min(axis=0)
    clr = envelope.min_clearance_m
    out = []
    for k in range(len(zmin)):
        if k in skip or (k + 1) in skip:
            continue
        if zmin[k] < clr - _POS_TOL_M:
            out.append(Violation(k + 1, "magnet height", zmin[k] * 1e3, clr * 1e3, "mm", "<", segment=True))
    return out


def _indices(idx: np.ndarray, n: int = 10) -> str:
    s = ", ".join(f"#{i}" for i in idx[:n])
    return s + (f" and {len(idx) - n} more" if len(idx) > n else "")


def plan_tcp_targets(magnet_targets: Any, geometry: RobotGeometry, envelope: SafetyEnvelope, *,
                     roll_hint: Any = None, speed: float | None = None, accel: float | None = None,
                     check_moves: bool = True) -> tuple[np.ndarray, list[Transform]]:
    """TCP targets for a collection plan, checked whole against the envelope.

    ``magnet_targets`` (C, 6): 5-DoF magnet poses in the array frame (unit axes). Returns
    ``(tcp_base, tcp_array)``: (C, 6) UR pose vectors in the base frame, to send as they are,
    and the C TCP poses in the array frame. If any target (or, with ``check_moves``, the
    magnet during any straight move between consecutive targets, or ``speed``/``accel`` when
    given) leaves the envelope, raises one :class:`EnvelopeError` listing every violation.
    Malformed input (shape, non-finite values, axis not of unit norm) is a ``ValueError``.
    """
    m = np.asarray(magnet_targets, dtype=float)
    if m.ndim != 2 or m.shape[1] != 6:
        raise ValueError(f"magnet_targets: expected shape (C, 6), got {m.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(m), axis=1))
    if bad.size:
        raise ValueError(f"magnet_targets: not finite at {_indices(bad)}")
    norms = np.linalg.norm(m[:, 3:], axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > RIGID_TOL)
    if bad.size:
        raise ValueError(f"magnet_targets: axis not of unit norm at {_indices(bad)} "
                         f"(norm {norms[bad[0]]:.6g} at #{bad[0]})")
    tcp_array = [tcp_for_magnet(p, geometry, roll_hint) for p in m]
    return tcp_targets(tcp_array, geometry, envelope, speed=speed, accel=accel, check_moves=check_moves,
                       what="plan", magnet_targets=m), tcp_array


class ParkPoseError(EnvelopeError):
    """The bench's park pose (where the magnet waits during a background capture) leaves the
    safety envelope; the message names the bench file's ``park_pose_m``."""


def park_tcp_target(park_pose: Any, geometry: RobotGeometry, envelope: SafetyEnvelope, *,
                    source: str = "the bench") -> np.ndarray:
    """The UR pose vector (6,) of the park pose ``park_pose`` (a magnet pose, array frame),
    checked against the envelope as a plan's targets are — the one check of it, for every
    command that parks the magnet (:class:`ParkPoseError`, naming ``source``'s
    ``park_pose_m``)."""
    try:
        return plan_tcp_targets(np.asarray(park_pose, dtype=float)[None], geometry, envelope, check_moves=False)[0][0]
    except EnvelopeError as e:
        raise ParkPoseError(e.violations, 1, what=f"{source}: park_pose_m") from None


def tcp_targets(tcp_array: Sequence[Transform], geometry: RobotGeometry, envelope: SafetyEnvelope, *,
                speed: float | None = None, accel: float | None = None, check_moves: bool = True,
                what: str = "targets", magnet_targets: Any = None) -> np.ndarray:
    """Full TCP poses in the array frame (each with its roll, e.g. the poses of a hand-eye
    registration), checked whole as :func:`plan_tcp_targets` checks a plan (the magnet each
    carries, the straight moves between them, ``speed``/``accel``); returns the (C, 6) UR
    pose vectors in the base frame. One :class:`EnvelopeError` lists every violation."""
    m = (np.stack([magnet_pose_for_tcp(T, geometry) for T in tcp_array]) if magnet_targets is None
         else np.asarray(magnet_targets, float))
    violations = check_targets(envelope, tcp_array, m)
    violations += check_motion(envelope, speed, accel)
    if check_moves:
        failed = {v.index for v in violations if v.index is not None}
        violations += _segment_violations(tcp_array, geometry, envelope, failed)
    if violations:
        raise EnvelopeError(violations, len(m), what)
    a2b = geometry.array_to_base
    return np.stack([(a2b @ T).to_pose6() for T in tcp_array]) if len(m) else np.zeros((0, 6))


def check_move(robot: Any, pose6: Any, speed: float | None, accel: float | None) -> tuple[np.ndarray, float, float]:
    """A driver's ``move_to`` arguments, checked before anything is sent: the base-frame TCP
    target against ``robot.envelope`` (through ``robot.geometry``), and the speed and
    acceleration (None: the robot's defaults ``robot.speed``, ``robot.accel``) against its
    caps. Returns ``(pose (6,), speed, accel)``; raises EnvelopeError (ValueError when
    malformed)."""
    geometry, envelope = robot.geometry, robot.envelope
    speed = robot.speed if speed is None else float(speed)
    accel = robot.accel if accel is None else float(accel)
    pose = np.asarray(pose6, dtype=float)
    if pose.shape != (6,):
        raise ValueError(f"move_to: expected a UR pose vector of 6 numbers, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"move_to: pose not finite: {pose.tolist()}")
    T = to_array(pose, geometry)
    v = check_targets(envelope, [T], magnet_pose_for_tcp(T, geometry)[None]) + check_motion(envelope, speed, accel)
    if v:
        raise EnvelopeError(v, 1, "move")
    return pose, speed, accel
