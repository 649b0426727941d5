"""The ``[sensors]`` table of an import mapping (with ``[sensors.survey]``) parsed into a
:class:`~calib.data.interop.specs.SensorSpec`: the sensor count and index column, their
names, positions (inline, a grid with its pitch, a survey or a MATLAB variable), their axes
or rotations, the survey's reduction rule and tolerances, a reduced survey's scatter, and the
sensor model's scales. Every problem is one :class:`~calib.config.loader.ProcedureError` line
naming the file and the key (module doc of :mod:`calib.data.interop.mapping`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.config.loader import Table
from calib.data.interop import mapping_keys as keys
from calib.data.interop.orient import OrientationError, axes_matrix
from calib.data.interop.orient import rotations as to_rotations
from calib.data.interop.specs import (
    SENSOR_ROTATION_TOL,
    SURVEY_REDUCE,
    SURVEY_TOLERANCES,
    SensorSpec,
    SurveySpec,
)
from calib.data.interop.units import LENGTH_UNITS, scale_values


def _survey(t: Table, layout: str) -> SurveySpec:
    t.unknown({"table", "variable", "index", "position", "position_pattern", "orientation",
               "columns", "matrix_order", "angle_unit", "unit_tol", "reduce", "tol_m", "tol_deg"})
    if layout == "arrays":
        raise t.fail("table", "layout = arrays takes sensors.positions_variable, not a survey")
    table = keys.template(t, "table")
    variable = keys.opt_str(t, "variable")
    own = table is not None or variable is not None  # a survey table of its own
    if not own:
        keys.only(t, ("long",), layout, "position", "index")
        keys.only(t, ("wide",), layout, "position_pattern")
    elif "position_pattern" in t.data:
        raise t.fail("position_pattern", "a survey table is long (a row per sensor): use position")
    keys.exclusive(t, "position", "position_pattern")
    pos = keys.names(t, "position", 3)
    pattern = keys.pattern(t, "position_pattern")
    if pos is None and pattern is None:
        raise t.fail("position", "missing (the columns of the surveyed sensor positions)")
    if own and "index" not in t.data:
        raise t.fail("index", "missing (the survey table's sensor index column)")
    orient = None
    if "orientation" in t.data:
        if not own and layout == "wide":
            raise t.fail("orientation", "per-frame sensor orientations need layout = long or a "
                                        "survey table")
        orient = keys.orientation(t, "long", need_full=True)
    reduce = t.get("reduce", str, "mean", choices=SURVEY_REDUCE)
    tol_m, tol_deg = SURVEY_TOLERANCES[reduce]
    return SurveySpec(table, keys.opt_str(t, "index"), pos, pattern, orient, reduce,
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


def sensors(t: Table, layout: str) -> SensorSpec:
    """The mapping's ``[sensors]`` table (module doc)."""
    t.unknown({"count", "index", "index_base", "names", "unit", "positions", "grid_shape", "pitch",
               "axes", "rotations", "positions_variable", "rotations_variable", "survey",
               "survey_rms_m", "survey_count", "sensor_model", "full_scale_T", "lsb_T"})
    count = t.get("count", int, None, lo=1)
    keys.only(t, ("long",), layout, "index")
    if layout == "long" and "index" not in t.data and count != 1:
        raise t.fail("index", "missing (layout = long needs the column holding the sensor index)")
    keys.exclusive(t, "positions", "survey", "positions_variable", "pitch")
    keys.exclusive(t, "axes", "rotations", "rotations_variable")
    survey = _survey(t.table("survey"), layout) if "survey" in t.data else None
    if survey is not None and survey.orientation is not None:
        for k in ("axes", "rotations", "rotations_variable"):
            if k in t.data:
                raise t.fail(k, "ambiguous: sensors.survey.orientation also gives the sensor "
                                "orientations; keep one")
    needs_unit = any(k in t.data for k in ("positions", "pitch", "survey", "positions_variable"))
    exp10 = keys.unit(t, "unit", LENGTH_UNITS)[0] if needs_unit or "unit" in t.data else 0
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
    return SensorSpec(count, keys.opt_str(t, "index"), t.get("index_base", int, 0), exp10, positions,
                      grid, pitch, rot, keys.opt_str(t, "positions_variable"),
                      keys.opt_str(t, "rotations_variable"), survey, keys.opt_str(t, "sensor_model"),
                      keys.pos_float(t, "full_scale_T"), keys.pos_float(t, "lsb_T"), _sensor_names(t),
                      *_survey_scatter(t))

