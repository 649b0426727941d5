"""Rows of a long or wide table into frames, frames into configurations and background captures.

A *frame* is one reading of every sensor at one instant. In the ``long`` layout a frame is
the rows that share a ``table.frame`` id, or a (configuration, sample) pair, or else a block
of N consecutive rows; in the ``wide`` layout it is one row. Frames group into
configurations by a configuration id column, by K consecutive frames, or one frame each;
background frames (a flag column, or a table of their own) group into captures the same way
unless ``background.capture`` says otherwise. Everything comes out in SI units, in the
table's frame, as a :class:`Raw` run; :mod:`calib.data.interop.build` takes it from there.

Data problems raise :class:`~calib.data.dataset.DatasetError` with one line naming the table,
the line or row, and the mapping key involved.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.data.dataset import DatasetError
from calib.data.interop.mapping import Mapping, Orientation
from calib.data.interop.orient import OrientationError, magnet_axes, mean_rotation, rotations
from calib.data.interop.tables import Column, DataTable
from pirnet.pose import axis_angle_between, rotation_angle

_TRUE = {"1", "true", "yes", "y", "t", "valid", "ok"}
_FALSE = {"0", "false", "no", "n", "f", "invalid", ""}


@dataclass
class Survey:
    """Sensor positions (N, 3) m and rotations (N, 3, 3) or None reduced from repeated surveys,
    the RMS 3-D distance (m) of each sensor's surveys from the position kept, and their count."""

    positions: np.ndarray
    rotations: np.ndarray | None
    rms_m: np.ndarray
    count: np.ndarray


@dataclass
class Raw:
    """A run as read from the table, SI units, the table's frame, sensors 0..N-1: what the
    import has before the array frame is built and the mapping's sensors, magnet and
    attributes are added (:func:`calib.data.interop.build.build_dataset`, the one place that
    turns it into a :class:`~calib.data.dataset.Dataset`).

    A quantity the dataset also holds has the dataset's field name: ``B``, ``t``, ``pose``,
    ``valid``, ``temperature``, ``pose_std``, ``tcp``, ``background_B``, ``background_t``,
    ``extras``, and ``survey_rms_m`` / ``survey_count`` (a survey of the table's, measured
    here; the dataset takes them, else the mapping's). Only the frame differs: ``pose`` is in
    the table's frame until ``frame.build = "from_sensors"`` moves it. ``positions`` and
    ``rotations`` are the table's sensor positions and rotations (a survey or a MATLAB
    variable; None when the mapping gives them), the dataset's ``array.positions`` and
    ``array.rotations`` once in the array frame. ``n_rows``, ``n_frames``, ``time_source``
    and ``notes`` are the import's own account of what it read.
    """

    B: np.ndarray  # (C, S, N, 3) T, sensor axes
    t: np.ndarray  # (C, S) s
    pose: np.ndarray  # (C, 6) m, unit axis
    valid: np.ndarray | None = None
    temperature: np.ndarray | None = None
    pose_std: np.ndarray | None = None
    tcp: np.ndarray | None = None
    background_B: np.ndarray | None = None
    background_t: np.ndarray | None = None
    positions: np.ndarray | None = None  # (N, 3) from the table (survey or variable)
    rotations: np.ndarray | None = None  # (N, 3, 3) from the table
    survey_rms_m: np.ndarray | None = None  # (N,) the scatter of the sensor survey measured here
    survey_count: np.ndarray | None = None  # (N,) how many surveys each sensor's position came from
    extras: dict = field(default_factory=dict)
    n_rows: int = 0
    n_frames: int = 0
    time_source: str = ""
    notes: list[str] = field(default_factory=list)


@dataclass
class Frames:
    """F frames of one table, in order of first appearance."""

    B: np.ndarray  # (F, N, 3)
    first_row: np.ndarray  # (F,) the frame's first table row
    row_frame: np.ndarray  # (R,) the frame of each row
    background: np.ndarray  # (F,) bool
    config: list | None = None  # (F,) configuration id labels
    sample: list | None = None  # (F,) sample labels (order within a configuration)
    t: np.ndarray | None = None  # (F,)
    valid: np.ndarray | None = None  # (F,) bool
    temperature: np.ndarray | None = None
    row_sensor: np.ndarray | None = None  # (R,) the sensor of each row (long layout)


class _Reader:
    """One table read under one mapping: columns by mapping key, messages with locations."""

    def __init__(self, m: Mapping, tab: DataTable) -> None:
        self.m, self.tab = m, tab

    def col(self, name: str, key: str) -> Column:
        return self.tab.get(name, self.m.file, key)

    def bad(self, row: int | None, key: str, what: str) -> DatasetError:
        at = f"{self.tab.row_label(row)}: " if row is not None else ""
        return DatasetError(f"{self.tab.path}: {at}{what} ({key})")

    def numbers(self, name: str, key: str, exp10: int = 0, offset: Any = None) -> np.ndarray:
        try:
            return self.col(name, key).numbers(exp10, offset)
        except ValueError as e:
            i, text = e.args
            raise self.bad(i, key, f"column {name!r}: {text!r} is not a number") from None

    def stack(self, names: tuple[str, ...], key: str, exp10: int = 0) -> np.ndarray:
        return np.stack([self.numbers(n, key, exp10) for n in names], axis=-1)

    def flags(self, name: str, key: str) -> np.ndarray:
        """A valid-style column: 1/0, true/false, yes/no."""
        col = self.col(name, key)
        if col.numeric:
            v = col.numbers()
            bad = np.flatnonzero(~np.isin(v, (0.0, 1.0)))
            if bad.size:
                raise self.bad(int(bad[0]), key, f"column {name!r}: {float(v[bad[0]])!r} is not 0 or 1")
            return v == 1.0
        out = np.zeros(col.n, dtype=bool)
        for i, s in enumerate(col.labels()):
            s = s.lower()
            if s in _TRUE:
                out[i] = True
            elif s not in _FALSE:
                raise self.bad(i, key, f"column {name!r}: {s!r} is not true/false, yes/no or 1/0")
        return out

    def indices(self, name: str, key: str) -> np.ndarray:
        """Sensor index column → 0-based integers: numbers counted from ``index_base``; with
        ``sensors.names``, a column of text (not numbers) holding those names."""
        col = self.col(name, key)
        names = self.m.sensors.names
        if names is not None and not col.numeric:
            index = {x: i for i, x in enumerate(names)}
            labels = col.labels()
            out = np.fromiter((index.get(x, -1) for x in labels), dtype=np.int64, count=len(labels))
            bad = np.flatnonzero(out < 0)
            if bad.size:
                raise self.bad(int(bad[0]), f"{key}; sensors.names", f"column {name!r}: sensor "
                                                                     f"{labels[bad[0]]!r} is not one of sensors.names")
            return out
        v = self.numbers(name, key)
        bad = np.flatnonzero(~np.isfinite(v) | (v != np.round(v)))
        if bad.size:
            raise self.bad(int(bad[0]), key, f"column {name!r}: {float(v[bad[0]])!r} is not a sensor index")
        return v.astype(np.int64) - self.m.sensors.index_base


def _first_appearance(labels: list) -> tuple[np.ndarray, list]:
    """Integer ids (0, 1, ... in order of first appearance) for hashable labels."""
    seen: dict = {}
    ids = np.fromiter((seen.setdefault(x, len(seen)) for x in labels), dtype=np.int64, count=len(labels))
    return ids, list(seen)


def _is_background(m: Mapping, r: _Reader) -> np.ndarray | None:
    b = m.background
    if b.column is None:
        return None
    col = r.col(b.column, "background.column")
    labels = col.labels()
    values = {v.lower() if isinstance(v, str) else v for v in b.values}
    nums = {v for v in values if isinstance(v, float)}
    texts = {v for v in values if isinstance(v, str)}
    out = np.zeros(len(labels), dtype=bool)
    for i, x in enumerate(labels):
        if isinstance(x, float):
            out[i] = x in nums or (x in (0.0, 1.0) and ("true" if x else "false") in texts)
        else:
            s = x.lower()
            try:
                out[i] = s in texts or float(s) in nums
            except ValueError:
                out[i] = False
    return out


def _pattern_columns(r: _Reader, pattern: str, axes: tuple[str, ...], key: str,
                     N_hint: int | None) -> list[tuple[str, str, str]]:
    """The wide columns of each sensor, ``[(x, y, z) names]`` for sensors 0..N-1."""
    base = r.m.sensors.index_base
    parts = re.split(r"(\{i\}|\{axis\})", pattern)
    rx = "".join("(?P<i>\\d+)" if p == "{i}" else
                 "(?P<axis>" + "|".join(re.escape(a) for a in axes) + ")" if p == "{axis}" else
                 re.escape(p) for p in parts)
    found: dict[int, dict[str, str]] = {}
    for name in r.tab.columns:
        mt = re.fullmatch(rx, name)
        if mt:
            found.setdefault(int(mt.group("i")), {})[mt.group("axis")] = name
    if not found:
        example = pattern.replace("{i}", str(base)).replace("{axis}", axes[0])
        raise r.m.fail(key, f"{pattern!r} matches no column of {r.tab.path} (e.g. {example!r}: "
                            f"{r.tab.close_matches(example)})")
    N = N_hint if N_hint is not None else max(found) - base + 1
    extra = sorted(i for i in found if not base <= i < base + N)
    if extra:
        raise DatasetError(f"{r.tab.path}: column {found[extra[0]].popitem()[1]!r}: sensor {extra[0]}, "
                           f"but the mapping has {N} sensors numbered from {base} (sensor count "
                           f"mismatch; {key})")
    out = []
    for i in range(base, base + N):
        have = found.get(i, {})
        for a in axes:
            if a not in have:
                missing = pattern.replace("{i}", str(i)).replace("{axis}", a)
                raise r.m.fail(key, f"missing component: no column {missing!r} for sensor {i} in "
                                    f"{r.tab.path} ({r.tab.close_matches(missing)})")
        out.append(tuple(have[a] for a in axes))
    return out


def _per_row(m: Mapping, r: _Reader, background_table: bool) -> dict:
    """The per-row columns every layout shares (time, valid, temperature, flags, ids). A
    background table needs only the field (and the time column when it has it: without one it
    is a constant background); validity and temperature are not part of a background capture."""
    rd, out = m.readings, {}
    has = r.tab.columns.__contains__
    if rd.time is not None and (not background_table or has(rd.time)):  # else: a constant background
        out["t"] = r.numbers(rd.time, "readings.time")  # in time_unit: scaled after the origin
    if rd.valid is not None and not background_table:
        out["valid"] = r.flags(rd.valid, "readings.valid")
    if rd.temperature is not None and not background_table:
        out["temperature"] = r.numbers(rd.temperature, "readings.temperature", 0, rd.temperature_offset)
    bg = None if background_table else _is_background(m, r)
    if bg is not None:
        out["background"] = bg
    if m.configs.by == "column" and (not background_table or has(m.configs.column)):
        out["config"] = r.col(m.configs.column, "configs.column").labels()
    if m.configs.sample is not None and (not background_table or has(m.configs.sample)):
        out["sample"] = r.col(m.configs.sample, "configs.sample").labels()
    return out


def _reduce(values: np.ndarray, row_frame: np.ndarray, F: int, how: str) -> np.ndarray:
    """Per-row values → per-frame: 'first', 'min', 'all' (bool) or 'same-else-mean'."""
    if how == "all":
        out = np.ones(F, dtype=bool)
        np.logical_and.at(out, row_frame, values)
        return out
    if how == "min":
        out = np.full(F, np.inf)
        np.minimum.at(out, row_frame, values)
        return out
    first = np.full(F, -1, dtype=np.int64)
    order = np.arange(row_frame.size)[::-1]
    first[row_frame[order]] = order
    out = values[first].astype(np.float64)
    if how == "same-else-mean":
        differs = np.zeros(F, dtype=bool)
        np.logical_or.at(differs, row_frame, values != out[row_frame])
        if differs.any():
            s = np.zeros(F)
            n = np.zeros(F)
            np.add.at(s, row_frame, values)
            np.add.at(n, row_frame, 1.0)
            out = np.where(differs, s / n, out)
    return out


def frames_of(m: Mapping, tab: DataTable, N_hint: int | None, *, background_table: bool = False
              ) -> tuple[Frames, int, dict]:
    """The frames of one long or wide table, the sensor count N, and per-row pose columns."""
    r = _Reader(m, tab)
    f = m.field
    exp10 = m.background_exp10 if background_table else f.exp10
    if m.table.layout == "wide":
        names = _pattern_columns(r, f.pattern, f.axes, "field.pattern", N_hint)
        N = len(names)
        B = np.stack([r.stack(c, "field.pattern", exp10) for c in names], axis=1)  # (R, N, 3)
        R = B.shape[0]
        rows = _per_row(m, r, background_table)
        row_frame = np.arange(R)
        first = np.arange(R)
        F = R
    else:
        Bc = r.stack(f.columns, "field.columns", exp10)  # (R, 3)
        R = Bc.shape[0]
        if m.sensors.index is not None:
            sensor = r.indices(m.sensors.index, "sensors.index")
            if sensor.size and sensor.min() < 0:
                i = int(np.argmin(sensor))
                raise r.bad(i, "sensors.index_base", f"sensor index {sensor[i] + m.sensors.index_base} "
                                                     f"is below index_base = {m.sensors.index_base}")
            N = N_hint if N_hint is not None else (int(sensor.max()) + 1 if R else 0)
            over = np.flatnonzero(sensor >= N)
            if over.size:
                i = int(over[0])
                raise r.bad(i, "sensors.index", f"sensor {m.sensor_label(sensor[i])}, but the "
                                                f"mapping has {N} sensors (sensor count mismatch)")
        else:
            N = N_hint if N_hint is not None else 1
            sensor = np.arange(R) % N
        rows = _per_row(m, r, background_table)
        if m.table.frame is not None and (not background_table or m.table.frame in tab.columns):
            row_frame, _ = _first_appearance(r.col(m.table.frame, "table.frame").labels())
        elif "config" in rows and "sample" in rows:
            flag = rows.get("background", np.zeros(R, bool)).tolist()
            row_frame, _ = _first_appearance(list(zip(flag, rows["config"], rows["sample"])))
        else:
            if R % N:
                raise DatasetError(f"{tab.path}: {R} rows are not whole frames of {N} sensors; "
                                   "name the frame id column (table.frame) or check sensors.count")
            row_frame = np.arange(R) // N
        F = int(row_frame.max()) + 1 if R else 0
        slot = row_frame * N + sensor
        order = np.argsort(slot, kind="stable")
        dup = np.flatnonzero(slot[order][1:] == slot[order][:-1])
        if dup.size:
            a, b = sorted((int(order[dup[0]]), int(order[dup[0] + 1])))
            raise r.bad(b, "sensors.index", f"duplicate sensor {m.sensor_label(sensor[b])} in "
                                            f"one frame (also at {tab.row_label(a)})")
        count = np.bincount(row_frame, minlength=F)
        short = np.flatnonzero(count != N)
        if short.size:
            fr = int(short[0])
            rows_f = np.flatnonzero(row_frame == fr)
            have = set(sensor[rows_f].tolist())
            miss = [m.sensor_label(i) for i in range(N) if i not in have]
            raise r.bad(int(rows_f[0]), "sensors.index", f"frame has {count[fr]} of {N} sensors "
                                                         f"(sensor count mismatch; missing "
                                                         f"{', '.join(map(str, miss[:5]))})")
        B = np.full((F, N, 3), np.nan)
        B[row_frame, sensor] = Bc
        first = np.full(F, -1, dtype=np.int64)
        rev = np.arange(R)[::-1]
        first[row_frame[rev]] = rev
    fr = Frames(B=B, first_row=first, row_frame=row_frame,
                background=np.ones(F, bool) if background_table else np.zeros(F, bool),
                row_sensor=None if m.table.layout == "wide" else sensor)
    if "background" in rows and not background_table:
        bgr = rows["background"]
        fr.background = _reduce(bgr, row_frame, F, "all")
        mixed = np.flatnonzero(fr.background[row_frame] != bgr)
        if mixed.size:
            raise r.bad(int(mixed[0]), "background.column", "frame mixes background and magnet rows")
    for key in ("config", "sample"):
        if key in rows:
            labels = rows[key]
            per = [labels[i] for i in first]
            odd = [i for i in range(R) if labels[i] != per[row_frame[i]]]
            if odd:
                raise r.bad(odd[0], f"configs.{'column' if key == 'config' else key}",
                            f"rows of one frame disagree on {key} ({labels[odd[0]]!r} vs "
                            f"{per[row_frame[odd[0]]]!r})")
            setattr(fr, key, per)
    if "t" in rows:
        fr.t = _reduce(rows["t"], row_frame, F, "min")
    if "valid" in rows:
        fr.valid = _reduce(rows["valid"], row_frame, F, "all")
    if "temperature" in rows:
        fr.temperature = _reduce(rows["temperature"], row_frame, F, "same-else-mean")
    return fr, N, {"reader": r, "rows": R}


# --------------------------------------------------------------------------------------
# poses and surveys per row
# --------------------------------------------------------------------------------------


def _orient(r: _Reader, o: Orientation, raw: np.ndarray, rows: np.ndarray, *, full: bool) -> np.ndarray:
    try:
        if full:
            return rotations(o.convention, raw, tol=o.unit_tol, angle_unit=o.angle_unit,
                             matrix_order=o.matrix_order)
        return magnet_axes(o.convention, raw, o.magnetic_axis, tol=o.unit_tol,
                           angle_unit=o.angle_unit, matrix_order=o.matrix_order)
    except OrientationError as e:
        tol_key = f"{o.key}.unit_tol" if "norm" in e.what or "orthonormal" in e.what else f"{o.key}.columns"
        raise r.bad(int(rows[e.row]), f"{o.key}.orientation = {o.convention!r}; {tol_key}", e.what) from None


def row_poses(m: Mapping, r: _Reader, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (M, 3) m and unit axes (M, 3) of the given table rows."""
    p = m.pose
    pos = r.stack(p.position, "pose.position", p.exp10)[rows]
    bad = np.flatnonzero(~np.isfinite(pos).all(axis=1))
    if bad.size:
        raise r.bad(int(rows[bad[0]]), "pose.position", "missing or non-finite magnet position")
    raw = r.stack(p.orientation.columns, "pose.columns")[rows]
    return pos, _orient(r, p.orientation, raw, rows, full=False)


def agree(dev: np.ndarray, rows: list[int], tol: float, what: str, key: str, r: _Reader,
          label: str, ref: str | None = None) -> None:
    """Refuse deviations ``dev`` (of rows of one group, from ``ref``: by default its first
    row) beyond ``tol``."""
    beyond = np.flatnonzero(np.asarray(dev) > tol)
    if beyond.size:
        k = int(beyond[0])
        raise r.bad(rows[k], key, f"{label}: {what} differs from {ref or r.tab.row_label(rows[0])} by "
                                  f"{dev[k]:.4g}, beyond {tol:g}")


def _angle(u: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """Degrees between axes ``u`` (m, 3) and ``u0`` (3,)."""
    return np.degrees(axis_angle_between(u, u0))


def _rot_angle(R: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """Degrees of the rotations taking ``R0`` (3, 3) to each of ``R`` (m, 3, 3)."""
    return np.degrees(rotation_angle(np.einsum("ji,mjk->mik", R0, R)))


def _kept(values: np.ndarray, reduce: str) -> np.ndarray:
    """The value kept of one sensor's surveys (m, ...): the first, or their mean (bit for bit
    the surveyed value when they are all the same); rotations by their chordal mean."""
    if reduce == "first" or (values == values[0]).all():
        return values[0]
    return mean_rotation(values) if values.ndim == 3 else values.mean(axis=0)


def survey(m: Mapping, tab: DataTable, N: int) -> Survey:
    """The sensor survey from a survey table (a row per sensor survey) or the main table's
    per-row columns: each sensor's surveys reduced by ``sensors.survey.reduce`` (their mean,
    or the first), a survey farther than ``tol_m`` / ``tol_deg`` from the one kept refused."""
    sv = m.sensors.survey
    r = _Reader(m, tab)
    key = "sensors.survey"
    if sv.position_pattern is not None:  # wide main table: a column per sensor and axis
        names = _pattern_columns(r, sv.position_pattern, ("x", "y", "z"), f"{key}.position_pattern", N)
        P = np.stack([r.stack(c, f"{key}.position_pattern", m.sensors.exp10) for c in names], axis=1)
        sensor = np.repeat(np.arange(N)[None, :], P.shape[0], axis=0).reshape(-1)
        rows = np.repeat(np.arange(P.shape[0]), N)
        pos_rows = P.reshape(-1, 3)
        rot_rows = None
    else:
        own = sv.table is not None or sv.variable is not None
        idx_col = sv.index if own else m.sensors.index
        idx_key = f"{key}.index" if own else "sensors.index"
        pos_rows = r.stack(sv.position, f"{key}.position", m.sensors.exp10)
        rows = np.arange(pos_rows.shape[0])
        if idx_col is None:
            sensor = rows % N
        else:
            sensor = r.indices(idx_col, idx_key)
        rot_rows = None
        if sv.orientation is not None:
            o = sv.orientation
            raw = r.stack(o.columns, f"{key}.columns")
            rot_rows = _orient(r, o, raw, rows, full=True)
        out = np.flatnonzero((sensor < 0) | (sensor >= N))
        if out.size:
            i = int(out[0])
            raise r.bad(i, idx_key, f"sensor {m.sensor_label(sensor[i])}, but the mapping has "
                                    f"{N} sensors (sensor count mismatch)")
    got = Survey(np.full((N, 3), np.nan), None if rot_rows is None else np.full((N, 3, 3), np.nan),
                 np.zeros(N), np.zeros(N, dtype=np.int64))
    rule = f"{key}.reduce = {sv.reduce!r}"
    for s in range(N):
        label = f"sensor {m.sensor_label(s)}"
        mine = np.flatnonzero((sensor == s) & np.isfinite(pos_rows).all(axis=1))
        if not mine.size:
            raise DatasetError(f"{tab.path}: no survey of {label} ({key}.position)")
        at = [int(rows[i]) for i in mine]
        ref = f"the mean of its {mine.size} surveys" if sv.reduce == "mean" else None
        got.positions[s] = _kept(pos_rows[mine], sv.reduce)
        d = np.linalg.norm(pos_rows[mine] - got.positions[s], axis=1)
        agree(d, at, sv.tol_m, "surveyed position (m)", f"{key}.tol_m; {rule}", r, label, ref)
        got.rms_m[s] = np.sqrt(np.mean(d ** 2))
        got.count[s] = mine.size
        if rot_rows is not None:
            got.rotations[s] = _kept(rot_rows[mine], sv.reduce)
            a = _rot_angle(rot_rows[mine], got.rotations[s])
            agree(a, at, sv.tol_deg, "surveyed orientation (deg)", f"{key}.tol_deg; {rule}", r, label, ref)
    return got
