"""The import mapping (``procedures/import/*.toml``): which columns of another lab's table hold
what, in which units and conventions. Parsed into a validated :class:`Mapping`; every problem
is one :class:`~calib.config.loader.ProcedureError` line naming the file and the key, e.g.
``lab.toml: pose.magnetic_axis: only for a rotation convention (orientation = "axis" gives
the magnetization axis itself)``. ``docs/import-export.md`` documents every key; the
dataclasses it is parsed into are in :mod:`calib.data.interop.specs`.

A mapping may ``extends = "base.toml"`` another (tables merged key by key), so a per-run
mapping can amend a lab's base mapping. Column keys name table columns in the ``long`` and
``wide`` layouts and MATLAB variables (whole arrays) in the ``arrays`` layout.

This module parses the mapping's tables and :func:`load_mapping` puts them together; the
small readers every table uses (column names, units, exclusive keys, orientations) are in
:mod:`calib.data.interop.mapping_keys`, the ``[sensors]`` table (with its survey) in
:mod:`calib.data.interop.mapping_sensors`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from calib.config.loader import Table, load_toml_extending
from calib.data.interop import mapping_keys as keys
from calib.data.interop.mapping_sensors import sensors as parse_sensors
from calib.data.interop.orient import CONVENTIONS
from calib.data.interop.specs import (
    BACKGROUND_ROWS,
    CAPTURES,
    DEFAULT_BACKGROUND_VALUES,
    EXTRA_DTYPES,
    EXTRA_PER,
    GROUPINGS,
    LAYOUTS,
    RESERVED_ATTRS,
    BackgroundSpec,
    ConfigSpec,
    ExtraSpec,
    FieldSpec,
    Mapping,
    Orientation,
    PoseSpec,
    ReadingSpec,
    TableSpec,
)
from calib.data.interop.tables import FORMATS
from calib.data.interop.units import FIELD_UNITS, LENGTH_UNITS, TEMPERATURE_UNITS, TIME_UNITS, scale_values
from calib.data.schema import CONFIG_NAMES
from pirnet.geometry import MAGNET_SHAPES, MagnetSpec

__all__ = ["Mapping", "Orientation", "ExtraSpec", "load_mapping"]

_TOP = {"description", "table", "attrs", "field", "sensors", "pose", "configs", "background",
        "readings", "frame", "magnet"}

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
    keys.only(t, ("long",), layout, "frame")
    keys.only(t, ("long", "wide"), layout, "variable")
    keys.exclusive(t, "struct", "variable")
    return TableSpec(layout, fmt, delim, keys.opt_str(t, "struct"), keys.opt_str(t, "frame"),
                     t.get("comment", str, ""), t.get("skip_rows", int, 0, lo=0),
                     keys.opt_str(t, "variable"))


def _field(t: Table, layout: str) -> FieldSpec:
    t.unknown({"columns", "pattern", "axes", "variable", "unit", "dtype"})
    exp10, unit = keys.unit(t, "unit", FIELD_UNITS)
    dtype = t.get("dtype", str, "float64", choices=("float64", "float32"))
    keys.only(t, ("long",), layout, "columns")
    keys.only(t, ("wide",), layout, "pattern", "axes")
    keys.only(t, ("arrays",), layout, "variable")
    need = {"long": "columns", "wide": "pattern", "arrays": "variable"}[layout]
    if need not in t.data:
        raise t.fail(need, f"missing (layout = {layout} needs field.{need})")
    axes = keys.names(t, "axes", 3) or ("x", "y", "z")
    if len(set(axes)) != 3:
        raise t.fail("axes", f"the three axis names must differ, got {list(axes)!r}")
    return FieldSpec(exp10, unit, dtype, keys.names(t, "columns", 3), keys.pattern(t, "pattern"), axes,
                     keys.opt_str(t, "variable"))


def _pose(t: Table, layout: str) -> PoseSpec:
    t.unknown({"position", "unit", "orientation", "columns", "magnetic_axis", "angle_unit",
               "matrix_order", "unit_tol", "variable", "std", "agree_tol_m", "agree_tol_deg"})
    exp10 = keys.unit(t, "unit", LENGTH_UNITS)[0]
    keys.only(t, ("long", "wide"), layout, "position", "columns")
    keys.only(t, ("arrays",), layout, "variable")
    orient = keys.orientation(t, layout)
    if layout == "arrays":
        if "variable" not in t.data:
            raise t.fail("variable", f"missing (layout = arrays: the (C, {3 + CONVENTIONS[orient.convention]}) "
                                     "pose variable, position then orientation)")
    elif "position" not in t.data:
        raise t.fail("position", "missing (the three magnet position columns)")
    elif "columns" not in t.data:
        raise t.fail("columns", f"missing (the {CONVENTIONS[orient.convention]} "
                                f"{orient.convention} columns)")
    return PoseSpec(exp10, orient, keys.names(t, "position", 3), keys.opt_str(t, "variable"),
                    keys.cols(t, "std", 6, layout), keys.pos_float(t, "agree_tol_m", 1e-3),
                    keys.pos_float(t, "agree_tol_deg", 1.0))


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
        var = keys.opt_str(t, "variable")
        if var is None:
            raise t.fail("variable", f"missing (the MATLAB variable holding /configs/{name})")
        return ExtraSpec(name, variable=var, shape=_extra_shape(t, None), dtype=dtype)
    if "variable" in t.data:
        raise t.fail("variable", "only for layout = arrays (a table names columns)")
    per = t.get("per", str, "configuration", choices=EXTRA_PER)
    keys.exclusive(t, "column", "columns", "pattern")
    if "pattern" in t.data:
        if layout != "wide" or per != "sensor":
            raise t.fail("pattern", 'only for per = "sensor" in layout = wide (a column per sensor)')
        pattern = keys.opt_str(t, "pattern")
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
        cols = (keys.opt_str(t, "column") or "",)
        if not cols[0]:
            raise t.fail("column", "must not be empty")
    else:
        cols = keys.names(t, "columns")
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
        return ConfigSpec("frame", tcp=keys.cols(t, "tcp", 6, layout), extras=extras)
    by = t.get("by", str, choices=GROUPINGS)
    if by == "column" and "column" not in t.data:
        raise t.fail("column", 'missing (by = "column" needs the configuration id column)')
    if by != "column" and "column" in t.data:
        raise t.fail("column", f'only with by = "column" (this mapping: by = "{by}")')
    if by == "every" and "frames" not in t.data:
        raise t.fail("frames", 'missing (by = "every" needs the number of frames per configuration)')
    if by != "every" and "frames" in t.data:
        raise t.fail("frames", f'only with by = "every" (this mapping: by = "{by}")')
    return ConfigSpec(by, keys.opt_str(t, "column"), t.get("frames", int, None, lo=1),
                      keys.opt_str(t, "sample"), t.get("pad_short", bool, False),
                      keys.cols(t, "tcp", 6, layout), extras=extras)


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
    keys.only(t, ("long", "wide"), layout, "column", "values", "table", "capture", "frames")
    keys.only(t, ("arrays",), layout, "time_variable")
    keys.exclusive(t, "column", "table")
    keys.exclusive(t, "column", "variable")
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
    exp10 = keys.unit(t, "unit", FIELD_UNITS)[0] if "unit" in t.data else None
    return BackgroundSpec(keys.opt_str(t, "column"), _flag_values(t), keys.template(t, "table"), capture,
                          t.get("frames", int, None, lo=1), keys.opt_str(t, "variable"),
                          keys.opt_str(t, "time_variable"),
                          t.get("dtype", str, None, choices=("float64", "float32")), exp10,
                          t.get("rows", str, None, choices=BACKGROUND_ROWS))


def _readings(t: Table) -> ReadingSpec:
    t.unknown({"time", "time_unit", "period_s", "time_origin", "valid", "temperature",
               "temperature_unit"})
    keys.exclusive(t, "time", "period_s")
    if "time" not in t.data and "period_s" not in t.data:
        raise t.fail("time", "missing: name the time column, or give period_s (t = frame "
                             "index × period)")
    if "time_unit" in t.data and "time" not in t.data:
        raise t.fail("time_unit", "only with readings.time")
    exp10 = keys.unit(t, "time_unit", TIME_UNITS, "s")[0]
    tunit = t.get("temperature_unit", str, "C", choices=tuple(TEMPERATURE_UNITS))
    return ReadingSpec(keys.opt_str(t, "time"), exp10, keys.pos_float(t, "period_s"),
                       t.get("time_origin", str, "table", choices=("table", "first")),
                       keys.opt_str(t, "valid"), keys.opt_str(t, "temperature"), TEMPERATURE_UNITS[tunit])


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
    exp10 = keys.unit(t, "unit", LENGTH_UNITS)[0] if dims else 0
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
    grade = keys.opt_str(t, "grade")
    rem = keys.pos_float(t, "remanence_T")
    moment = keys.pos_float(t, "moment_Am2")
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
    sensors = parse_sensors(root.table("sensors", required=False), layout)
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
