"""The bench's three registrations: their names, the fiducials they are measured on, and
the records ``calib register`` leaves in the bench file.

Every ground-truth pose rests on three rigid registrations (docs/registration.md):

========================  ==================================  ===================================
name                      bench file key                      measured by
========================  ==================================  ===================================
``robot_array``           ``[robot] array_in_base``           ``calib register robot-array``
``tracker_array``         ``[tracker.tracker_to_array]``      ``calib register tracker-array``
``body_magnet``           ``[tracker.body_to_magnet]``        ``calib register from-diagnosis``
========================  ==================================  ===================================

The same names key the records (``[registrations.<name>]``, written by the commands: date,
method, residuals, the points used, the value written) and the simulated bench's hidden
errors (``[sim.registration_error]``).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.config.loader import Table

#: name -> (what it places, the bench file key it sets, the command that measures it)
REGISTRATIONS: dict[str, tuple[str, str, str]] = {
    "robot_array": ("the array in the robot base", "[robot] array_in_base", "calib register robot-array"),
    "tracker_array": ("the tracker in the array", "[tracker.tracker_to_array]", "calib register tracker-array"),
    "body_magnet": ("the magnet in the tracked body", "[tracker.body_to_magnet]",
                    "calib register from-diagnosis"),
}


@dataclass(frozen=True)
class Fiducials:
    """Points on the array that the robot's probe and the tracker's probe touch: names and
    positions (K, 3) in the array frame (m)."""

    names: tuple[str, ...]
    points_m: np.ndarray
    source: str  # the file they were read from

    def __post_init__(self) -> None:
        self.points_m.setflags(write=False)

    def __len__(self) -> int:
        return len(self.names)


def parse_fiducials(t: Table) -> Fiducials:
    """The ``[fiducials]`` table: ``points_m`` (K x 3, array frame) and optional ``names``
    (K strings; default F1 … FK). At least 3 points, distinct names, points at least 1 mm
    apart (two fiducials on one spot are one fiducial)."""
    t.unknown({"points_m", "names"})
    raw = t.data.get("points_m")
    if raw is None:
        raise t.fail("points_m", "missing")
    try:
        pts = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise t.fail("points_m", "expected a list of [x, y, z] (m)") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise t.fail("points_m", "expected a list of [x, y, z] (m)")
    if len(pts) < 3:
        raise t.fail("points_m", f"needs at least 3 fiducials, got {len(pts)}")
    names = t.data.get("names", [f"F{k + 1}" for k in range(len(pts))])
    if (not isinstance(names, list) or not all(isinstance(n, str) and n for n in names)
            or len(names) != len(pts)):
        raise t.fail("names", f"expected {len(pts)} names, one per point")
    if len(set(names)) != len(names):
        raise t.fail("names", "two fiducials share a name")
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts))
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] < 1e-3:
        raise t.fail("points_m", f"fiducials {names[i]} and {names[j]} are {d[i, j] * 1e3:.2f} mm apart; "
                                 "each must be its own point")
    return Fiducials(tuple(names), pts, t.file)


@dataclass(frozen=True)
class RegistrationRecord:
    """One ``[registrations.<name>]`` table as ``calib bench check`` reads it. The record is
    history, written by the commands: only ``date`` is required; the rest is shown as found."""

    name: str
    date: dt.datetime  # timezone-aware (UTC when the file gave none)
    method: str = ""
    rms_m: float | None = None
    worst_m: float | None = None
    worst_point: str = ""
    n_points: int | None = None
    value: Any = None  # what the command wrote (to tell a later hand edit)
    data: dict = field(default_factory=dict)

    def age_days(self, now: dt.datetime | None = None) -> float:
        now = now or dt.datetime.now(dt.UTC)
        return (now - self.date).total_seconds() / 86400.0


def parse_records(t: Table) -> dict[str, RegistrationRecord]:
    """The ``[registrations]`` table: one sub-table per registration name."""
    t.unknown(set(REGISTRATIONS))
    out = {}
    for name in REGISTRATIONS:
        if name not in t.data:
            continue
        r = t.table(name)
        date = r.data.get("date")
        if isinstance(date, dt.date) and not isinstance(date, dt.datetime):
            date = dt.datetime(date.year, date.month, date.day)
        if not isinstance(date, dt.datetime):
            raise r.fail("date", "expected a TOML date-time (e.g. 2026-12-16T14:05:00Z)")
        if date.tzinfo is None:
            date = date.replace(tzinfo=dt.UTC)

        def num(key: str, r=r) -> float | None:
            v = r.data.get(key)
            if v is None:
                return None
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise r.fail(key, f"expected a non-negative number, got {v!r}")
            return float(v)

        n = r.data.get("n_points")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
            raise r.fail("n_points", f"expected a non-negative integer, got {n!r}")
        out[name] = RegistrationRecord(name, date, str(r.data.get("method", "")), num("rms_m"),
                                       num("worst_m"), str(r.data.get("worst_point", "")), n,
                                       r.data.get("value"), dict(r.data))
    return out

