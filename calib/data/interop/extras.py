"""The project's own per-configuration datasets (``/configs/<name>``, e.g. ``target_pose``,
``body_quat_wxyz``, ``overflow``) read from a table or a ``.mat`` file as ``[configs.extras]``
says (:class:`~calib.data.interop.specs.ExtraSpec`).

From a long or wide table: a value per configuration is read from the configuration's first
row and must be the same on every row of it; a value per reading from the reading's first
row, the same on every row of the reading; a value per reading and sensor from each row (long)
or from a column per sensor (wide, ``pattern``). Cells are converted to the declared ``dtype``
exactly (integers as written, booleans as ``readings.valid`` reads them: 1/0, true/false,
yes/no; floats as the double the text reads as). Readings
padded by ``configs.pad_short`` get NaN, 0 or false. From a ``.mat`` file the variable is taken
whole, reshaped to ``shape`` (MATLAB drops trailing singleton dimensions) and cast to ``dtype``
when the values survive the cast unchanged.
"""

from __future__ import annotations

import numpy as np

from calib.data.dataset import DatasetError
from calib.data.interop.grouping import _FALSE, _TRUE, Frames, _Reader
from calib.data.interop.specs import ExtraSpec, Mapping


def _key(e: ExtraSpec) -> str:
    return f"configs.extras.{e.name}"


def _cells(r: _Reader, name: str, e: ExtraSpec, rows: np.ndarray) -> np.ndarray:
    """Column ``name`` at ``rows`` as ``e.dtype``, exactly; one line for a cell that is not."""
    key = _key(e)
    dtype = np.dtype(e.dtype)
    if dtype.kind == "f":
        return r.numbers(name, key)[rows].astype(dtype)
    col = r.col(name, key)
    what = "0 or 1 (true/false)" if dtype.kind == "b" else f"an integer ({e.dtype})"
    if col.text is None:  # a .mat column
        v = np.asarray(col.values).reshape(-1)[rows]
        ok = np.isin(v, (0, 1)) if dtype.kind == "b" else np.isfinite(v) & (v == np.round(v))
        if v.dtype.kind not in "biuf" or not ok.all():
            i = 0 if v.dtype.kind not in "biuf" else int(np.flatnonzero(~ok)[0])
            raise r.bad(int(rows[i]), key, f"column {name!r}: {v[i]!r} is not {what}")
        return v.astype(dtype)
    text = np.asarray(col.text)[rows] if rows.size else np.zeros(0, dtype="<U1")
    if dtype.kind == "b":
        one, zero = text == "1", text == "0"
        if (one | zero).all():
            return one
        low = np.char.lower(np.char.strip(text))
        one, zero = np.isin(low, sorted(_TRUE)), np.isin(low, sorted(_FALSE))
        bad = np.flatnonzero(~(one | zero))
        if bad.size:
            raise r.bad(int(rows[bad[0]]), key, f"column {name!r}: {str(text[bad[0]])!r} is not {what}")
        return one
    try:
        return np.char.strip(text).astype(dtype)
    except (ValueError, OverflowError):
        for i, c in enumerate(text.tolist()):
            try:
                np.asarray(c.strip()).astype(dtype)
            except (ValueError, OverflowError):
                raise r.bad(int(rows[i]), key, f"column {name!r}: {c!r} is not {what}") from None
        raise


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise equality of (M, k) values, NaN equal to NaN."""
    eq = a == b
    if a.dtype.kind == "f":
        eq |= np.isnan(a) & np.isnan(b)
    return eq.all(axis=1)


def _agree(r: _Reader, e: ExtraSpec, vals: np.ndarray, rows: np.ndarray, ref: np.ndarray,
           what: str) -> None:
    """Rows ``rows`` must hold the values of their reference rows (``ref``, same length)."""
    pos = np.searchsorted(rows, ref)
    bad = np.flatnonzero(~_same(vals, vals[pos]))
    if bad.size:
        k = int(bad[0])
        raise r.bad(int(rows[k]), _key(e), f"/configs/{e.name}: rows of one {what} disagree "
                                           f"(see {r.tab.row_label(int(ref[k]))})")


def _pad(out: np.ndarray, present: np.ndarray) -> np.ndarray:
    if not present.all():
        out[~present] = np.nan if out.dtype.kind == "f" else 0
    return out


def table_extras(m: Mapping, r: _Reader, fr: Frames, take: np.ndarray, present: np.ndarray,
                 N: int) -> dict[str, np.ndarray]:
    """The extras of a long or wide table: ``take`` (C, S) frame index of each reading,
    ``present`` (C, S) false where padded."""
    C, S = take.shape
    F = fr.first_row.size
    frame_used = np.zeros(F, dtype=bool)
    frame_used[take[present]] = True
    rows = np.flatnonzero(frame_used[fr.row_frame])  # the rows of the magnet's readings
    cfg_of_frame = np.full(F, -1)
    for c in range(C):
        cfg_of_frame[take[c][present[c]]] = c
    out: dict[str, np.ndarray] = {}
    for name, e in m.configs.extras.items():
        k = e.size
        if e.per == "sensor" and e.pattern is not None:  # wide: a column per sensor (and element)
            base = m.sensors.index_base
            used = np.flatnonzero(frame_used)
            got = np.stack([np.stack([_cells(r, e.pattern.format(i=i + base, j=j), e, fr.first_row[used])
                                      for j in range(k)], axis=-1) for i in range(N)], axis=1)
            per = np.zeros((F, N, k), dtype=got.dtype)
            per[used] = got
            vals = per[take]  # (C, S, N, k)
        else:
            v = np.stack([_cells(r, col, e, rows) for col in e.columns], axis=-1)  # (M, k)
            if e.per == "configuration":
                ref = fr.first_row[take[:, 0]][cfg_of_frame[fr.row_frame[rows]]]
                _agree(r, e, v, rows, ref, "configuration")
                vals = v[np.searchsorted(rows, fr.first_row[take[:, 0]])]  # (C, k)
            elif e.per == "reading":
                _agree(r, e, v, rows, fr.first_row[fr.row_frame[rows]], "reading")
                per = np.zeros((F, k), dtype=v.dtype)
                per[fr.row_frame[rows]] = v
                vals = per[take]  # (C, S, k)
            else:
                if fr.row_sensor is None:
                    raise m.fail(_key(e), 'per = "sensor" needs layout = long or a pattern (wide)')
                per = np.zeros((F, N, k), dtype=v.dtype)
                per[fr.row_frame[rows], fr.row_sensor[rows]] = v
                vals = per[take]  # (C, S, N, k)
        lead = {"configuration": (C,), "reading": (C, S), "sensor": (C, S, N)}[e.per]
        vals = vals.reshape(lead + tuple(e.shape))
        out[name] = vals if e.per == "configuration" else _pad(vals, present)
    return out


def array_extras(m: Mapping, variables: dict, path: str, C: int) -> dict[str, np.ndarray]:
    """The extras of a ``.mat`` file (layout ``arrays``): whole variables, configurations first."""
    out: dict[str, np.ndarray] = {}
    for name, e in m.configs.extras.items():
        key = _key(e)
        if e.variable not in variables:
            raise m.fail(key, f"no variable {e.variable!r} in {path}")
        v = np.asarray(variables[e.variable])
        if v.ndim < 1 or v.shape[0] != C:
            raise DatasetError(f"{path}: {e.variable}: has shape {v.shape}, expected {C} rows ({key})")
        if e.shape is not None:
            want = (C,) + tuple(e.shape)
            if v.size != int(np.prod(want)) or _squeezed(v.shape) != _squeezed(want):
                raise DatasetError(f"{path}: {e.variable}: has shape {v.shape}, expected {want} "
                                   f"({key}.shape)")
            v = v.reshape(want)
        if e.dtype is not None and v.dtype != np.dtype(e.dtype):
            if v.dtype.kind not in "biuf":
                raise DatasetError(f"{path}: {e.variable}: not a numeric array ({key})")
            cast = v.astype(e.dtype)
            if not np.array_equal(cast.astype(v.dtype), v, equal_nan=v.dtype.kind == "f"):
                raise DatasetError(f"{path}: {e.variable}: values change when stored as {e.dtype} "
                                   f"({key}.dtype)")
            v = cast
        out[name] = v
    return out


def _squeezed(shape: tuple) -> tuple:
    """A shape without its trailing singleton dimensions (the way MATLAB keeps it)."""
    s = list(shape)
    while len(s) > 2 and s[-1] == 1:
        s.pop()
    if len(s) == 2 and s[-1] == 1:
        s.pop()
    return tuple(s)
