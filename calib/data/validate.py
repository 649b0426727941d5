"""Checking an open ``pirnet-calib/1`` file against the format, listing every problem.

:func:`inspect_file` runs one check per part of the format (root attributes, array, magnet,
configurations, background, stream) and returns every problem found, one line each
(``<file>: <HDF5 path>: <what is wrong>``; an attribute is ``<object>@<name>``), the notes
about an interrupted run whose incomplete rows were ignored, and the parts it could load.
The datasets' shapes and types come from :data:`calib.data.schema.LAYOUT`.

Every independent problem is listed: a bad ``schema`` attribute is reported and the file is
checked as ``pirnet-calib/1`` all the same, a missing or broken dataset does not stop the
checks that do not need it, and a part HDF5 cannot read (a damaged file) is reported where
it is and the other parts are checked. A problem that is only a consequence of another (the
shape of a dataset against one that is missing) is not listed again.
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
    CONFIG,
    CONFIG_NAMES,
    KNOWN_MAJORS,
    MAGNET_ATTRS,
    MAGNET_DIMS,
    N_COMPLETE,
    ROOT_IDS,
    ROTATION_TOL,
    SCHEMA,
    SCHEMA_RE,
    SOURCES,
    Entry,
    axis_errors,
    entry,
    shape_text,
    unmarked_nonfinite,
)
from calib.messages import one_line
from pirnet.geometry import MAGNET_SHAPES, MagnetSpec, SensorArray

_MISSING = object()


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


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass
class Findings:
    """What checking a file found: ``problems`` (empty: valid), ``notes`` on ignored rows of an
    interrupted run, and the ``parts`` loaded (complete only when there are no problems)."""

    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    parts: dict[str, Any] = field(default_factory=dict)


class _File:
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
        return attr_value(obj.attrs[key]) if key in obj.attrs else _MISSING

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
        if v is _MISSING:
            return None
        if not _is_int(v) or v < 0:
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


def read_as(e: Entry, values: Any) -> np.ndarray:
    """Values of a dataset (already checked against ``e``) as the reader returns them."""
    if e.type == "float":
        return np.asarray(values)
    return np.asarray(values, dtype={"bool": bool, "int64": np.int64}.get(e.type, np.float64))


# --------------------------------------------------------------------------------------
# root and array
# --------------------------------------------------------------------------------------


def check_root(c: _File) -> None:
    """The root attributes. A schema this reader does not know is reported and the file is
    checked as pirnet-calib/1 all the same, so that its other problems are listed too."""
    f = c.f
    schema = c.attr(f, "schema")
    if schema is _MISSING:
        c.bad("/@schema", f"missing attribute 'schema' (expected {SCHEMA!r})")
    elif not isinstance(schema, str) or not SCHEMA_RE.match(schema):
        c.bad("/@schema", f"{schema!r} is not a pirnet-calib schema (expected {SCHEMA!r})")
    else:
        major = int(SCHEMA_RE.match(schema).group(1))
        if major not in KNOWN_MAJORS:
            c.bad("/@schema", f"unsupported major version {major} in {schema!r} "
                              f"(this reader knows {SCHEMA!r})")
    created = c.attr(f, "created")
    if created is _MISSING:
        c.bad("/@created", "missing attribute 'created' (ISO-8601 UTC)")
    elif not isinstance(created, str) or not created:
        c.bad("/@created", f"must be an ISO-8601 string, got {created!r}")
    source = c.attr(f, "source")
    if source is _MISSING:
        c.bad("/@source", f"missing attribute 'source' (one of {', '.join(SOURCES)})")
    elif source not in SOURCES:
        c.bad("/@source", f"{source!r} is not one of {', '.join(SOURCES)}")
    for key in ROOT_IDS:
        v = c.attr(f, key)
        if v is not _MISSING and not isinstance(v, str):
            c.bad(f"/@{key}", f"must be a string, got {v!r}")
    c.parts["attrs"] = {k: attr_value(f.attrs[k]) for k in f.attrs if k != N_COMPLETE}


def _positions(c: _File, g: h5py.Group) -> tuple[np.ndarray | None, int | None]:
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


def _rotations(c: _File, g: h5py.Group, N: int | None) -> tuple[bool, np.ndarray | None]:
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


def _labels(c: _File, g: h5py.Group, N: int | None) -> tuple[bool, tuple[str, ...] | None]:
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


def _survey(c: _File, g: h5py.Group, N: int | None) -> tuple[bool, tuple[np.ndarray, np.ndarray] | None]:
    """/array/survey_rms_m and /array/survey_count (None when both are absent): both or
    neither, N values each."""
    er, ec = entry("/array/survey_rms_m"), entry("/array/survey_count")
    if er.name not in g and ec.name not in g:
        return True, None
    if (er.name in g) != (ec.name in g):
        missing = ec if er.name in g else er
        c.bad(missing.path, "missing: /array/survey_rms_m and /array/survey_count go together")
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


def _grid_shape(c: _File, g: h5py.Group, N: int | None) -> tuple[bool, tuple[int, int] | None]:
    grid = c.attr(g, "grid_shape")
    if grid is _MISSING:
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


def check_array(c: _File) -> None:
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
    if model is _MISSING:
        model = None
    elif not isinstance(model, str):
        c.bad("/array@sensor_model", f"must be a string, got {model!r}")
        ok = False
    scales = {}
    for key in ("full_scale_T", "lsb_T"):
        v = c.attr(g, key)
        if v is _MISSING:
            scales[key] = None
        elif not _is_real(v) or v <= 0:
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


def _magnet_dims(c: _File, g: h5py.Group, shape: Any, kw: dict) -> bool:
    ok = True
    needs_dims = shape in ("ring", "cylinder", "stack")
    for key in MAGNET_DIMS:
        v = c.attr(g, key)
        if v is _MISSING:
            if needs_dims:
                c.bad(f"/magnet@{key}", f"missing attribute {key!r} (required for a {shape})")
                ok = False
        elif not _is_real(v) or v < 0 or (v == 0 and key != "inner_diameter_m"):
            c.bad(f"/magnet@{key}", f"must be a positive finite length in metres, got {v!r}")
            ok = False
        else:
            kw[key] = float(v)
    if needs_dims and "inner_diameter_m" not in kw and ok:
        kw["inner_diameter_m"] = 0.0
    return ok


def _positive(c: _File, g: h5py.Group, key: str, kw: dict, *, required: str = "") -> bool:
    """A positive finite number attribute into ``kw``; ``required`` says why it must be there."""
    v = c.attr(g, key)
    if v is _MISSING:
        if required:
            c.bad(f"/magnet@{key}", f"missing attribute {key!r} ({required})")
        return not required
    if not _is_real(v) or v <= 0:
        c.bad(f"/magnet@{key}", f"must be a positive finite number, got {v!r}")
        return False
    kw[key] = float(v)
    return True


def check_magnet(c: _File) -> None:
    g = c.group("/magnet")
    if g is None:
        return
    ok = True
    shape = c.attr(g, "shape")
    if shape is _MISSING:
        c.bad("/magnet@shape", f"missing attribute 'shape' (one of {', '.join(MAGNET_SHAPES)})")
        ok = False
    elif shape not in MAGNET_SHAPES:
        c.bad("/magnet@shape", f"{shape!r} is not one of {', '.join(MAGNET_SHAPES)}")
        ok = False
    kw: dict[str, Any] = {}
    ok &= _magnet_dims(c, g, shape, kw)
    count = c.attr(g, "count")
    if count is not _MISSING:
        if (not _is_int(count) and not (_is_real(count) and float(count).is_integer())) \
                or int(count) < 1:
            c.bad("/magnet@count", f"must be a positive integer, got {count!r}")
            ok = False
        else:
            kw["count"] = int(count)
    grade = c.attr(g, "grade")
    if grade is _MISSING:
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


# --------------------------------------------------------------------------------------
# configurations
# --------------------------------------------------------------------------------------


def _readings(c: _File, g: h5py.Group) -> tuple[h5py.Dataset | None, int | None, int | None]:
    """/configs/B when its shape is (C, S, N, 3) with S >= 1 and N from the array; and C, S
    whenever its shape tells them (the other datasets are checked against them)."""
    e = entry("/configs/B")
    B = c.dataset(g, e, desc=shape_text(e.shape))
    if B is None:
        return None, None, None
    C, S = B.shape[0], B.shape[1]
    if B.shape[3] != 3 or (c.N is not None and B.shape[2] != c.N):
        c.bad(e.path, f"has shape {B.shape}, expected {shape_text(e.shape, N=c.N)}"
              + (" with N from /array/positions" if c.N is not None else ""))
        return None, C, S
    if S < 1:
        c.bad(e.path, f"has shape {B.shape}: no samples per configuration (S = 0)")
        return None, C, S
    return B, C, S


def _config_rows(c: _File, g: h5py.Group, e: Entry, C: int | None, S: int | None,
                 partial: bool, c_from: str) -> tuple[np.ndarray | None, bool]:
    """Per-configuration dataset ``e`` checked against the table and against C, S (None when
    /configs/B does not tell them): its first C rows, or all of them when its rows are wrong
    (None when its type or shape leave its values meaningless), and whether it is right.
    ``partial``: the file counts its complete configurations (rows beyond C are an
    interrupted run's, not a problem); ``c_from`` says where C comes from, for the message."""
    tail_txt = (shape_text(e.shape, C=C, S=S)
                + (" with C, S from /configs/B" if "S" in e.shape and S is not None else ""))
    ds = c.dataset(g, e, desc=tail_txt)
    if ds is None:
        return None, e.name not in g and not e.required
    n = ds.shape[0]
    ok = C is None or (n >= C if partial else n == C)
    if not ok:
        c.bad(e.path, f"{n} rows but {c_from}")
    known = {"C": C, "S": S}
    want = tuple(known.get(x) if isinstance(x, str) else x for x in e.tail)
    if any(w is not None and w != have for w, have in zip(want, ds.shape[1:])):
        c.bad(e.path, f"has shape {ds.shape}, expected {tail_txt}")
        return None, False
    arr = ds[:C] if ok and C is not None else ds[()]
    if e.type == "bool" and arr.dtype.kind != "b" and arr.size and not np.isin(arr, (0, 1)).all():
        c.bad(e.path, "must be boolean (0/1)")
        return None, False
    return read_as(e, arr), ok


def _config_extras(c: _File, g: h5py.Group, C: int, longest: int,
                   nc: int | None) -> dict[str, np.ndarray]:
    """The project's own datasets in /configs: per configuration when they have C rows."""
    extras: dict[str, np.ndarray] = {}
    for key in g:
        if key in CONFIG_NAMES:
            continue
        c.where = f"/configs/{key}"
        obj = g[key]
        if not isinstance(obj, h5py.Dataset):
            continue
        if obj.ndim >= 1 and C <= obj.shape[0] <= longest and (nc is not None or obj.shape[0] == C):
            extras[key] = obj[:C]
        else:
            extras[key] = obj[()]
    return extras


def check_configs(c: _File) -> None:
    """/configs: every dataset is checked even when /configs/B is missing or broken (only the
    comparisons with its C and S are then left out), and the values of each dataset whose
    shape is right (poses, readings) whatever the other datasets' problems."""
    g = c.group("/configs")
    if g is None:
        return
    B, raw_C, S = _readings(c, g)
    nc = c.n_complete(c.f, "/", raw_C, "/configs/B")
    # a file that counts its complete configurations: longer rows are an interrupted run's
    # (with a broken n_complete, reported, rows are then only held against /configs/B's)
    partial = N_COMPLETE in c.f.attrs
    C = raw_C if nc is None else nc
    c_from = (f"n_complete is {C}" if nc is not None else f"/configs/B has {C}") + " configurations"
    ok = B is not None and (nc is not None or not partial)
    rows: dict[str, np.ndarray] = {}
    good: dict[str, bool] = {}
    for e in CONFIG:
        if e.name == "B":
            continue
        arr, good[e.name] = _config_rows(c, g, e, C, S, partial, c_from)
        ok = ok and good[e.name]
        if arr is not None:
            rows[e.name] = arr
    pose = rows.get("pose")
    if pose is not None:
        if not np.isfinite(pose).all():
            i = int(np.flatnonzero(~np.isfinite(pose).all(axis=1))[0])
            c.bad("/configs/pose", f"non-finite value in configuration {i}")
            ok = False
        elif not c.axes_ok(pose, "/configs/pose"):
            ok = False
    if B is None:
        return
    parts = {k: v for k, v in rows.items() if good[k]}
    Bv = None
    if "valid" not in g or good["valid"]:  # else which readings are marked cannot be told
        c.where = "/configs/B"
        Bv = B[:C]
        valid = parts.get("valid")
        unmarked = unmarked_nonfinite(Bv, valid)
        if unmarked.any():
            i, s = (int(x) for x in np.argwhere(unmarked)[0])
            how = ("no /configs/valid marks it invalid" if valid is None
                   else "not marked invalid in /configs/valid")
            c.bad("/configs/B", f"non-finite reading at configuration {i}, sample {s}: {how} "
                                f"({int(unmarked.sum())} such readings)")
            ok = False
    longest = max([raw_C] + [g[e.name].shape[0] for e in CONFIG if e.name in parts])
    extras = _config_extras(c, g, C, longest, nc)
    if nc is not None and longest > C:
        c.note("/configs", f"{longest - C} incomplete configuration(s) after "
                           f"n_complete = {C} ignored (interrupted run)")
    if ok and Bv is not None:
        parts["B"] = read_as(entry("/configs/B"), Bv)
        parts["extras"] = extras
        c.parts["configs"] = parts


# --------------------------------------------------------------------------------------
# background and stream
# --------------------------------------------------------------------------------------


def check_background(c: _File) -> None:
    """/background: /background/B's shape and values are checked whatever /background/t's
    problems; the two are compared when both are there."""
    g = c.group("/background")
    if g is None:
        return
    eB, et = entry("/background/B"), entry("/background/t")
    B, t = c.dataset(g, eB), c.dataset(g, et)
    ok = B is not None and t is not None
    if B is not None and (B.shape[3] != 3 or (c.N is not None and B.shape[2] != c.N)):
        c.bad(eB.path, f"has shape {B.shape}, expected {shape_text(eB.shape, N=c.N)}")
        B, ok = None, False
    lengths = [x.shape[0] for x in (B, t) if x is not None]
    nc = c.n_complete(g, "/background", min(lengths) if lengths else None, "/background/B or t")
    partial = N_COMPLETE in g.attrs
    if nc is not None:
        K = nc
    elif partial:  # broken n_complete (reported): the captures both datasets hold
        K, ok = (min(lengths) if lengths else None), False
    else:
        K = None if B is None else B.shape[0]
    if B is not None and t is not None and ((not partial and t.shape[0] != K)
                                            or t.shape[1] != B.shape[1]):
        c.bad(et.path, f"has shape {t.shape}, expected ({K}, {B.shape[1]}) from /background/B")
        ok = False
    Bv = None
    if B is not None:
        Bv = read_as(eB, B[:K])
        if not np.isfinite(Bv).all():
            k, s = (int(x) for x in np.argwhere(~np.isfinite(Bv).all(axis=(2, 3)))[0])
            c.bad(eB.path, f"non-finite reading at capture {k}, sample {s}")
            ok = False
    if not ok:
        return
    if nc is not None and max(lengths) > K:
        c.note("/background", f"incomplete capture after n_complete = {K} ignored (interrupted run)")
    c.parts["background"] = (Bv, read_as(et, t[:K]))


def _stream_readings(c: _File, g: h5py.Group, out: dict) -> bool:
    eB, et = entry("/stream/B"), entry("/stream/t")
    B, t = c.dataset(g, eB), c.dataset(g, et)
    ok = B is not None and t is not None
    if B is not None and (B.shape[2] != 3 or (c.N is not None and B.shape[1] != c.N)):
        c.bad(eB.path, f"has shape {B.shape}, expected {shape_text(eB.shape, N=c.N)}")
        ok = False
        if B.shape[2] != 3:  # not readings of (x, y, z): their frames cannot be told either
            B = None
    if B is not None and t is not None and t.shape[0] != B.shape[0]:
        c.bad(et.path, f"{t.shape[0]} rows but /stream/B has {B.shape[0]} frames")
        ok = False
    if t is not None:
        out["t"] = read_as(et, t[()])
    if B is not None:
        out["B"] = read_as(eB, B[()])
        if not np.isfinite(out["B"]).all():
            i = int(np.flatnonzero(~np.isfinite(out["B"]).all(axis=(1, 2)))[0])
            c.bad(eB.path, f"non-finite reading in frame {i}")
            ok = False
    return ok


def _stream_poses(c: _File, g: h5py.Group, out: dict) -> bool:
    ep, et = entry("/stream/pose"), entry("/stream/pose_t")
    has_p, has_t = ep.name in g, et.name in g
    if not has_p and not has_t:
        return True
    ok = has_p and has_t
    if not ok:
        missing = ep if has_t else et
        c.bad(missing.path, "missing: /stream/pose and /stream/pose_t go together")
    pose = c.dataset(g, ep) if has_p else None
    pt = c.dataset(g, et) if has_t else None
    ok = ok and pose is not None and pt is not None
    if pose is not None and pose.shape[1] != 6:
        c.bad(ep.path, f"has shape {pose.shape}, expected {shape_text(ep.shape)}")
        pose, ok = None, False
    if pose is not None and pt is not None and pt.shape[0] != pose.shape[0]:
        c.bad(et.path, f"{pt.shape[0]} rows but /stream/pose has {pose.shape[0]}")
        ok = False
    if pt is not None:
        out["pose_t"] = read_as(et, pt[()])
    if pose is not None:
        p = out["pose"] = read_as(ep, pose[()])
        if not np.isfinite(p).all():
            c.bad(ep.path, "contains non-finite values")
            ok = False
        elif not c.axes_ok(p, ep.path):
            ok = False
    return ok


def check_stream(c: _File) -> None:
    g = c.group("/stream")
    if g is None:
        return
    out: dict[str, np.ndarray] = {}
    ok = _stream_readings(c, g, out)
    ok = _stream_poses(c, g, out) and ok
    if ok:
        c.parts["stream"] = out


CHECKS = (check_root, check_array, check_magnet, check_configs, check_background, check_stream)


def inspect_file(name: str, f: h5py.File) -> Findings:
    """Every problem of the open file ``f`` (named ``name`` in the messages), and its parts.
    A part HDF5 cannot read is reported where it is, and the other parts are still checked."""
    c = _File(name, f)
    try:
        list(f)  # the root group's links: when they cannot be read, no part can be found
    except Exception as e:
        c.bad("/", read_problem(e))
        return c.found
    for check in CHECKS:
        c.where = "/"
        try:
            check(c)
        except Exception as e:  # anything h5py/numpy raise on a damaged part
            c.bad(c.where, read_problem(e))
    return c.found
