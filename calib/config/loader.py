"""Declarative procedure files (TOML): loading, ``extends`` chains and the validation they share.

Every problem is reported as one line that names the file, the key and what is wrong:
``procedures/plans/x.toml: plan.grid.z_m: expected [lo, hi, n] with lo <= hi, got [0.14, 0.06, 4]``.
Values in these files are SI (m, s); angles are degrees with ``_deg`` in the key name.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import CalibError

PROCEDURES_DIR = Path(__file__).resolve().parents[2] / "procedures"


class ProcedureError(CalibError):
    """A procedure file that cannot be used; the message is one line."""


def numbers_text(values) -> str:
    """Numbers as a reader typed them, ``[0.08, 0.14, 3]`` (not ``np.float64(0.08)``)."""
    return "[" + ", ".join(f"{float(v):g}" for v in values) + "]"


class Table:
    """A TOML table that remembers where it came from, for error messages."""

    def __init__(self, data: dict, file: str, prefix: str) -> None:
        self.data, self.file, self.prefix = data, file, prefix

    def where(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def fail(self, key: str, what: str) -> ProcedureError:
        return ProcedureError(f"{self.file}: {self.where(key)}: {what}")

    def table(self, key: str, required: bool = True) -> Table:
        v = self.data.get(key)
        if v is None:
            if required:
                raise self.fail(key, "missing table")
            v = {}
        if not isinstance(v, dict):
            raise self.fail(key, f"expected a table, got {type(v).__name__}")
        return Table(v, self.file, self.where(key))

    def get(self, key: str, kind, default: Any = ..., *, lo=None, hi=None, choices=None) -> Any:
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        v = self.data[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if kind is float and not isinstance(v, float) or kind is int and (
            not isinstance(v, int) or isinstance(v, bool)
        ) or kind is str and not isinstance(v, str) or kind is bool and not isinstance(v, bool):
            raise self.fail(key, f"expected {kind.__name__}, got {v!r}")
        if kind is float and not math.isfinite(v):
            raise self.fail(key, f"must be finite, got {v!r}")
        if lo is not None and v < lo or hi is not None and v > hi:
            bound = (f"in [{lo}, {hi}]" if lo is not None and hi is not None
                     else f"at least {lo}" if lo is not None else f"at most {hi}")
            raise self.fail(key, f"must be {bound}, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(key, f"must be one of {', '.join(map(str, choices))}; got {v!r}")
        return v

    def vector(self, key: str, n: int, default: Any = ...) -> np.ndarray:
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "missing")
            return np.asarray(default, dtype=float)
        v = self.data[key]
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(key, f"expected {n} numbers, got {v!r}") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise self.fail(key, f"expected {n} finite numbers, got {v!r}")
        return arr

    def unknown(self, allowed: set[str]) -> None:
        extra = sorted(set(self.data) - allowed)
        if extra:
            raise self.fail(extra[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")


def load_toml(path: str | Path) -> Table:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ProcedureError(f"{path}: no such file") from None
    except (IsADirectoryError, UnicodeDecodeError):
        from calib.data.files import not_what_expected

        raise ProcedureError(not_what_expected(path, "a TOML file")) from None
    except tomllib.TOMLDecodeError as e:
        raise ProcedureError(f"{path}: not valid TOML: {e}") from None
    return Table(data, str(path), "")


def merge_tables(base: dict, over: dict) -> dict:
    """``over`` merged into ``base`` key by key (sub-tables merged, other values replaced):
    how an ``extends`` chain combines."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_tables(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_toml_extending(path: str | Path, _seen: tuple[Path, ...] = ()) -> Table:
    """A TOML file whose top-level ``extends = "other.toml"`` (relative to the file) names a
    file it amends: tables are merged key by key, the extending file's values (arrays
    whole) win. Chains are followed; a cycle is refused."""
    path = Path(path)
    here = path.resolve()
    if here in _seen:
        raise ProcedureError(f"{path}: extends itself (through {' → '.join(p.name for p in _seen)})")
    t = load_toml(path)
    parent = t.data.pop("extends", None)
    if parent is None:
        return t
    if not isinstance(parent, str):
        raise t.fail("extends", f"expected the path of a TOML file, got {type(parent).__name__}")
    base = load_toml_extending(path.parent / parent, (*_seen, here))
    return Table(merge_tables(base.data, t.data), str(path), "")
