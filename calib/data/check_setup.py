"""The checks of a run's setup: the root attributes, ``/array`` and ``/magnet``.

Each check takes the :class:`~calib.data.checking.CheckedFile` under check, reports every
problem it finds and, when its part is valid, puts what it loaded in the file's parts
(``attrs``, ``array`` with ``survey``, ``magnet``). :func:`check_array` also sets the sensor
count N the readings are held against. :func:`survey_problem` is the rule on a sensor
survey's scatter, shared with the writer.
"""

from __future__ import annotations

from typing import Any

import h5py
import numpy as np

from calib.data.checking import MISSING, CheckedFile, attr_value, is_int, is_real, read_as
from calib.data.schema import (
    KNOWN_MAJORS,
    MAGNET_ATTRS,
    MAGNET_DIMS,
    N_COMPLETE,
    ROOT_IDS,
    ROTATION_TOL,
    SCHEMA,
    SCHEMA_RE,
    SOURCES,
    entry,
    shape_text,
)
from pirnet.geometry import MAGNET_SHAPES, MagnetSpec, SensorArray

# --------------------------------------------------------------------------------------
# root and array
# --------------------------------------------------------------------------------------


def check_root(c: CheckedFile) -> None:
    """The root attributes. A schema this reader does not know is reported and the file is
    checked as pirnet-calib/1 all the same, so that its other problems are listed too."""
    f = c.f
    schema = c.attr(f, "schema")
    if schema is MISSING:
        c.bad("/@schema", f"missing attribute 'schema' (expected {SCHEMA!r})")
    elif not isinstance(schema, str) or not SCHEMA_RE.match(schema):
        c.bad("/@schema", f"{schema!r} is not a pirnet-calib schema (expected {SCHEMA!r})")
    else:
        major = int(SCHEMA_RE.match(schema).group(1))
        if major not in KNOWN_MAJORS:
            c.bad("/@schema", f"unsupported major version {major} in {schema!r} "
                              f"(this reader knows {SCHEMA!r})")
    created = c.attr(f, "created")
    if created is MISSING:
        c.bad("/@created", "missing attribute 'created' (ISO-8601 UTC)")
    elif not isinstance(created, str) or not created:
        c.bad("/@created", f"must be an ISO-8601 string, got {created!r}")
    source = c.attr(f, "source")
    if source is MISSING:
        c.bad("/@source", f"missing attribute 'source' (one of {', '.join(SOURCES)})")
    elif source not in SOURCES:
        c.bad("/@source", f"{source!r} is not one of {', '.join(SOURCES)}")
    for key in ROOT_IDS:
        v = c.attr(f, key)
        if v is not MISSING and not isinstance(v, str):
            c.bad(f"/@{key}", f"must be a string, got {v!r}")
    c.parts["attrs"] = {k: attr_value(f.attrs[k]) for k in f.attrs if k != N_COMPLETE}


def _positions(c: CheckedFile, g: h5py.Group) -> tuple[np.ndarray | None, int | None]:
    """/array/positions when valid, and N (sensors) whenever its shape tells it."""
    e = entry("/array/positions")
    pos = c.dataset(g, e)
    if pos is None:
        return None, None
    if pos.shape[1] != 3 or pos.shape[0] < 1:
        c.bad(e.path, f"has shape {pos.shape}, expected (N, 3) with N >= 1")
        return None, None
    N = pos.shape[0]
    pos = read_as(e, pos[()])
    if not np.isfinite(pos).all():
        c.bad(e.path, "contains non-finite values")
        return None, N
    return pos, N


def _rotations(c: CheckedFile, g: h5py.Group, N: int | None) -> tuple[bool, np.ndarray | None]:
    """/array/rotations (None when absent); its rows are compared with N when N is known."""
    e = entry("/array/rotations")
    rot = c.dataset(g, e)
    if rot is None:
        return e.name not in g, None
    if rot.shape[1:] != (3, 3) or (N is not None and rot.shape[0] != N):
        c.bad(e.path, f"has shape {rot.shape}, expected {shape_text(e.shape, N=N)}"
              + (" with N from /array/positions" if N is not None else ""))
        return False, None
    rot = read_as(e, rot[()])
    if not np.isfinite(rot).all():
        c.bad(e.path, "contains non-finite values")
        return False, rot
    err = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2), initial=0.0)
    badi = np.flatnonzero((err > ROTATION_TOL) | (np.linalg.det(rot) <= 0))
    if badi.size:
        c.bad(e.path, f"matrix {badi[0]} is not a proper rotation ({badi.size} such matrices)")
        return False, rot
    return True, rot


def _labels(c: CheckedFile, g: h5py.Group, N: int | None) -> tuple[bool, tuple[str, ...] | None]:
    """/array/labels (None when absent): N distinct, non-empty names."""
    e = entry("/array/labels")
    d = c.dataset(g, e)
    if d is None:
        return e.name not in g, None
    if N is not None and d.shape[0] != N:
        c.bad(e.path, f"has {d.shape[0]} names, expected N = {N} (from /array/positions)")
        return False, None
    names = tuple(x.decode() if isinstance(x, bytes) else str(x) for x in d[()].tolist())
    seen = [x for i, x in enumerate(names) if x in names[:i]]
    if seen:
        c.bad(e.path, f"{seen[0]!r} names more than one sensor")
        return False, None
    if any(not x.strip() for x in names):
        c.bad(e.path, "an empty sensor name")
        return False, None
    return True, names


def survey_problem(rms: np.ndarray, count: np.ndarray) -> tuple[str, str] | None:
    """What is wrong with a sensor survey's scatter (N values each, shapes already checked):
    ``(HDF5 path, what)``, or None."""
    if not (np.isfinite(rms).all() and (rms >= 0).all()):
        return "/array/survey_rms_m", "must be finite distances >= 0 (m)"
    if not (count >= 1).all():
        return "/array/survey_count", "must be >= 1 (the surveys of each sensor)"
    return None


def _survey(c: CheckedFile, g: h5py.Group, N: int | None) -> tuple[bool, tuple[np.ndarray, np.ndarray] | None]:
    """/array/survey_rms_m and /array/survey_count (None when both are absent): both or
    neither, N values each."""
    er, ec = entry("/array/survey_rms_m"), entry("/array/survey_count")
    has = c.pair(g, er, ec)
    if not any(has):
        return True, None
    if not all(has):
        return False, None
    got = []
    for e in (er, ec):
        d = c.dataset(g, e)
        if d is None:
            return False, None
        if N is not None and d.shape[0] != N:
            c.bad(e.path, f"has {d.shape[0]} values, expected N = {N} (from /array/positions)")
            return False, None
        got.append(read_as(e, d[()]))
    if got[0].shape != got[1].shape:
        c.bad(ec.path, f"has {got[1].size} values, but /array/survey_rms_m has {got[0].size}")
        return False, None
    problem = survey_problem(*got)
    if problem:
        c.bad(*problem)
        return False, None
    return True, (got[0], got[1])


def _grid_shape(c: CheckedFile, g: h5py.Group, N: int | None) -> tuple[bool, tuple[int, int] | None]:
    grid = c.attr(g, "grid_shape")
    if grid is MISSING:
        return True, None
    arr = np.asarray(grid)
    if (arr.shape != (2,) or arr.dtype.kind not in "iuf" or not np.all(np.isfinite(arr))
            or not np.all(arr == np.round(arr)) or not np.all(arr > 0)):
        c.bad("/array@grid_shape", f"must be a pair of positive integers, got {grid!r}")
        return False, None
    rows, cols = int(arr[0]), int(arr[1])
    if N is not None and rows * cols != N:
        c.bad("/array@grid_shape", f"{rows} x {cols} = {rows * cols} "
                                   f"but /array/positions has N = {N} sensors")
        return False, (rows, cols)
    return True, (rows, cols)


def check_array(c: CheckedFile) -> None:
    """/array: every attribute and dataset is checked even when /array/positions is missing
    or broken; only the comparisons with its N are then left out."""
    g = c.group("/array")
    if g is None:
        return
    pos, c.N = _positions(c, g)
    ok_rot, rot = _rotations(c, g, c.N)
    ok_grid, grid = _grid_shape(c, g, c.N)
    ok = pos is not None and ok_rot and ok_grid
    model = c.attr(g, "sensor_model")
    if model is MISSING:
        model = None
    elif not isinstance(model, str):
        c.bad("/array@sensor_model", f"must be a string, got {model!r}")
        ok = False
    scales = {}
    for key in ("full_scale_T", "lsb_T"):
        v = c.attr(g, key)
        if v is MISSING:
            scales[key] = None
        elif not is_real(v) or v <= 0:
            c.bad(f"/array@{key}", f"must be a positive finite number of tesla, got {v!r}")
            ok = False
        else:
            scales[key] = float(v)
    ok_labels, labels = _labels(c, g, c.N)
    ok_survey, c.parts["survey"] = _survey(c, g, c.N)
    ok = ok and ok_labels and ok_survey
    if ok:
        try:
            c.parts["array"] = SensorArray(positions=pos, rotations=rot, grid_shape=grid,
                                           sensor_model=model, labels=labels, **scales)
        except ValueError as e:
            c.bad("/array", str(e))


# --------------------------------------------------------------------------------------
# magnet
# --------------------------------------------------------------------------------------


def _magnet_dims(c: CheckedFile, g: h5py.Group, shape: Any, kw: dict) -> bool:
    ok = True
    needs_dims = shape in ("ring", "cylinder", "stack")
    for key in MAGNET_DIMS:
        v = c.attr(g, key)
        if v is MISSING:
            if needs_dims:
                c.bad(f"/magnet@{key}", f"missing attribute {key!r} (required for a {shape})")
                ok = False
        elif not is_real(v) or v < 0 or (v == 0 and key != "inner_diameter_m"):
            c.bad(f"/magnet@{key}", f"must be a positive finite length in metres, got {v!r}")
            ok = False
        else:
            kw[key] = float(v)
    if needs_dims and "inner_diameter_m" not in kw and ok:
        kw["inner_diameter_m"] = 0.0
    return ok


def _positive(c: CheckedFile, g: h5py.Group, key: str, kw: dict, *, required: str = "") -> bool:
    """A positive finite number attribute into ``kw``; ``required`` says why it must be there."""
    v = c.attr(g, key)
    if v is MISSING:
        if required:
            c.bad(f"/magnet@{key}", f"missing attribute {key!r} ({required})")
        return not required
    if not is_real(v) or v <= 0:
        c.bad(f"/magnet@{key}", f"must be a positive finite number, got {v!r}")
        return False
    kw[key] = float(v)
    return True


def check_magnet(c: CheckedFile) -> None:
    """/magnet: its shape, dimensions, count, grade, remanence and moment, every attribute
    checked; the project's own attributes are kept as the magnet's extras."""
    g = c.group("/magnet")
    if g is None:
        return
    ok = True
    shape = c.attr(g, "shape")
    if shape is MISSING:
        c.bad("/magnet@shape", f"missing attribute 'shape' (one of {', '.join(MAGNET_SHAPES)})")
        ok = False
    elif shape not in MAGNET_SHAPES:
        c.bad("/magnet@shape", f"{shape!r} is not one of {', '.join(MAGNET_SHAPES)}")
        ok = False
    kw: dict[str, Any] = {}
    ok &= _magnet_dims(c, g, shape, kw)
    count = c.attr(g, "count")
    if count is not MISSING:
        if (not is_int(count) and not (is_real(count) and float(count).is_integer())) \
                or int(count) < 1:
            c.bad("/magnet@count", f"must be a positive integer, got {count!r}")
            ok = False
        else:
            kw["count"] = int(count)
    grade = c.attr(g, "grade")
    if grade is MISSING:
        kw["grade"] = None
    elif not isinstance(grade, str):
        c.bad("/magnet@grade", f"must be a string, got {grade!r}")
        ok = False
    else:
        kw["grade"] = grade
    ok &= _positive(c, g, "remanence_T", kw)
    ok &= _positive(c, g, "moment_Am2", kw, required="required, A·m²")
    extras = {k: attr_value(g.attrs[k]) for k in g.attrs if k not in MAGNET_ATTRS}
    if ok:
        try:
            c.parts["magnet"] = MagnetSpec(shape=shape, extras=extras, **kw)
        except ValueError as e:
            c.bad("/magnet", str(e))

