"""What a registration found, and the one way it is written into a bench file.

An :class:`Outcome` is one registration's new value with what it was before, how far it
moved, the record to keep (method, residuals, the points used) and the keys it sets.
:func:`write_bench` writes outcomes into a new bench file (or the same one after a backup)
through :class:`calib.config.edit.BenchFileEdit`, which keeps the user's comments and
layout; every record gets the date and the command line. On a simulated bench the first
edit also pins the registrations the hidden errors apply to (:mod:`calib.sim.world`).

How far a registration moved is measured where it matters, in the array frame: for
``base_to_array`` and ``tracker_to_array`` the rigid displacement ``new @ old.inverse()``
(:func:`pirnet.rigid.transform_error`: what a point at the array's centre moves, and the
angle the frame turns); for the magnet in the body, how far its centre moved and the angle
between the two axes.
"""

from __future__ import annotations

import datetime as dt
import os
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.config.bench import BenchConfig
from calib.config.edit import BenchFileEdit, short_float
from calib.config.registrations import REGISTRATIONS
from calib.data.files import not_what_expected
from calib.errors import UserError
from pirnet.pose import axis_angle_between
from pirnet.rigid import Transform, transform_error


@dataclass
class Outcome:
    """One registration's result (``name`` one of :data:`REGISTRATIONS`)."""

    name: str
    method: str
    rows: list[tuple[str, str, str]]  # (quantity, before, after), as shown
    moved_m: float  # how far it moved (see the module docstring)
    turned_rad: float
    # sets the bench file keys; returns (the value written, the value the file had), as recorded
    apply: Callable[[BenchFileEdit], tuple[Any, Any]]
    record: dict = field(default_factory=dict)  # residuals, points … (date and command are added)


def _short(v: Any) -> Any:
    a = np.asarray(v, dtype=float)
    return (np.vectorize(short_float)(a) + 0.0).tolist() if a.ndim else short_float(float(a)) + 0.0


def _xyz(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    return "(" + ", ".join(f"{x * scale:.{digits}f}" for x in np.asarray(v, float)) + ")"


def transform_rows(old: Transform, new: Transform) -> list[tuple[str, str, str]]:
    """A transform before and after: translation (mm) and rotation vector (°)."""
    return [("t (mm)", _xyz(old.t, 1e3), _xyz(new.t, 1e3)),
            ("r (°)", _xyz(np.degrees(old.rotvec), digits=4), _xyz(np.degrees(new.rotvec), digits=4))]


# ------------------------------------------------------------------------ the three values


def robot_array_outcome(cfg: BenchConfig, base_to_array: Transform, method: str, record: dict) -> Outcome:
    """The robot registration ``base_to_array`` (written as the key, and the form, the file
    uses: ``array_in_base`` or ``base_to_array``, a UR pose vector or a 4x4 matrix)."""
    old = cfg.geometry.base_to_array

    def value(edit: BenchFileEdit, T: Transform) -> tuple[str, Any]:
        robot = edit.effective().get("robot", {})
        key = "base_to_array" if "base_to_array" in robot else "array_in_base"
        X = T if key == "base_to_array" else T.inverse()
        matrix = np.shape(robot.get(key)) == (4, 4)
        return key, _short(X.matrix if matrix else X.to_pose6())

    def apply(edit: BenchFileEdit) -> tuple[Any, Any]:
        key, v = value(edit, base_to_array)
        previous = dict([value(edit, old)])
        edit.set("robot", key, v)
        return {key: v}, previous

    moved, turned = transform_error(base_to_array, old)
    return Outcome("robot_array", method, transform_rows(old.inverse(), base_to_array.inverse()),
                   moved, turned, apply, record)


def tracker_array_outcome(cfg: BenchConfig, tracker_to_array: Transform, method: str, record: dict) -> Outcome:
    """The tracker registration (``translation_m`` and the rotation in the form the file
    uses: ``quat_wxyz`` or ``rotation_matrix``)."""
    old = cfg.registration.tracker_to_array

    def value(edit: BenchFileEdit, T: Transform) -> dict:
        tab = edit.effective().get("tracker", {}).get("tracker_to_array", {})
        rot = ("rotation_matrix", _short(T.R)) if "rotation_matrix" in tab else ("quat_wxyz", _short(T.quat_wxyz))
        return {"translation_m": _short(T.t), rot[0]: rot[1]}

    def apply(edit: BenchFileEdit) -> tuple[Any, Any]:
        v, previous = value(edit, tracker_to_array), value(edit, old)
        for k, x in v.items():
            edit.set("tracker.tracker_to_array", k, x)
        return v, previous

    moved, turned = transform_error(tracker_to_array, old)
    return Outcome("tracker_array", method, transform_rows(old, tracker_to_array), moved, turned, apply, record)


def body_magnet_outcome(cfg: BenchConfig, offset_m: np.ndarray, axis: np.ndarray, method: str,
                        record: dict) -> Outcome:
    """The magnet in the tracked body: its centre ``offset_m`` and unit ``axis``."""
    reg = cfg.registration
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    offset_m = np.asarray(offset_m, float)

    def apply(edit: BenchFileEdit) -> tuple[Any, Any]:
        v = {"offset_m": _short(offset_m), "axis": _short(axis)}
        for k, x in v.items():
            edit.set("tracker.body_to_magnet", k, x)
        return v, {"offset_m": _short(reg.magnet_offset_body_m), "axis": _short(reg.magnet_axis_body)}

    turned = float(axis_angle_between(axis, reg.magnet_axis_body))
    rows = [("t (mm)", _xyz(reg.magnet_offset_body_m, 1e3), _xyz(offset_m, 1e3)),
            ("axis", _xyz(reg.magnet_axis_body, digits=5), _xyz(axis, digits=5))]
    return Outcome("body_magnet", method, rows, float(np.linalg.norm(offset_m - reg.magnet_offset_body_m)),
                   turned, apply, record)


# ------------------------------------------------------------------------ writing


def command_line() -> str:
    """The command as the user typed it (``calib …``), for the record."""
    return shlex.join(["calib", *sys.argv[1:]])


def pin_sim_world(edit: BenchFileEdit, cfg: BenchConfig) -> bool:
    """On a simulated bench, pin the registrations the hidden errors apply to (the file's own,
    before its first registration; :mod:`calib.sim.world`), unless already pinned. Returns
    whether it wrote them."""
    if cfg.kind != "sim" or cfg.sim.as_built:
        return False
    edit.set("sim.registration_error", "base_to_array", _short(cfg.geometry.base_to_array.to_pose6()))
    edit.set("sim.registration_error", "tracker_to_array", _short(cfg.registration.tracker_to_array.to_pose6()))
    return True


def check_destination(bench: Path, out: Path | None, in_place: bool) -> None:
    """Where :func:`write_bench` will write, checked before any device is touched: a new
    file ``out`` (not ``bench`` itself) or, ``in_place``, ``bench`` (a file that can be
    replaced, its backup beside it)."""
    if in_place and out is not None:
        raise UserError("give --out NEW.toml or --in-place, not both")
    if not in_place and out is None:
        raise UserError("give --out NEW.toml (a new bench file) or --in-place (replace --bench after a backup)")
    if not bench.is_file():
        raise UserError(not_what_expected(bench, "a bench file (TOML)", f"--bench {bench}"))
    if out is not None:
        if out.exists() and out.resolve() == bench.resolve():
            raise UserError(f"--out {out} is --bench itself: use --in-place (it keeps a backup)")
    elif not os.access(bench, os.W_OK) or not os.access(bench.parent, os.W_OK):
        raise UserError(f"--in-place: {bench} (or its folder) cannot be written")


def write_bench(cfg: BenchConfig, outcomes: list[Outcome], *, out: Path | None, in_place: bool,
                overwrite: bool = False, now: dt.datetime | None = None) -> tuple[Path, Path | None]:
    """Write ``outcomes`` into the bench file ``cfg.path``: a new file ``out``, or with
    ``in_place`` the same file after a backup. Returns (the file written, the backup)."""
    edit = BenchFileEdit(cfg.path)
    pin_sim_world(edit, cfg)
    now = (now or dt.datetime.now(dt.UTC)).replace(microsecond=0)
    applied = [o.apply(edit) for o in outcomes]  # every value before any record: new tables stay in place
    for o, (value, before) in zip(outcomes, applied):
        rec = {"date": now, "command": command_line(), "method": o.method, "what": REGISTRATIONS[o.name][0],
               "moved_m": short_float(o.moved_m), "turned_rad": short_float(o.turned_rad),
               **o.record, "value": value, "previous": before}
        edit.set_record(o.name, {k: v for k, v in rec.items() if v is not None})  # TOML has no null
    if in_place:
        return Path(cfg.path), edit.write_in_place()
    return edit.write(out, overwrite=overwrite), None
