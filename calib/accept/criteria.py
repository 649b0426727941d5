"""Acceptance criteria files (``procedures/acceptance/*.toml``): what `calib accept` checks.

A criteria file names the method the verdict is for and a set of criteria, each a metric of
that method's row in the paradigms benchmark (``position_error.mean``, ``latency.median``, …)
with one threshold. Values are SI, the unit in the key's name (``max_m``, ``max_deg``,
``max_s``; ``max`` for a fraction); ``min_…`` asks for a lower bound. The commented default,
with the reasons for each value, is ``procedures/acceptance/default.toml``. Files are read by
:mod:`calib.config.loader`: ``extends`` is followed, unknown keys are refused and every value's
range is checked, each problem one line naming the file and the key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from calib.config.loader import PROCEDURES_DIR, ProcedureError, Table, load_toml_extending
from calib.data.files import sha256_file

DEFAULT_CRITERIA = PROCEDURES_DIR / "acceptance" / "default.toml"

#: the methods a verdict can be for: the keys of ``calib benchmark paradigms``' ``methods``,
#: and ``auto`` (the best that meets the criteria, :func:`calib.accept.run.choose_method`)
METHOD_CHOICES = ("auto", "lm", "physics", "loop", "lut", "lut_inverse", "resnet")

#: what material each method needs (the ``calib accept`` option)
METHOD_NEEDS = {"physics": "--physics", "loop": "--model", "lut": "--lut", "lut_inverse": "--lut",
                "resnet": "--resnet"}


@dataclass(frozen=True)
class Metric:
    """A number of a method's row (:func:`calib.accept.paradigms.run_paradigms`), in SI."""

    key: str  # the row's key (``pos_err_mm``)
    stat: str | None  # the statistic in it (``mean``); None: the row's value itself
    to_si: float  # the row's unit → ``unit``
    unit: str  # m, deg, s or 1 (a fraction)
    what: str  # in words, for messages and the report

    def value(self, row: dict) -> float | None:
        v = row.get(self.key)
        if self.stat is not None:
            v = None if not isinstance(v, dict) else v.get(self.stat)
        if v is None:
            return None
        v = float(v) * self.to_si
        return v if math.isfinite(v) else None


_STATS = ("mean", "median", "p95", "max", "std")
METRICS: dict[str, Metric] = {
    **{f"position_error.{s}": Metric("pos_err_mm", s, 1e-3, "m", f"position error, {s}") for s in _STATS},
    **{f"orientation_error.{s}": Metric("ori_err_deg", s, 1.0, "deg", f"orientation error, {s}")
       for s in _STATS},
    # the method's own time (CPU, best of 3 per frame: calib.accept.paradigms.LATENCY_FIGURE),
    # so that another process on the machine cannot decide the verdict; the wall-clock time
    # is reported beside it
    **{f"latency.{s}": Metric("latency_cpu_ms", s, 1e-3, "s", f"per-frame latency (CPU time), {s}")
       for s in ("median", "p95", "mean")},
    "flagged_fraction": Metric("flagged_fraction", None, 1.0, "1", "share of frames flagged"),
}

#: the threshold keys per unit, and the range a threshold must lie in
_UNIT_SUFFIX = {"m": "_m", "deg": "_deg", "s": "_s", "1": ""}
_RANGE = {"m": (0.0, 1.0), "deg": (0.0, 180.0), "s": (0.0, 60.0), "1": (0.0, 1.0)}


@dataclass(frozen=True)
class Criterion:
    """``metric`` of the accepted method ``op`` ``threshold`` (SI, in ``unit``)."""

    name: str
    metric: str
    threshold: float
    op: str  # "<=" or ">="
    unit: str  # m, deg, s or 1
    description: str = ""

    def passes(self, value: float | None) -> bool:
        """Whether ``value`` meets the criterion (a missing or non-finite value never does)."""
        if value is None or not math.isfinite(value):
            return False
        return value <= self.threshold if self.op == "<=" else value >= self.threshold

    def value(self, row: dict) -> float | None:
        """The metric of a method's row, in SI (None when the row has none)."""
        return METRICS[self.metric].value(row)


@dataclass(frozen=True)
class Criteria:
    """A criteria file: its name, the method the verdict is for, its criteria (enabled ones,
    in the file's order), the file as given and its sha256."""

    name: str
    method: str
    criteria: tuple[Criterion, ...]
    source: str
    sha256: str
    description: str = ""
    disabled: tuple[str, ...] = field(default=())  # criteria the file switched off


def load_criteria(path: str | os.PathLike = DEFAULT_CRITERIA) -> Criteria:
    """Read and check a criteria file (:class:`ProcedureError`, one line naming the file and
    the key, on any problem)."""
    t = load_toml_extending(path)
    t.unknown({"acceptance", "criteria"})
    head = t.table("acceptance")
    head.unknown({"name", "description", "method"})
    name = head.get("name", str, Path(path).stem)
    description = head.get("description", str, "")
    method = head.get("method", str, "auto", choices=METHOD_CHOICES)
    crit = t.table("criteria")
    out, off = [], []
    for key in crit.data:
        c = crit.table(key)
        item = _criterion(key, c)
        (out if item is not None else off).append(item if item is not None else key)
    if not out:
        raise t.fail("criteria", "every criterion is switched off (enabled = false): nothing to accept against"
                     if crit.data else "no criteria: add at least one [criteria.<name>] table")
    return Criteria(name, method, tuple(out), os.fspath(path), sha256_file(path), description, tuple(off))


def _criterion(key: str, c: Table) -> Criterion | None:
    metric = c.get("metric", str, choices=tuple(METRICS))
    m = METRICS[metric]
    suffix = _UNIT_SUFFIX[m.unit]
    bounds = {f"max{suffix}": "<=", f"min{suffix}": ">="}
    wrong = [k for k in c.data if (k.startswith("max") or k.startswith("min")) and k not in bounds]
    if wrong:
        unit = "a fraction (0..1)" if m.unit == "1" else m.unit
        raise c.fail(wrong[0], f"{metric} is {unit}: give its threshold as {' or '.join(bounds)}")
    c.unknown({"metric", "description", "enabled", *bounds})
    given = [k for k in bounds if k in c.data]
    if len(given) != 1:
        raise c.fail(next(iter(bounds)), f"give exactly one threshold: {' or '.join(bounds)}")
    lo, hi = _RANGE[m.unit]
    threshold = c.get(given[0], float, lo=lo, hi=hi)
    description = c.get("description", str, m.what)
    if not c.get("enabled", bool, True):
        return None
    return Criterion(key, metric, threshold, bounds[given[0]], m.unit, description)


#: the methods from the simplest to the most elaborate: a tie between two that meet the
#: criteria goes to the simpler (:func:`calib.accept.run.choose_method`)
SIMPLEST_FIRST = ("lm", "physics", "loop", "lut", "lut_inverse", "resnet")


def resolve_method(criteria: Criteria, method: str | None, *, model=None, lut=None, physics=None,
                   resnet=None) -> str:
    """The method the verdict is for: ``method`` (the command's option) when given, else the
    criteria file's; ``auto`` stays ``auto`` (the best method on the held-out data among those
    that meet the criteria, chosen once they have run). Refused (ValueError, one line) when
    its material was not given."""
    given = {"lm": True, "physics": physics is not None, "loop": model is not None,
             "lut": lut is not None, "lut_inverse": lut is not None, "resnet": resnet is not None}
    said = f"--method {method}" if method is not None else f"{criteria.source}: acceptance.method = {criteria.method!r}"
    m = method if method is not None else criteria.method
    if m not in METHOD_CHOICES:
        raise ValueError(f"--method {m}: unknown; choose one of {', '.join(METHOD_CHOICES)}")
    if m == "auto":
        return m
    if not given[m]:
        raise ValueError(f"{said} needs {METHOD_NEEDS[m]}")
    return m


def display(value: float | None, unit: str) -> str:
    """A criterion's SI value in the units a reviewer reads (mm, °, ms, %)."""
    if value is None or not math.isfinite(value):
        return "—"
    if unit == "m":
        return f"{value * 1e3:.3g} mm"
    if unit == "deg":
        return f"{value:.3g}°"
    if unit == "s":
        return f"{value * 1e3:.3g} ms"
    return f"{value * 100:.3g} %"


__all__ = ["DEFAULT_CRITERIA", "METHOD_CHOICES", "METRICS", "Criteria", "Criterion", "Metric",
           "ProcedureError", "SIMPLEST_FIRST", "display", "load_criteria", "resolve_method"]
