"""The grid of a table: grid files (``procedures/lut/*.toml``, ``--grid auto[:STEP_MM[,STEP_DEG]]``
over a model's workspace) and the one error of ``calib lut`` (:class:`LUTError`)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from calib.config.loader import PROCEDURES_DIR, ProcedureError, load_toml_extending, numbers_text
from calib.errors import CalibError
from pirnet.lut import Axis, LUTGrid

PAPER_GRID = PROCEDURES_DIR / "lut" / "paper.toml"
COARSE_GRID = PROCEDURES_DIR / "lut" / "coarse.toml"
#: ``--grid auto[:STEP_MM[,STEP_DEG]]``: a grid over the model's workspace (docs/lut.md)
AUTO_GRID, AUTO_STEP_MM, AUTO_STEP_DEG = "auto", 10.0, 10.0

class LUTError(CalibError):
    """A table that cannot be built or resumed as asked; one line."""


# --------------------------------------------------------------------------------------
# grid files

_GRID_KEYS = {"name", "description", "x_m", "y_m", "z_m", "polar_deg", "azimuth_deg"}


def is_auto_grid(grid) -> bool:
    """``grid`` names the automatic grid (``auto`` or ``auto:STEP_MM[,STEP_DEG]``), not a file."""
    return isinstance(grid, (str, os.PathLike)) and os.fspath(grid).split(":")[0] == AUTO_GRID \
        and not os.path.exists(os.fspath(grid))


def parse_auto_grid(spec: str | os.PathLike) -> tuple[float, float]:
    """``auto[:STEP_MM[,STEP_DEG]]`` → (position step m, angle step rad); ProcedureError (one
    line naming --grid) for anything else."""
    text = os.fspath(spec)
    head, _, rest = text.partition(":")
    parts = [p for p in rest.split(",")] if rest else []
    try:
        mm = float(parts[0]) if parts else AUTO_STEP_MM
        deg = float(parts[1]) if len(parts) > 1 else AUTO_STEP_DEG
        if head != AUTO_GRID or len(parts) > 2 or not (0.5 <= mm <= 100.0 and 1.0 <= deg <= 90.0):
            raise ValueError
    except ValueError:
        raise ProcedureError(f"--grid {text}: expected a grid file or auto[:STEP_MM[,STEP_DEG]] with a step of "
                             "0.5–100 mm and 1–90°") from None
    return mm * 1e-3, math.radians(deg)


def grid_for_workspace(ws, step_m: float, step_rad: float, name: str = "auto") -> LUTGrid:
    """The model's workspace (:class:`pirnet.workspace.Workspace`) at positions no further
    apart than ``step_m`` (both ends included) and axes at ``step_rad`` in polar angle (both
    poles) and azimuth (periodic)."""
    def span(lo, hi):
        return Axis.count(lo, hi, max(2, int(math.ceil((hi - lo) / step_m - 1e-9)) + 1))

    n_pol = max(2, int(round(math.pi / step_rad)) + 1)
    n_az = max(2, int(round(2 * math.pi / step_rad)))
    return LUTGrid(span(*ws.x_m), span(*ws.y_m), span(*ws.z_m), Axis.count(0.0, math.pi, n_pol),
                   Axis.count(0.0, 2 * math.pi * (n_az - 1) / n_az, n_az, periodic_turn=True), name=name)


def load_grid(path: str | os.PathLike) -> LUTGrid:
    """A grid file (``[lut]`` table, the collection plans' convention: ``x_m = [lo, hi, n]``
    in metres, ``polar_deg`` / ``azimuth_deg = [lo, hi, n]`` in degrees; see
    procedures/lut/paper.toml) → :class:`LUTGrid` in m and rad; ProcedureError (one line)
    for anything wrong."""
    t = load_toml_extending(path).table("lut")
    t.unknown(_GRID_KEYS)

    def axis(key: str) -> Axis:
        v = t.vector(key, 3)
        lo, hi, n = v
        got = numbers_text(v)
        if n != int(n) or n < 2 or not lo < hi:
            raise t.fail(key, f"expected [lo, hi, n] with lo < hi and whole n >= 2, got {got}")
        if key == "z_m" and not lo > 0.0:
            raise t.fail(key, f"heights must be above the array (z > 0), got {got}")
        if key == "polar_deg" and not (0.0 <= lo and hi <= 180.0):
            raise t.fail(key, f"expected [lo, hi, n] within [0, 180], got {got}")
        if key == "azimuth_deg" and not (0.0 <= lo and hi < 360.0):
            raise t.fail(key, f"expected [lo, hi, n] within [0, 360), got {got}")
        scale = math.pi / 180.0 if key.endswith("_deg") else 1.0
        try:
            return Axis.count(lo * scale, hi * scale, int(n), periodic_turn=key == "azimuth_deg")
        except ValueError as e:
            raise t.fail(key, str(e)) from None

    try:
        return LUTGrid(axis("x_m"), axis("y_m"), axis("z_m"), axis("polar_deg"), axis("azimuth_deg"),
                       name=t.get("name", str, Path(path).stem))
    except ValueError as e:
        raise ProcedureError(f"{path}: {e}") from None


# --------------------------------------------------------------------------------------
# the model, in a form that travels (to a Ray worker)
