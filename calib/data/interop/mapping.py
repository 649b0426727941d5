"""The import mapping (``procedures/import/*.toml``): which columns of another lab's table hold
what, in which units and conventions. Parsed into a validated :class:`Mapping`; every problem
is one :class:`~calib.config.loader.ProcedureError` line naming the file and the key, e.g.
``lab.toml: pose.magnetic_axis: only for a rotation convention (orientation = "axis" gives
the magnetization axis itself)``. ``docs/import-export.md`` documents every key; the
dataclasses it is parsed into are in :mod:`calib.data.interop.specs`.

A mapping may ``extends = "base.toml"`` another (tables merged key by key), so a per-run
mapping can amend a lab's base mapping. Column keys name table columns in the ``long`` and
``wide`` layouts and MATLAB variables (whole arrays) in the ``arrays`` layout.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from calib.config.loader import Table, load_toml_extending
from calib.data.interop.orient import CONVENTIONS, ROTATIONS, OrientationError, axes_matrix, signed_axis
from calib.data.interop.orient import rotations as to_rotations
from calib.data.interop.specs import (
    BACKGROUND_ROWS,
    CAPTURES,
    DEFAULT_BACKGROUND_VALUES,
    EXTRA_DTYPES,
    EXTRA_PER,
    GROUPINGS,
    LAYOUTS,
    RESERVED_ATTRS,
    SENSOR_ROTATION_TOL,
    SURVEY_REDUCE,
    SURVEY_TOLERANCES,
    BackgroundSpec,
    ConfigSpec,
    ExtraSpec,
    FieldSpec,
    Mapping,
    Orientation,
    PoseSpec,
    ReadingSpec,
    SensorSpec,
    SurveySpec,
    TableSpec,
)
from calib.data.interop.tables import FORMATS
from calib.data.interop.units import ANGLE_UNITS, FIELD_UNITS, LENGTH_UNITS, TEMPERATURE_UNITS, TIME_UNITS, scale_values
from calib.data.schema import CONFIG_NAMES
from pirnet.geometry import MAGNET_SHAPES, MagnetSpec

__all__ = ["Mapping", "Orientation", "ExtraSpec", "load_mapping"]

_TOP = {"description", "table", "attrs", "field", "sensors", "pose", "configs", "background",
        "readings", "frame", "magnet"}

# --------------------------------------------------------------------------------------
# small readers on top of loader.Table
# --------------------------------------------------------------------------------------


def _names(t: Table, key: str, n: int | None = None) -> tuple[str, ...] | None:
    if key not in t.data:
        return None
    v = t.data[key]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x.strip() for x in v):
        raise t.fail(key, f"expected a list of column names, got {v!r}")
    if n is not None and len(v) != n:
        raise t.fail(key, f"expected {n} column names, got {len(v)}: {v!r}")
    return tuple(x.strip() for x in v)


def _cols(t: Table, key: str, n: int, layout: str) -> tuple[str, ...] | str | None:
    """n column names (long, wide) or one variable name (arrays)."""
    if key not in t.data:
        return None
    if layout == "arrays":
        v = t.get(key, str)
        if not v.strip():
            raise t.fail(key, "expected a MATLAB variable name")
        return v.strip()
    return _names(t, key, n)


def _opt_str(t: Table, key: str) -> str | None:
    v = t.get(key, str, None)
    if v is not None and not v.strip():
        raise t.fail(key, "must not be empty")
    return None if v is None else v.strip()


def _unit(t: Table, key: str, units: dict, default: Any = ...) -> tuple[int, str]:
    if key not in t.data and default is not ...:
        return units[default], default
    u = t.get(key, str)
    if u not in units:
        raise t.fail(key, f"unknown unit {u!r} (one of {', '.join(units)})")
    return units[u], u


def _pos_float(t: Table, key: str, default: Any = None) -> float | None:
    v = t.get(key, float, default)
    if v is not None and not v > 0:
        raise t.fail(key, f"must be positive, got {v!r}")
    return v


def _template(t: Table, key: str) -> str | None:
    v = _opt_str(t, key)
    if v is not None:
        try:
            v.format(stem="run")
        except (KeyError, IndexError, ValueError):
            raise t.fail(key, f"{v!r}: the only placeholder is {{stem}} (the table's file "
                              "name without extension)") from None
    return v


def _only(t: Table, layouts: tuple[str, ...], layout: str, *keys: str) -> None:
    for k in keys:
        if k in t.data and layout not in layouts:
            raise t.fail(k, f"only for layout = {' or '.join(layouts)} (this mapping: {layout})")


def _exclusive(t: Table, *keys: str) -> None:
    given = [k for k in keys if k in t.data]
    if len(given) > 1:
        raise t.fail(given[1], f"ambiguous: {t.where(given[0])} and {t.where(given[1])} "
                               "both say it; keep one")


def _pattern(t: Table, key: str) -> str | None:
    v = _opt_str(t, key)
    if v is not None and ("{i}" not in v or "{axis}" not in v):
        raise t.fail(key, f"{v!r} must contain {{i}} (sensor index) and {{axis}}")
    return v


def _orientation(t: Table, layout: str, *, need_full: bool = False) -> Orientation:
    conv = t.get("orientation", str, choices=tuple(CONVENTIONS))
    if need_full and conv not in ROTATIONS:
        raise t.fail("orientation", f"{conv!r} gives no full rotation (one of {', '.join(ROTATIONS)})")
    cols = _names(t, "columns", CONVENTIONS[conv]) if layout != "arrays" else None
    axis = None
    if conv == "axis":
        if "magnetic_axis" in t.data:
            raise t.fail("magnetic_axis", 'only for a rotation convention (orientation = "axis" '
                                          "gives the magnetization axis itself)")
    elif not need_full:
        text = t.get("magnetic_axis", str)
        axis = signed_axis(text)
        if axis is None:
            raise t.fail("magnetic_axis", f"{text!r} is not a signed body axis such as \"+z\" or \"-x\"")
    elif "magnetic_axis" in t.data:
        raise t.fail("magnetic_axis", "a sensor has no magnetic axis")
    if "angle_unit" in t.data and conv != "rotvec":
        raise t.fail("angle_unit", "only for orientation = \"rotvec\"")
    if "matrix_order" in t.data and conv != "matrix":
        raise t.fail("matrix_order", "only for orientation = \"matrix\"")
    tol = _pos_float(t, "unit_tol", 1e-3)
    return Orientation(t.prefix, conv, cols, axis, t.get("angle_unit", str, "rad", choices=ANGLE_UNITS),
                       t.get("matrix_order", str, "row", choices=("row", "column")), tol)


# --------------------------------------------------------------------------------------
# the tables of a mapping
# --------------------------------------------------------------------------------------


def _table(t: Table) -> TableSpec:
    t.unknown({"layout", "format", "delimiter", "struct", "frame", "comment", "skip_rows", "variable"})
    layout = t.get("layout", str, choices=LAYOUTS)
    fmt = t.get("format", str, None, choices=FORMATS)
    delim = t.get("delimiter", str, None)
    if delim is not None:
        delim = {"tab": "\t", "\\t": "\t", "space": " "}.get(delim, delim)
        if len(delim) != 1:
            raise t.fail("delimiter", f"expected one character (or \"tab\"), got {delim!r}")
        if fmt == "mat":
            raise t.fail("delimiter", "a .mat file has no delimiter")
    _only(t, ("long",), layout, "frame")
    _only(t, ("long", "wide"), layout, "variable")
    _exclusive(t, "struct", "variable")
    return TableSpec(layout, fmt, delim, _opt_str(t, "struct"), _opt_str(t, "frame"),
                     t.get("comment", str, ""), t.get("skip_rows", int, 0, lo=0),
                     _opt_str(t, "variable"))


def _field(t: Table, layout: str) -> FieldSpec:
    t.unknown({"columns", "pattern", "axes", "variable", "unit", "dtype"})
    exp10, unit = _unit(t, "unit", FIELD_UNITS)
    dtype = t.get("dtype", str, "float64", choices=("float64", "float32"))
    _only(t, ("long",), layout, "columns")
    _only(t, ("wide",), layout, "pattern", "axes")
    _only(t, ("arrays",), layout, "variable")
    need = {"long": "columns", "wide": "pattern", "arrays": "variable"}[layout]
    if need not in t.data:
        raise t.fail(need, f"missing (layout = {layout} needs field.{need})")
    axes = _names(t, "axes", 3) or ("x", "y", "z")
    if len(set(axes)) != 3:
        raise t.fail("axes", f"the three axis names must differ, got {list(axes)!r}")
    return FieldSpec(exp10, unit, dtype, _names(t, "columns", 3), _pattern(t, "pattern"), axes,
                     _opt_str(t, "variable"))


def _survey(t: Table, layout: str) -> SurveySpec:
    t.unknown({"table", "variable", "index", "position", "position_pattern", "orientation",
               "columns", "matrix_order", "angle_unit", "unit_tol", "reduce", "tol_m", "tol_deg"})
    if layout == "arrays":
        raise t.fail("table", "layout = arrays takes sensors.positions_variable, not a survey")
    table = _template(t, "table")
    variable = _opt_str(t, "variable")
    own = table is not None or variable is not None  # a survey table of its own
    if not own:
        _only(t, ("long",), layout, "position", "index")
        _only(t, ("wide",), layout, "position_pattern")
    elif "position_pattern" in t.data:
        raise t.fail("position_pattern", "a survey table is long (a row per sensor): use position")
    _exclusive(t, "position", "position_pattern")
    pos = _names(t, "position", 3)
    pattern = _pattern(t, "position_pattern")
    if pos is None and pattern is None:
        raise t.fail("position", "missing (the columns of the surveyed sensor positions)")
    if own and "index" not in t.data:
        raise t.fail("index", "missing (the survey table's sensor index column)")
    orient = None
    if "orientation" in t.data:
        if not own and layout == "wide":
            raise t.fail("orientation", "per-frame sensor orientations need layout = long or a "
                                        "survey table")
        orient = _orientation(t, "long", need_full=True)
    reduce = t.get("reduce", str, "mean", choices=SURVEY_REDUCE)
    tol_m, tol_deg = SURVEY_TOLERANCES[reduce]
    return SurveySpec(table, _opt_str(t, "index"), pos, pattern, orient, reduce,
                      t.get("tol_m", float, tol_m, lo=0.0), t.get("tol_deg", float, tol_deg, lo=0.0),
                      variable)


def _sensor_names(t: Table) -> tuple[str, ...] | None:
    if "names" not in t.data:
        return None
    v = t.data["names"]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x.strip() for x in v):
        raise t.fail("names", f"expected a list of sensor names (non-empty strings), got {v!r}")
    names = tuple(x.strip() for x in v)
    twice = [x for i, x in enumerate(names) if x in names[:i]]
    if twice:
        raise t.fail("names", f"{twice[0]!r} names more than one sensor")
    return names


def _survey_scatter(t: Table) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``survey_rms_m`` and ``survey_count``: a reduced survey's scatter, as calib export
    writes it beside inline positions."""
    given = [k for k in ("survey_rms_m", "survey_count") if k in t.data]
    if not given:
        return None, None
    if len(given) == 1:
        other = "survey_count" if given[0] == "survey_rms_m" else "survey_rms_m"
        raise t.fail(other, "missing (survey_rms_m and survey_count go together)")
    if "survey" in t.data:
        raise t.fail("survey_rms_m", "[sensors.survey] measures the scatter itself; keep one")
    rms, count = t.data["survey_rms_m"], t.data["survey_count"]
    if not (isinstance(rms, list) and rms and all(_is_number(x) and math.isfinite(x) and x >= 0
                                                  for x in rms)):
        raise t.fail("survey_rms_m", f"expected a list of finite distances >= 0 (m), got {rms!r}")
    if not (isinstance(count, list) and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1
                                            for x in count)):
        raise t.fail("survey_count", f"expected a list of survey counts >= 1, got {count!r}")
    if len(count) != len(rms):
        raise t.fail("survey_count", f"{len(count)} counts, but survey_rms_m has {len(rms)} values")
    return np.asarray(rms, dtype=np.float64), np.asarray(count, dtype=np.int64)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _sensors(t: Table, layout: str) -> SensorSpec:
    t.unknown({"count", "index", "index_base", "names", "unit", "positions", "grid_shape", "pitch",
               "axes", "rotations", "positions_variable", "rotations_variable", "survey",
               "survey_rms_m", "survey_count", "sensor_model", "full_scale_T", "lsb_T"})
    count = t.get("count", int, None, lo=1)
    _only(t, ("long",), layout, "index")
    if layout == "long" and "index" not in t.data and count != 1:
        raise t.fail("index", "missing (layout = long needs the column holding the sensor index)")
    _exclusive(t, "positions", "survey", "positions_variable", "pitch")
    _exclusive(t, "axes", "rotations", "rotations_variable")
    survey = _survey(t.table("survey"), layout) if "survey" in t.data else None
    if survey is not None and survey.orientation is not None:
        for k in ("axes", "rotations", "rotations_variable"):
            if k in t.data:
                raise t.fail(k, "ambiguous: sensors.survey.orientation also gives the sensor "
                                "orientations; keep one")
    needs_unit = any(k in t.data for k in ("positions", "pitch", "survey", "positions_variable"))
    exp10 = _unit(t, "unit", LENGTH_UNITS)[0] if needs_unit or "unit" in t.data else 0
    grid = None
    if "grid_shape" in t.data:
        g = t.data["grid_shape"]
        if not (isinstance(g, list) and len(g) == 2 and all(isinstance(x, int) and not
                                                            isinstance(x, bool) and x > 0 for x in g)):
            raise t.fail("grid_shape", f"expected [rows, cols] positive integers, got {g!r}")
        grid = (g[0], g[1])
    pitch = None
    if "pitch" in t.data:
        if grid is None:
            raise t.fail("pitch", "needs sensors.grid_shape (the sensors form a regular grid)")
        p = t.data["pitch"]
        p = [p, p] if isinstance(p, (int, float)) and not isinstance(p, bool) else p
        try:
            arr = np.asarray(p, dtype=float)
        except (TypeError, ValueError):
            raise t.fail("pitch", f"expected a number or [pitch_x, pitch_y], got {p!r}") from None
        if arr.shape != (2,) or not np.all(np.isfinite(arr) & (arr > 0)):
            raise t.fail("pitch", f"expected a positive number or [pitch_x, pitch_y], got {p!r}")
        sx, sy = scale_values(arr, exp10)
        pitch = (float(sx), float(sy))
    positions = None
    if "positions" in t.data:
        try:
            arr = np.asarray(t.data["positions"], dtype=float)
        except (TypeError, ValueError):
            arr = np.zeros((0,))
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 1 or not np.isfinite(arr).all():
            raise t.fail("positions", "expected a list of [x, y, z] (one per sensor, finite)")
        positions = scale_values(arr, exp10)
    rot = None
    if "axes" in t.data:
        a = t.data["axes"]
        per = a if isinstance(a, list) and a and all(isinstance(x, list) for x in a) else [a]
        mats = []
        for k, names in enumerate(per):
            R, why = axes_matrix(names if isinstance(names, list) else [names])
            if R is None:
                raise t.fail("axes", why + (f" (sensor {k + t.data.get('index_base', 0)})"
                                            if len(per) > 1 else ""))
            mats.append(R)
        rot = mats[0] if len(per) == 1 and not isinstance(a[0], list) else np.stack(mats)
    if "rotations" in t.data:
        try:
            arr = np.asarray(t.data["rotations"], dtype=float)
        except (TypeError, ValueError):
            arr = np.zeros((0,))
        if arr.ndim != 2 or arr.shape[1] != 9 or not np.isfinite(arr).all():
            raise t.fail("rotations", "expected a list of 9-number rows (row-major R, one per sensor)")
        try:
            rot = to_rotations("matrix", arr, tol=SENSOR_ROTATION_TOL)
        except OrientationError as e:
            raise t.fail("rotations", f"sensor {e.row + t.data.get('index_base', 0)}: {e.what}") from None
    return SensorSpec(count, _opt_str(t, "index"), t.get("index_base", int, 0), exp10, positions,
                      grid, pitch, rot, _opt_str(t, "positions_variable"),
                      _opt_str(t, "rotations_variable"), survey, _opt_str(t, "sensor_model"),
                      _pos_float(t, "full_scale_T"), _pos_float(t, "lsb_T"), _sensor_names(t),
                      *_survey_scatter(t))


def _pose(t: Table, layout: str) -> PoseSpec:
    t.unknown({"position", "unit", "orientation", "columns", "magnetic_axis", "angle_unit",
               "matrix_order", "unit_tol", "variable", "std", "agree_tol_m", "agree_tol_deg"})
    exp10 = _unit(t, "unit", LENGTH_UNITS)[0]
    _only(t, ("long", "wide"), layout, "position", "columns")
    _only(t, ("arrays",), layout, "variable")
    orient = _orientation(t, layout)
    if layout == "arrays":
        if "variable" not in t.data:
            raise t.fail("variable", f"missing (layout = arrays: the (C, {3 + CONVENTIONS[orient.convention]}) "
                                     "pose variable, position then orientation)")
    elif "position" not in t.data:
        raise t.fail("position", "missing (the three magnet position columns)")
    elif "columns" not in t.data:
        raise t.fail("columns", f"missing (the {CONVENTIONS[orient.convention]} "
                                f"{orient.convention} columns)")
    return PoseSpec(exp10, orient, _names(t, "position", 3), _opt_str(t, "variable"),
                    _cols(t, "std", 6, layout), _pos_float(t, "agree_tol_m", 1e-3),
                    _pos_float(t, "agree_tol_deg", 1.0))


def _extra_shape(t: Table, n_columns: int | None) -> tuple[int, ...] | None:
    if "shape" not in t.data:
        return None if n_columns is None else (() if n_columns == 1 and "column" in t.data
                                               else (n_columns,))
    v = t.data["shape"]
    if not (isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) and x > 0
                                        for x in v)):
        raise t.fail("shape", f"expected a list of positive sizes (after the configuration "
                              f"axes; [] for one value), got {v!r}")
    shape = tuple(v)
    if n_columns is not None and math.prod(shape) != n_columns:
        key = "column" if "column" in t.data else "columns"
        raise t.fail("shape", f"{list(shape)} holds {math.prod(shape)} values, but {t.where(key)} "
                              f"names {n_columns} column(s)")
    return shape


def _extra(parent: Table, name: str, layout: str) -> ExtraSpec:
    """One ``[configs.extras]`` entry: ``name = "column"`` / ``["c0", "c1", ...]`` (per
    configuration; a MATLAB variable in the arrays layout) or a table (module doc of
    :mod:`calib.data.interop.specs`)."""
    if name in CONFIG_NAMES or "/" in name or not name.strip():
        raise parent.fail(name, f"/configs/{name} is not a name the project's own datasets may "
                                f"take (the format's: {', '.join(CONFIG_NAMES)})")
    v = parent.data[name]
    if isinstance(v, str):
        v = {"variable": v} if layout == "arrays" else {"column": v}
    elif isinstance(v, list):
        if layout == "arrays":
            raise parent.fail(name, f"expected the MATLAB variable holding /configs/{name}, got {v!r}")
        v = {"columns": v}
    if not isinstance(v, dict):
        raise parent.fail(name, f"expected a column, a list of columns or a table, got {v!r}")
    t = Table(v, parent.file, parent.where(name))
    t.unknown({"per", "column", "columns", "pattern", "variable", "dtype", "shape"})
    dtype = t.get("dtype", str, None, choices=EXTRA_DTYPES)
    if layout == "arrays":
        for k in ("per", "column", "columns", "pattern"):
            if k in t.data:
                raise t.fail(k, "layout = arrays: the variable holds the whole array "
                                "(configurations first)")
        var = _opt_str(t, "variable")
        if var is None:
            raise t.fail("variable", f"missing (the MATLAB variable holding /configs/{name})")
        return ExtraSpec(name, variable=var, shape=_extra_shape(t, None), dtype=dtype)
    if "variable" in t.data:
        raise t.fail("variable", "only for layout = arrays (a table names columns)")
    per = t.get("per", str, "configuration", choices=EXTRA_PER)
    _exclusive(t, "column", "columns", "pattern")
    if "pattern" in t.data:
        if layout != "wide" or per != "sensor":
            raise t.fail("pattern", 'only for per = "sensor" in layout = wide (a column per sensor)')
        pattern = _opt_str(t, "pattern")
        if "{i}" not in pattern:
            raise t.fail("pattern", f"{pattern!r} must contain {{i}} (sensor index)")
        shape = _extra_shape(t, None) or ()
        if math.prod(shape) > 1 and "{j}" not in pattern:
            raise t.fail("pattern", f"{pattern!r} must contain {{j}} (the element of shape "
                                    f"{list(shape)}, row-major)")
        return ExtraSpec(name, per, pattern=pattern, shape=shape, dtype=dtype or "float64")
    if layout == "wide" and per == "sensor":
        raise t.fail("pattern", 'missing (per = "sensor" in layout = wide: a column per sensor, '
                                "e.g. \"overflow{i}\")")
    if "column" in t.data:
        cols = (_opt_str(t, "column") or "",)
        if not cols[0]:
            raise t.fail("column", "must not be empty")
    else:
        cols = _names(t, "columns")
        if cols is None:
            raise t.fail("columns", f"missing (the column(s) holding /configs/{name})")
    return ExtraSpec(name, per, columns=cols, shape=_extra_shape(t, len(cols)),
                     dtype=dtype or "float64")


def _configs(t: Table, layout: str) -> ConfigSpec:
    t.unknown({"by", "column", "frames", "sample", "pad_short", "tcp", "extras"})
    ex = t.table("extras", required=False)
    extras = {k: _extra(ex, k, layout) for k in ex.data}
    if layout == "arrays":
        for k in ("by", "column", "frames", "sample", "pad_short"):
            if k in t.data:
                raise t.fail(k, "layout = arrays: configurations are the first axis of field.variable")
        return ConfigSpec("frame", tcp=_cols(t, "tcp", 6, layout), extras=extras)
    by = t.get("by", str, choices=GROUPINGS)
    if by == "column" and "column" not in t.data:
        raise t.fail("column", 'missing (by = "column" needs the configuration id column)')
    if by != "column" and "column" in t.data:
        raise t.fail("column", f'only with by = "column" (this mapping: by = "{by}")')
    if by == "every" and "frames" not in t.data:
        raise t.fail("frames", 'missing (by = "every" needs the number of frames per configuration)')
    if by != "every" and "frames" in t.data:
        raise t.fail("frames", f'only with by = "every" (this mapping: by = "{by}")')
    return ConfigSpec(by, _opt_str(t, "column"), t.get("frames", int, None, lo=1),
                      _opt_str(t, "sample"), t.get("pad_short", bool, False),
                      _cols(t, "tcp", 6, layout), extras=extras)


def _flag_values(t: Table) -> tuple:
    if "values" not in t.data:
        return DEFAULT_BACKGROUND_VALUES
    v = t.data["values"]
    v = v if isinstance(v, list) else [v]
    out = []
    for x in v:
        if isinstance(x, bool):
            out.append(1.0 if x else 0.0)
        elif isinstance(x, (int, float)):
            out.append(float(x))
        elif isinstance(x, str) and x.strip():
            out.append(x.strip())
        else:
            raise t.fail("values", f"expected numbers or strings marking background rows, got {x!r}")
    return tuple(out)


def _background(t: Table, layout: str) -> BackgroundSpec:
    t.unknown({"column", "values", "table", "capture", "frames", "variable", "time_variable", "dtype",
               "unit", "rows"})
    _only(t, ("long", "wide"), layout, "column", "values", "table", "capture", "frames")
    _only(t, ("arrays",), layout, "time_variable")
    _exclusive(t, "column", "table")
    _exclusive(t, "column", "variable")
    if "values" in t.data and "column" not in t.data:
        raise t.fail("values", "only with background.column")
    if "unit" in t.data and not t.data.keys() & {"table", "variable"}:
        raise t.fail("unit", "only with background.table or background.variable (flagged rows "
                             "are in field.unit)")
    if "rows" in t.data and "variable" not in t.data:
        raise t.fail("rows", "only with background.variable (a 3 × N or N × 3 matrix)")
    capture = t.get("capture", str, "same", choices=CAPTURES)
    if capture == "every" and "frames" not in t.data:
        raise t.fail("frames", 'missing (capture = "every" needs the frames per capture)')
    if capture != "every" and "frames" in t.data:
        raise t.fail("frames", 'only with capture = "every"')
    if "time_variable" in t.data and "variable" not in t.data:
        raise t.fail("variable", "missing (background.time_variable gives the times of "
                                 "background.variable)")
    if layout != "arrays" and not t.data.keys() & {"column", "table", "variable"} and t.data:
        raise t.fail("column", "missing (background rows need a flag column, a table or a variable)")
    exp10 = _unit(t, "unit", FIELD_UNITS)[0] if "unit" in t.data else None
    return BackgroundSpec(_opt_str(t, "column"), _flag_values(t), _template(t, "table"), capture,
                          t.get("frames", int, None, lo=1), _opt_str(t, "variable"),
                          _opt_str(t, "time_variable"),
                          t.get("dtype", str, None, choices=("float64", "float32")), exp10,
                          t.get("rows", str, None, choices=BACKGROUND_ROWS))


def _readings(t: Table) -> ReadingSpec:
    t.unknown({"time", "time_unit", "period_s", "time_origin", "valid", "temperature",
               "temperature_unit"})
    _exclusive(t, "time", "period_s")
    if "time" not in t.data and "period_s" not in t.data:
        raise t.fail("time", "missing: name the time column, or give period_s (t = frame "
                             "index × period)")
    if "time_unit" in t.data and "time" not in t.data:
        raise t.fail("time_unit", "only with readings.time")
    exp10 = _unit(t, "time_unit", TIME_UNITS, "s")[0]
    tunit = t.get("temperature_unit", str, "C", choices=tuple(TEMPERATURE_UNITS))
    return ReadingSpec(_opt_str(t, "time"), exp10, _pos_float(t, "period_s"),
                       t.get("time_origin", str, "table", choices=("table", "first")),
                       _opt_str(t, "valid"), _opt_str(t, "temperature"), TEMPERATURE_UNITS[tunit])


def _magnet(t: Table) -> MagnetSpec:
    t.unknown({"shape", "unit", "outer_diameter", "inner_diameter", "length", "count", "grade",
               "remanence_T", "moment_Am2", "extras"})
    shape = t.get("shape", str, choices=MAGNET_SHAPES)
    dims = {"ring": ("outer_diameter", "length"), "cylinder": ("outer_diameter", "length"),
            "stack": ("outer_diameter", "length"), "sphere": ("outer_diameter",),
            "cuboid": ("outer_diameter", "length"), "dipole": ()}[shape]
    for k in ("outer_diameter", "inner_diameter", "length"):
        if shape == "dipole" and k in t.data:
            raise t.fail(k, "a dipole has no dimensions")
    for k in dims:
        if k not in t.data:
            raise t.fail(k, f"missing (a {shape} needs {', '.join(dims)})")
    exp10 = _unit(t, "unit", LENGTH_UNITS)[0] if dims else 0
    kw: dict[str, Any] = {}
    for k in ("outer_diameter", "inner_diameter", "length"):
        if k in t.data:
            v = t.get(k, float, lo=0.0)
            if v == 0 and k != "inner_diameter":
                raise t.fail(k, "must be positive")
            kw[k + "_m"] = float(scale_values(np.float64(v), exp10))
    if shape != "dipole":
        kw.setdefault("inner_diameter_m", 0.0)
        kw.setdefault("length_m", kw["outer_diameter_m"])
    grade = _opt_str(t, "grade")
    rem = _pos_float(t, "remanence_T")
    moment = _pos_float(t, "moment_Am2")
    extras = t.table("extras", required=False)
    for k, v in extras.data.items():
        if not isinstance(v, (str, int, float, bool)):
            raise extras.fail(k, f"expected a string or a number, got {v!r}")
    try:
        spec = MagnetSpec(shape=shape, count=t.get("count", int, 1, lo=1), grade=grade,
                          remanence_T=rem, moment_Am2=moment, extras=dict(extras.data), **kw)
    except ValueError as e:
        key = "moment_Am2" if shape == "dipole" else "inner_diameter"
        raise t.fail(key, str(e)) from None
    if moment is None:
        try:
            _ = spec.nominal_moment_Am2  # raises for a magnet whose moment cannot be known
        except ValueError:
            raise t.fail("moment_Am2", "missing: give moment_Am2, remanence_T or a known grade "
                                       "(moment = Br·V/µ0)") from None
    return spec


def _attrs(t: Table) -> dict:
    out = {}
    for k, v in t.data.items():
        if k in RESERVED_ATTRS:
            raise t.fail(k, "set by the import itself" + (" (source = \"imported\")" if k == "source" else ""))
        ok = isinstance(v, (str, int, float, bool)) or (
            isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))
        if not ok:
            raise t.fail(k, f"expected a string, a number, a boolean or a list of numbers, got {v!r}")
        if k == "created" and not isinstance(v, str):
            raise t.fail(k, "expected an ISO-8601 string")
        out[k] = v
    return out


def load_mapping(path: str | Path) -> Mapping:
    """Parse and check an import mapping; :class:`ProcedureError` (one line) when unusable."""
    root = load_toml_extending(path)
    root.unknown(_TOP)
    table = _table(root.table("table"))
    layout = table.layout
    sensors = _sensors(root.table("sensors", required=False), layout)
    frame = root.table("frame", required=False)
    frame.unknown({"build", "x_from"})
    build = frame.get("build", str, "given", choices=("given", "from_sensors"))
    x_from = None
    if "x_from" in frame.data:
        if build != "from_sensors":
            raise frame.fail("x_from", 'only with build = "from_sensors"')
        v = frame.data["x_from"]
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                            for x in v) and v[0] != v[1]):
            raise frame.fail("x_from", f"expected two different sensor indices [i, j], got {v!r}")
        x_from = (v[0], v[1])
    if build == "from_sensors" and sensors.grid_shape is None and x_from is None:
        raise frame.fail("x_from", "missing: with no sensors.grid_shape, name the two sensors "
                                   "[i, j] whose direction i → j is the array's x axis")
    cfg = root.table("configs", required=layout != "arrays")
    return Mapping(
        file=root.file, table=table, field=_field(root.table("field"), layout), sensors=sensors,
        pose=_pose(root.table("pose"), layout), configs=_configs(cfg, layout),
        background=_background(root.table("background", required=False), layout),
        readings=_readings(root.table("readings")), magnet=_magnet(root.table("magnet")),
        frame_build=build, x_from=x_from, attrs=_attrs(root.table("attrs", required=False)),
        description=root.get("description", str, ""),
    )
