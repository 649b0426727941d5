"""Recorded tracker streams: CSV writing and reading, and a tracker that replays them."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable

import numpy as np

from calib.bench.devices.tracker.base import (
    DEFAULT_LOST_AFTER_S,
    RigidBodySample,
    TrackerBase,
    TrackerError,
    check_window_args,
    lost_error,
)
from calib.config.devices import UNIT_TOL
from calib.data.files import atomic_path

CSV_COLUMNS = ("host_time", "system_time", "frame", "body_id",
               "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "valid")
CSV_RESIDUAL_COLUMN = "residual_m"


def _fmt_float(x: float | None) -> str:
    return "" if x is None else repr(float(x))


def record_csv(samples: Iterable[RigidBodySample], path: str | os.PathLike, *,
               include_residual: bool = False) -> None:
    """Write samples as CSV (header :data:`CSV_COLUMNS`) atomically
    (:func:`calib.data.files.atomic_path`: no partial file on failure; an existing file is
    replaced).

    Floats are written with ``repr`` (exact round trip; invalid poses as ``nan``); None
    ``system_time``/``frame`` as empty fields; ``valid`` as 1/0. ``include_residual`` appends a
    ``residual_m`` column (empty when None), which :func:`read_csv` also accepts.
    """
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(CSV_COLUMNS + ((CSV_RESIDUAL_COLUMN,) if include_residual else ()))
        for s in samples:
            if not isinstance(s, RigidBodySample):
                raise TypeError(f"record_csv: expected RigidBodySample, got {type(s).__name__}")
            row = [_fmt_float(s.host_time), _fmt_float(s.system_time),
                   "" if s.frame is None else str(s.frame), s.body_id,
                   *(_fmt_float(v) for v in s.position_m), *(_fmt_float(v) for v in s.quat_wxyz),
                   "1" if s.valid else "0"]
            if include_residual:
                row.append(_fmt_float(s.residual_m))
            w.writerow(row)


_TRUE = {"1", "true", "True", "TRUE"}
_FALSE = {"0", "false", "False", "FALSE"}


def read_csv(path: str | os.PathLike) -> list[RigidBodySample]:
    """Read a stream written by :func:`record_csv`; ValueError ``<file>: line N: ...`` on errors.

    Valid rows must carry a finite position and a quaternion of norm 1 ± 1e-3 (normalised on
    reading); the pose of invalid rows is read as written (normally NaN).
    """
    path_s = os.fspath(path)
    out: list[RigidBodySample] = []
    with open(path_s, newline="", encoding="utf-8") as f:
        r = csv.reader(f)
        header = next(r, None)
        if header is None:
            raise ValueError(f"{path_s}: empty file (expected header {','.join(CSV_COLUMNS)})")
        header = [h.strip() for h in header]
        if tuple(header) == CSV_COLUMNS:
            has_res = False
        elif tuple(header) == CSV_COLUMNS + (CSV_RESIDUAL_COLUMN,):
            has_res = True
        else:
            raise ValueError(f"{path_s}: line 1: header must be {','.join(CSV_COLUMNS)}"
                             f"[,{CSV_RESIDUAL_COLUMN}], got {','.join(header)}")
        ncol = len(header)
        for row in r:
            line = r.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != ncol:
                raise ValueError(f"{path_s}: line {line}: {len(row)} fields, expected {ncol}")
            cell = dict(zip(header, (c.strip() for c in row)))

            def num(col, *, optional=False, _cell=cell, _line=line):
                v = _cell[col]
                if v == "" and optional:
                    return None
                try:
                    return float(v)
                except ValueError:
                    raise ValueError(f"{path_s}: line {_line}: column {col!r}: not a number: {v!r}") from None

            host = num("host_time")
            if not math.isfinite(host):
                raise ValueError(f"{path_s}: line {line}: column 'host_time': must be finite")
            sys_t = num("system_time", optional=True)
            fr = cell["frame"]
            try:
                frame = None if fr == "" else int(fr)
            except ValueError:
                raise ValueError(f"{path_s}: line {line}: column 'frame': not an integer: {fr!r}") from None
            body = cell["body_id"]
            if not body:
                raise ValueError(f"{path_s}: line {line}: column 'body_id': empty")
            v = cell["valid"]
            if v in _TRUE:
                valid = True
            elif v in _FALSE:
                valid = False
            else:
                raise ValueError(f"{path_s}: line {line}: column 'valid': expected 1 or 0, got {v!r}")
            p = np.array([num(c) for c in ("x_m", "y_m", "z_m")])
            q = np.array([num(c) for c in ("qw", "qx", "qy", "qz")])
            res = num(CSV_RESIDUAL_COLUMN, optional=True) if has_res else None
            if valid:
                if not np.all(np.isfinite(p)):
                    raise ValueError(f"{path_s}: line {line}: valid row with a non-finite position")
                qn = float(np.linalg.norm(q))
                if not (math.isfinite(qn) and abs(qn - 1.0) <= UNIT_TOL):
                    raise ValueError(f"{path_s}: line {line}: valid row with quaternion norm {qn:.6g} "
                                     f"(expected 1 ± {UNIT_TOL:g})")
                if abs(qn - 1.0) > 1e-12:  # keep written values bit-exact
                    q = q / qn
            out.append(RigidBodySample(host, sys_t, frame, body, p, q, valid, res))
    return out


class ReplayTracker(TrackerBase):
    """Replays a recorded stream (a CSV path, see :func:`record_csv`, or a list of samples).

    The stream has a cursor that only moves forward. ``read_window(body, n=k)`` returns the next
    ``k`` records of that body after the cursor and moves the cursor past the last;
    ``read_window(body, duration_s=d)`` the records of that body whose ``host_time`` lies within
    ``d`` seconds of the first one after the cursor. ``latest(body)`` is the newest valid record
    of the body at or before the cursor (advancing the cursor to the body's first valid record if
    there is none yet); TrackerLost when that record is more than ``lost_after_s`` (recorded
    host time) older than the record at the cursor. Samples keep their recorded timestamps.
    TrackerError when the recording is exhausted.
    """

    system = "ReplayTracker"

    def __init__(self, source: str | os.PathLike | Iterable[RigidBodySample], *,
                 lost_after_s: float = DEFAULT_LOST_AFTER_S) -> None:
        super().__init__()
        if isinstance(source, (str, os.PathLike)):
            self.source = os.fspath(source)
            self._records = read_csv(source)
        else:
            self.source = "<records>"
            self._records = list(source)
            for s in self._records:
                if not isinstance(s, RigidBodySample):
                    raise TypeError(f"ReplayTracker: expected RigidBodySample records, got {type(s).__name__}")
        self.lost_after_s = float(lost_after_s)
        self._bodies = {s.body_id for s in self._records}
        self._pos = 0  # index of the next unread record

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _check_body(self, body_id: str) -> None:
        if body_id not in self._bodies:
            raise TrackerError(f"tracker: body {body_id!r} does not occur in {self.source} "
                               f"(bodies: {', '.join(sorted(self._bodies)) or 'none'})")

    def latest(self, body_id: str) -> RigidBodySample:
        self._require(body_id)
        recs = self._records
        best = None
        for i in range(self._pos - 1, -1, -1):
            if recs[i].body_id == body_id and recs[i].valid:
                best = recs[i]
                break
        if best is None:  # nothing valid yet: "wait" for the body's first valid record
            for i in range(self._pos, len(recs)):
                if recs[i].body_id == body_id and recs[i].valid:
                    self._pos = i + 1
                    return recs[i]
            since = recs[self._pos - 1].host_time if self._pos else recs[0].host_time
            raise lost_error(body_id, recs[-1].host_time - since)
        age = recs[self._pos - 1].host_time - best.host_time
        if age > self.lost_after_s:
            raise lost_error(body_id, age)
        return best

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]:
        check_window_args(duration_s, n)
        self._require(body_id)
        recs = self._records
        out: list[RigidBodySample] = []
        i = self._pos
        t_end = None
        while i < len(recs):
            s = recs[i]
            if s.body_id == body_id:
                if duration_s is not None:
                    if t_end is None:
                        t_end = s.host_time + duration_s
                    if s.host_time > t_end:
                        break
                out.append(s)
                if n is not None and len(out) == n:
                    i += 1
                    break
            i += 1
        if n is not None and len(out) < n:
            raise TrackerError(f"tracker: replay {self.source} ended: {len(out)} of {n} samples "
                               f"of body {body_id!r} left")
        if not out:
            raise TrackerError(f"tracker: replay {self.source} ended: no samples of body {body_id!r} left")
        self._pos = i
        return out
