"""Small readers of an import mapping's keys, on top of :class:`calib.config.loader.Table`.

Column names (a list, or one MATLAB variable in the ``arrays`` layout), optional strings,
units, positive numbers, ``{stem}`` templates, ``{i}``/``{axis}`` column patterns, keys only
for some layouts, keys that exclude each other, and an orientation convention
(:class:`~calib.data.interop.specs.Orientation`): what :mod:`calib.data.interop.mapping` and
:mod:`calib.data.interop.mapping_sensors` parse each table with. Every problem is one
:class:`~calib.config.loader.ProcedureError` line naming the file and the key.
"""

from __future__ import annotations

from typing import Any

from calib.config.loader import Table
from calib.data.interop.orient import CONVENTIONS, ROTATIONS, signed_axis
from calib.data.interop.specs import Orientation
from calib.data.interop.units import ANGLE_UNITS


def names(t: Table, key: str, n: int | None = None) -> tuple[str, ...] | None:
    """A list of column names (``n`` of them when given), or None when the key is absent."""
    if key not in t.data:
        return None
    v = t.data[key]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x.strip() for x in v):
        raise t.fail(key, f"expected a list of column names, got {v!r}")
    if n is not None and len(v) != n:
        raise t.fail(key, f"expected {n} column names, got {len(v)}: {v!r}")
    return tuple(x.strip() for x in v)


def cols(t: Table, key: str, n: int, layout: str) -> tuple[str, ...] | str | None:
    """n column names (long, wide) or one variable name (arrays)."""
    if key not in t.data:
        return None
    if layout == "arrays":
        v = t.get(key, str)
        if not v.strip():
            raise t.fail(key, "expected a MATLAB variable name")
        return v.strip()
    return names(t, key, n)


def opt_str(t: Table, key: str) -> str | None:
    """An optional non-empty string, stripped."""
    v = t.get(key, str, None)
    if v is not None and not v.strip():
        raise t.fail(key, "must not be empty")
    return None if v is None else v.strip()


def unit(t: Table, key: str, units: dict, default: Any = ...) -> tuple[int, str]:
    """A unit of ``units``: its power of ten and its name (``default`` when the key is absent)."""
    if key not in t.data and default is not ...:
        return units[default], default
    u = t.get(key, str)
    if u not in units:
        raise t.fail(key, f"unknown unit {u!r} (one of {', '.join(units)})")
    return units[u], u


def pos_float(t: Table, key: str, default: Any = None) -> float | None:
    """An optional positive number (``default`` when the key is absent)."""
    v = t.get(key, float, default)
    if v is not None and not v > 0:
        raise t.fail(key, f"must be positive, got {v!r}")
    return v


def template(t: Table, key: str) -> str | None:
    """An optional file name template, whose only placeholder is ``{stem}``."""
    v = opt_str(t, key)
    if v is not None:
        try:
            v.format(stem="run")
        except (KeyError, IndexError, ValueError):
            raise t.fail(key, f"{v!r}: the only placeholder is {{stem}} (the table's file "
                              "name without extension)") from None
    return v


def only(t: Table, layouts: tuple[str, ...], layout: str, *keys: str) -> None:
    """Refuse any of ``keys`` given in a mapping whose layout is not one of ``layouts``."""
    for k in keys:
        if k in t.data and layout not in layouts:
            raise t.fail(k, f"only for layout = {' or '.join(layouts)} (this mapping: {layout})")


def exclusive(t: Table, *keys: str) -> None:
    """Refuse more than one of ``keys`` (they say the same thing)."""
    given = [k for k in keys if k in t.data]
    if len(given) > 1:
        raise t.fail(given[1], f"ambiguous: {t.where(given[0])} and {t.where(given[1])} "
                               "both say it; keep one")


def pattern(t: Table, key: str) -> str | None:
    """An optional column pattern with ``{i}`` (sensor index) and ``{axis}``."""
    v = opt_str(t, key)
    if v is not None and ("{i}" not in v or "{axis}" not in v):
        raise t.fail(key, f"{v!r} must contain {{i}} (sensor index) and {{axis}}")
    return v


def orientation(t: Table, layout: str, *, need_full: bool = False) -> Orientation:
    """An orientation convention, its columns and options; ``need_full``: a full rotation (a sensor's), with no magnetic axis."""
    conv = t.get("orientation", str, choices=tuple(CONVENTIONS))
    if need_full and conv not in ROTATIONS:
        raise t.fail("orientation", f"{conv!r} gives no full rotation (one of {', '.join(ROTATIONS)})")
    cols = names(t, "columns", CONVENTIONS[conv]) if layout != "arrays" else None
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
    tol = pos_float(t, "unit_tol", 1e-3)
    return Orientation(t.prefix, conv, cols, axis, t.get("angle_unit", str, "rad", choices=ANGLE_UNITS),
                       t.get("matrix_order", str, "row", choices=("row", "column")), tol)

