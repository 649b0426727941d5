"""The open file under check, and what every check of :mod:`calib.data.validate` uses.

:class:`CheckedFile` holds the open ``pirnet-calib/1`` file and what was found so far
(:class:`Findings`), with the helpers the checks look and report through: a group or a
dataset of :data:`calib.data.schema.LAYOUT` checked for its type and number of dimensions, an
``n_complete`` attribute, unit axes of poses, datasets that go together. It also holds the
conversions every check shares (an HDF5 attribute to plain Python, a checked dataset's
values as the reader returns them) and the words for an object HDF5 cannot read.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from calib.data.schema import (
    AXIS_TOL,
    N_COMPLETE,
    Entry,
    axis_errors,
    entry,
    shape_text,
)
from calib.messages import one_line

MISSING = object()


def attr_value(value: Any) -> Any:
    """HDF5 attribute value -> plain Python (str, int, float, bool) or ndarray."""
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO" and value.ndim == 0:
            return attr_value(value[()])
        if value.dtype.kind == "O":
            return [attr_value(v) for v in value.tolist()]
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


# h5py's text for an error of the HDF5 library: "Unable to synchronously open object (bad
# object header version number)", "Link iteration failed (bad local heap signature)"; the
# part in parentheses is HDF5's reason.
_HDF5_ERROR = re.compile(r"^(?:\[Errno \d+\] )?[A-Za-z][^()]* \((.+)\)$", re.S)


def hdf5_reason(e: BaseException) -> str | None:
    """HDF5's own reason in an error h5py raised (``"bad object header version number"``),
    or None when ``e`` is not an error of the HDF5 library."""
    if not isinstance(e, (OSError, KeyError, RuntimeError)):
        return None
    text = e.args[0] if e.args and isinstance(e.args[0], str) else str(e)
    m = _HDF5_ERROR.match(text.strip())
    return one_line(m.group(1)) if m else None


def read_problem(e: BaseException) -> str:
    """What to say about an object of an open file that cannot be read: damage HDF5 found in
    the file (with HDF5's reason), else the error itself."""
    reason = hdf5_reason(e)
    if reason is None:
        return f"cannot read ({type(e).__name__}: {one_line(e)})"
    return f"damaged HDF5 object (HDF5: {reason}); copy the file again from the original"


def is_real(v: Any) -> bool:
    """A finite real number (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def is_int(v: Any) -> bool:
    """An integer (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass
class Findings:
    """What checking a file found: ``problems`` (empty: valid), ``notes`` on ignored rows of an
    interrupted run, and the ``parts`` loaded (complete only when there are no problems)."""

    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    parts: dict[str, Any] = field(default_factory=dict)


class CheckedFile:
    """The open file under check, with the helpers every check uses to look and to report."""

    def __init__(self, name: str, f: h5py.File) -> None:
        self.name = name
        self.f = f
        self.found = Findings()
        self.where = "/"  # where a low-level read error would be
        self.N: int | None = None  # sensors, from /array/positions

    @property
    def parts(self) -> dict[str, Any]:
        return self.found.parts

    def bad(self, where: str, what: str) -> None:
        self.found.problems.append(one_line(f"{self.name}: {where}: {what}"))

    def note(self, where: str, what: str) -> None:
        self.found.notes.append(one_line(f"{self.name}: {where}: {what}"))

    @staticmethod
    def attr(obj: Any, key: str) -> Any:
        return attr_value(obj.attrs[key]) if key in obj.attrs else MISSING

    def group(self, path: str) -> h5py.Group | None:
        e = entry(path)
        self.where = path
        if e.group not in self.f:
            if e.required:
                self.bad(path, "missing (required group)")
            return None
        obj = self.f[e.group]
        if not isinstance(obj, h5py.Group):
            self.bad(path, "is a dataset, expected a group")
            return None
        list(obj)  # its links: when HDF5 cannot read them, the damage is the group's
        return obj

    def dataset(self, grp: h5py.Group, e: Entry, desc: str | None = None) -> h5py.Dataset | None:
        """The dataset of table entry ``e`` when it is there with the right type and number of
        dimensions (``desc``, the expected shape for the message: the table's, N filled in)."""
        self.where = e.path
        if e.name not in grp:
            if e.required:
                self.bad(e.path, "missing (required dataset)")
            return None
        try:
            obj = grp[e.name]
        except Exception as err:  # a damaged object: the group's other datasets are checked
            self.bad(e.path, read_problem(err))
            return None
        if not isinstance(obj, h5py.Dataset):
            self.bad(e.path, "is a group, expected a dataset")
            return None
        if obj.dtype.kind not in e.kinds:
            want = {"f": "floating-point", "fiu": "numeric", "biu": "bool", "OSU": "text",
                    "iu": "integer"}[e.kinds]
            self.bad(e.path, f"dtype {obj.dtype} is not {want}")
            return None
        if obj.ndim != len(e.shape):
            desc = shape_text(e.shape, N=self.N) if desc is None else desc
            self.bad(e.path, f"has shape {obj.shape}, expected {len(e.shape)} dimensions {desc}")
            return None
        return obj

    def n_complete(self, obj: Any, where: str, length: int | None, what: str) -> int | None:
        """The object's ``n_complete`` attribute checked against the dataset length (when
        known), or None when it is absent or broken (reported)."""
        v = self.attr(obj, N_COMPLETE)
        if v is MISSING:
            return None
        if not is_int(v) or v < 0:
            self.bad(f"{where}@{N_COMPLETE}", f"must be a non-negative integer, got {v!r}")
            return None
        if length is not None and v > length:
            self.bad(f"{where}@{N_COMPLETE}", f"is {v} but {what} has only {length} rows")
            return None
        return v

    def axes_ok(self, pose: np.ndarray, where: str) -> bool:
        badi = axis_errors(pose)
        if badi.size:
            i = int(badi[0])
            self.bad(where, f"axis of row {i} has norm {np.linalg.norm(pose[i, 3:6]):.9g}, "
                            f"not 1 within {AXIS_TOL:g} ({badi.size} such rows)")
            return False
        return True

    def pair(self, g: h5py.Group, a: Entry, b: Entry) -> tuple[bool, bool]:
        """Whether the datasets ``a`` and ``b`` of ``g``, which go together (both or neither),
        are there; one without the other is reported at the missing one."""
        has = (a.name in g, b.name in g)
        if has[0] != has[1]:
            self.bad((b if has[0] else a).path, f"missing: {a.path} and {b.path} go together")
        return has


def read_as(e: Entry, values: Any) -> np.ndarray:
    """Values of a dataset (already checked against ``e``) as the reader returns them."""
    if e.type == "float":
        return np.asarray(values)
    return np.asarray(values, dtype={"bool": bool, "int64": np.int64}.get(e.type, np.float64))

