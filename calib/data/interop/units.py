"""Units an imported table may use, and exact conversion to SI.

Every unit accepted here is a power of ten of its SI unit (mT, µT, nT, G, mm, ms, ...), so a
conversion only moves the decimal point: a value is scaled on its decimal text (a table
cell as written, or the shortest representation that reads back as the same double), and
the SI value is the double nearest the scaled decimal. ``12.3`` mm becomes exactly
``float("0.0123")`` m; a value in SI units is passed through untouched.
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation

import numpy as np

FIELD_UNITS = {"T": 0, "mT": -3, "uT": -6, "µT": -6, "μT": -6, "nT": -9, "G": -4, "mG": -7}
LENGTH_UNITS = {"m": 0, "cm": -2, "mm": -3, "um": -6, "µm": -6, "μm": -6}
TIME_UNITS = {"s": 0, "ms": -3, "us": -6, "µs": -6, "μs": -6, "ns": -9}
TEMPERATURE_UNITS = {"C": None, "K": Decimal("-273.15")}
ANGLE_UNITS = ("rad", "deg")


def _shift(d: Decimal, exp10: int, offset: Decimal | None) -> float:
    if exp10:
        d = d.scaleb(exp10)
    if offset is not None and d.is_finite():
        d = d + offset
    return float(d)


def scale_text(cells: list[str], exp10: int = 0, offset: Decimal | None = None) -> np.ndarray:
    """Table cells (text) to float64 × 10**exp10 (+ offset); an empty cell is NaN.

    Raises ``ValueError(i, text)`` for the first cell that is not a number.
    """
    if exp10 == 0 and offset is None:
        try:
            return np.asarray(cells, dtype=np.float64)
        except ValueError:
            try:  # empty cells (a background row's pose) are NaN
                return np.asarray([c if c.strip() else "nan" for c in cells], dtype=np.float64)
            except ValueError:
                pass  # find the culprit below
    out = np.empty(len(cells), dtype=np.float64)
    for i, c in enumerate(cells):
        s = c.strip()
        if not s:
            out[i] = np.nan
            continue
        try:
            out[i] = _shift(Decimal(s), exp10, offset) if (exp10 or offset is not None) else float(s)
        except (InvalidOperation, ValueError):
            raise ValueError(i, c) from None
    return out


def scale_values(values: np.ndarray, exp10: int = 0, offset: Decimal | None = None) -> np.ndarray:
    """Binary numbers (a MATLAB array) to float64 × 10**exp10 (+ offset), on their shortest
    decimal representation (``repr``), the way a table cell would have been scaled."""
    v = np.asarray(values, dtype=np.float64)
    if exp10 == 0 and offset is None:
        return v
    flat = v.reshape(-1)
    out = np.fromiter((_shift(Decimal(repr(float(x))), exp10, offset) for x in flat),
                      dtype=np.float64, count=flat.size)
    return out.reshape(v.shape)
