"""Reading, validating and writing calibration datasets (``pirnet-calib/1``).

The format is specified in ``shared/spec/dataset-format.md``; this module is the boundary
where files are checked, so everything behind it may trust a :class:`Dataset`.

* :func:`read_dataset` loads a file into memory and refuses, with :class:`DatasetError`, any
  file that breaks a rule of the spec. :func:`validate_file` reports every problem found.
* :class:`DatasetWriter` appends one configuration at a time (a bench or simulation run) and
  can resume an interrupted run; :func:`write_dataset` writes a whole dataset atomically.

Problem messages are one line: ``<file as given>: <HDF5 path>: <what is wrong>``. An
attribute is named ``<object path>@<attribute>``, e.g. ``run.h5: /magnet@moment_Am2: ...``.

Crash safety: every per-configuration dataset is resizable along C and chunked one
configuration per chunk. The root attribute ``n_complete`` counts configurations whose
datasets are *all* written; it is updated and the file flushed after each configuration.
Rows beyond ``n_complete`` (a crash in the middle of an append) are ignored, with an
:class:`IncompleteDataWarning`, by the reader, and truncated by a resuming writer. A file
without ``n_complete`` (written by another tool) is read in full. ``/background`` carries
its own ``n_complete`` the same way.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import h5py
import numpy as np

from pirnet.geometry import MAGNET_SHAPES, MagnetSpec, SensorArray

SCHEMA = "pirnet-calib/1"
SOURCES = ("sim", "bench", "imported")
OPTIONAL_CONFIG = ("valid", "pose_std", "temperature", "tcp")
AXIS_TOL = 1e-6
ROTATION_TOL = 1e-6

_SCHEMA_RE = re.compile(r"^pirnet-calib/(\d+)(?:\.\d+)*$")
_KNOWN_MAJORS = (1,)
_STANDARD_CONFIG = ("pose", "B", "t") + OPTIONAL_CONFIG
_BOOKKEEPING_ATTRS = ("n_complete",)
_MAGNET_KNOWN = (
    "shape", "outer_diameter_m", "inner_diameter_m", "length_m", "count", "grade",
    "remanence_T", "moment_Am2",
)
_STREAM_TMP = "_stream_tmp"


class DatasetError(Exception):
    """A dataset file that cannot be used, or a write that would produce one.

    The message is one line naming the file path, the HDF5 path inside it and what is wrong,
    e.g. ``"run.h5: /configs/pose: 288 rows but /configs/B has 287 configurations"``.
    ``problems`` holds every problem found when more than one was (the message is the first).
    """

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        message = _one_line(message)
        super().__init__(message)
        self.problems = list(problems) if problems else [message]


class IncompleteDataWarning(UserWarning):
    """Rows written after the last complete configuration (an interrupted run) were ignored."""


def _one_line(s: str) -> str:
    return " ".join(str(s).splitlines())


def _fmt(path: Any) -> str:
    return os.fspath(path) if isinstance(path, (str, os.PathLike)) else str(path)


# --------------------------------------------------------------------------------------
# In-memory dataset
# --------------------------------------------------------------------------------------


@dataclass
class Dataset:
    """An in-memory, validated calibration dataset (see the spec for every field)."""

    path: str | None
    attrs: dict
    array: SensorArray
    magnet: MagnetSpec
    pose: np.ndarray
    B: np.ndarray
    t: np.ndarray
    valid: np.ndarray | None = None
    pose_std: np.ndarray | None = None
    temperature: np.ndarray | None = None
    tcp: np.ndarray | None = None
    background_B: np.ndarray | None = None
    background_t: np.ndarray | None = None
    stream: dict | None = None
    extras: dict = field(default_factory=dict)

    @property
    def n_configs(self) -> int:
        return int(self.B.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.B.shape[1])

    @property
    def n_sensors(self) -> int:
        return int(self.B.shape[2])

    def take(self, configs: Any) -> Dataset:
        """The same run restricted to ``configs`` (indices, in that order): every per-
        configuration array is sliced, the background capture and the stream are kept, and
        ``attrs["configs_taken"]`` lists the indices (of the file's configurations)."""
        c = np.asarray(configs, dtype=int).reshape(-1)
        if c.size and (c.min() < 0 or c.max() >= self.n_configs):
            raise IndexError(f"configuration indices must lie in [0, {self.n_configs})")

        def cut(a: Any) -> Any:
            return None if a is None else np.asarray(a)[c]

        C = self.n_configs
        extras = {k: (np.asarray(v)[c] if np.ndim(v) >= 1 and np.shape(v)[0] == C else v)
                  for k, v in self.extras.items()}
        attrs = dict(self.attrs)
        attrs["configs_taken"] = c.tolist()  # provenance: which of the file's configurations
        return Dataset(self.path, attrs, self.array, self.magnet, cut(self.pose), cut(self.B),
                       cut(self.t), cut(self.valid), cut(self.pose_std), cut(self.temperature),
                       cut(self.tcp), self.background_B, self.background_t, self.stream, extras)

    def valid_mask(self) -> np.ndarray:
        """(C, S) bool: the readings that may be used (all True when ``valid`` is absent)."""
        if self.valid is None:
            return np.ones(self.B.shape[:2], dtype=bool)
        return np.asarray(self.valid, dtype=bool)

    def burst_mean(self) -> np.ndarray:
        """(C, N, 3) float64 mean of each burst over its valid samples.

        Invalid samples are excluded even when they hold NaN; a configuration without any
        valid sample gives NaN rows.
        """
        B = np.asarray(self.B, dtype=np.float64)
        mask = self.valid_mask()
        total = np.where(mask[:, :, None, None], B, 0.0).sum(axis=1)
        count = mask.sum(axis=1).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = total / count[:, None, None]
        out[count == 0] = np.nan
        return out

    def background_mean(self) -> np.ndarray | None:
        """(N, 3) mean of every background reading, or None when there is no background."""
        if self.background_B is None or self.background_B.shape[0] * self.background_B.shape[1] == 0:
            return None
        bg = np.asarray(self.background_B, dtype=np.float64).reshape(-1, self.background_B.shape[2], 3)
        ok = np.isfinite(bg).all(axis=2)
        n = ok.sum(axis=0).astype(np.float64)
        total = np.where(ok[:, :, None], bg, 0.0).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = total / n[:, None]
        out[n == 0] = np.nan
        return out


# --------------------------------------------------------------------------------------
# Reading and validation
# --------------------------------------------------------------------------------------


def _py(value: Any) -> Any:
    """HDF5 attribute value -> plain Python (str, int, float, bool) or ndarray."""
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO" and value.ndim == 0:
            return _py(value[()])
        if value.dtype.kind == "O":
            return [_py(v) for v in value.tolist()]
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


_MISSING = object()


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


class _Inspector:
    """Checks an open file against the spec, collecting problems and the loaded parts."""

    def __init__(self, name: str, f: h5py.File, *, warn: bool) -> None:
        self.name = name
        self.f = f
        self.warn = warn
        self.problems: list[str] = []
        self.where = "/"
        self.parts: dict[str, Any] = {}
        self.N: int | None = None

    # helpers ---------------------------------------------------------------------------
    def bad(self, where: str, what: str) -> None:
        self.problems.append(_one_line(f"{self.name}: {where}: {what}"))

    def attr(self, obj: Any, key: str) -> Any:
        if key not in obj.attrs:
            return _MISSING
        return _py(obj.attrs[key])

    def group(self, key: str, *, required: bool) -> h5py.Group | None:
        where = "/" + key
        if key not in self.f:
            if required:
                self.bad(where, "missing (required group)")
            return None
        obj = self.f[key]
        if not isinstance(obj, h5py.Group):
            self.bad(where, "is a dataset, expected a group")
            return None
        return obj

    def dataset(self, grp: h5py.Group, key: str, *, required: bool, ndim: int,
                kinds: str = "fiu", desc: str = "") -> h5py.Dataset | None:
        where = f"{grp.name.rstrip('/')}/{key}"
        self.where = where
        if key not in grp:
            if required:
                self.bad(where, "missing (required dataset)")
            return None
        obj = grp[key]
        if not isinstance(obj, h5py.Dataset):
            self.bad(where, "is a group, expected a dataset")
            return None
        if obj.dtype.kind not in kinds:
            want = {"f": "floating-point", "fiu": "numeric", "biu": "bool"}.get(kinds, kinds)
            self.bad(where, f"dtype {obj.dtype} is not {want}")
            return None
        if obj.ndim != ndim:
            self.bad(where, f"has shape {obj.shape}, expected {ndim} dimensions {desc}".rstrip())
            return None
        return obj

    def n_complete(self, obj: Any, where: str, length: int, what: str) -> int | None:
        """The object's ``n_complete`` attr checked against the dataset length, or None."""
        v = self.attr(obj, "n_complete")
        if v is _MISSING:
            return None
        if not _is_int(v) or v < 0:
            self.bad(f"{where}@n_complete", f"must be a non-negative integer, got {v!r}")
            return None
        if v > length:
            self.bad(f"{where}@n_complete", f"is {v} but {what} has only {length} rows")
            return None
        return v

    # the checks ------------------------------------------------------------------------
    def run(self) -> None:
        if not self.root():
            return
        self.array()
        self.magnet()
        self.configs()
        self.background()
        self.stream()

    def root(self) -> bool:
        f = self.f
        self.where = "/"
        schema = self.attr(f, "schema")
        if schema is _MISSING:
            self.bad("/@schema", f"missing attribute 'schema' (expected {SCHEMA!r})")
        elif not isinstance(schema, str) or not _SCHEMA_RE.match(schema):
            self.bad("/@schema", f"{schema!r} is not a pirnet-calib schema (expected {SCHEMA!r})")
            return False
        else:
            major = int(_SCHEMA_RE.match(schema).group(1))
            if major not in _KNOWN_MAJORS:
                self.bad("/@schema", f"unsupported major version {major} in {schema!r} "
                                     f"(this reader knows {SCHEMA!r})")
                return False
        created = self.attr(f, "created")
        if created is _MISSING:
            self.bad("/@created", "missing attribute 'created' (ISO-8601 UTC)")
        elif not isinstance(created, str) or not created:
            self.bad("/@created", f"must be an ISO-8601 string, got {created!r}")
        source = self.attr(f, "source")
        if source is _MISSING:
            self.bad("/@source", f"missing attribute 'source' (one of {', '.join(SOURCES)})")
        elif source not in SOURCES:
            self.bad("/@source", f"{source!r} is not one of {', '.join(SOURCES)}")
        for key in ("magnet_id", "array_id", "bench"):
            v = self.attr(f, key)
            if v is not _MISSING and not isinstance(v, str):
                self.bad(f"/@{key}", f"must be a string, got {v!r}")
        attrs = {}
        for key in f.attrs:
            if key not in _BOOKKEEPING_ATTRS:
                attrs[key] = _py(f.attrs[key])
        self.parts["attrs"] = attrs
        return True

    def array(self) -> None:
        g = self.group("array", required=True)
        if g is None:
            return
        ok = True
        pos = self.dataset(g, "positions", required=True, ndim=2, desc="(N, 3)")
        if pos is not None:
            if pos.shape[1] != 3 or pos.shape[0] < 1:
                self.bad("/array/positions", f"has shape {pos.shape}, expected (N, 3) with N >= 1")
                pos = None
            else:
                pos = np.asarray(pos[()], dtype=np.float64)
                if not np.isfinite(pos).all():
                    self.bad("/array/positions", "contains non-finite values")
                    pos = None
        if pos is None:
            return
        N = self.N = pos.shape[0]
        rot = self.dataset(g, "rotations", required=False, ndim=3, desc=f"({N}, 3, 3)")
        if rot is not None:
            if rot.shape != (N, 3, 3):
                self.bad("/array/rotations", f"has shape {rot.shape}, expected ({N}, 3, 3)")
                ok, rot = False, None
            else:
                rot = np.asarray(rot[()], dtype=np.float64)
                if not np.isfinite(rot).all():
                    self.bad("/array/rotations", "contains non-finite values")
                    ok = False
                else:
                    err = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
                    det = np.linalg.det(rot)
                    badi = np.flatnonzero((err > ROTATION_TOL) | (det <= 0))
                    if badi.size:
                        self.bad("/array/rotations", f"matrix {badi[0]} is not a proper rotation "
                                                     f"({badi.size} such matrices)")
                        ok = False
        elif "rotations" in g:
            ok = False
        grid = self.attr(g, "grid_shape")
        if grid is _MISSING:
            grid = None
        else:
            arr = np.asarray(grid)
            if (arr.shape != (2,) or arr.dtype.kind not in "iuf"
                    or not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr))
                    or not np.all(arr > 0)):
                self.bad("/array@grid_shape", f"must be a pair of positive integers, got {grid!r}")
                ok, grid = False, None
            else:
                grid = (int(arr[0]), int(arr[1]))
                if grid[0] * grid[1] != N:
                    self.bad("/array@grid_shape", f"{grid[0]} x {grid[1]} = {grid[0] * grid[1]} "
                                                  f"but /array/positions has N = {N} sensors")
                    ok = False
        model = self.attr(g, "sensor_model")
        if model is _MISSING:
            model = None
        elif not isinstance(model, str):
            self.bad("/array@sensor_model", f"must be a string, got {model!r}")
            ok = False
        scal = {}
        for key in ("full_scale_T", "lsb_T"):
            v = self.attr(g, key)
            if v is _MISSING:
                scal[key] = None
            elif not _is_real(v) or v <= 0:
                self.bad(f"/array@{key}", f"must be a positive finite number of tesla, got {v!r}")
                ok = False
            else:
                scal[key] = float(v)
        if ok:
            try:
                self.parts["array"] = SensorArray(positions=pos, rotations=rot, grid_shape=grid,
                                                  sensor_model=model, **scal)
            except ValueError as e:
                self.bad("/array", str(e))

    def magnet(self) -> None:
        g = self.group("magnet", required=True)
        if g is None:
            return
        ok = True
        shape = self.attr(g, "shape")
        if shape is _MISSING:
            self.bad("/magnet@shape", f"missing attribute 'shape' (one of {', '.join(MAGNET_SHAPES)})")
            ok = False
        elif shape not in MAGNET_SHAPES:
            self.bad("/magnet@shape", f"{shape!r} is not one of {', '.join(MAGNET_SHAPES)}")
            ok = False
        kw: dict[str, Any] = {}
        needs_dims = shape in ("ring", "cylinder", "stack")
        for key in ("outer_diameter_m", "inner_diameter_m", "length_m"):
            v = self.attr(g, key)
            if v is _MISSING:
                if needs_dims:
                    self.bad(f"/magnet@{key}", f"missing attribute {key!r} (required for a {shape})")
                    ok = False
            elif not _is_real(v) or v < 0 or (v == 0 and key != "inner_diameter_m"):
                self.bad(f"/magnet@{key}", f"must be a positive finite length in metres, got {v!r}")
                ok = False
            else:
                kw[key] = float(v)
        if needs_dims and "inner_diameter_m" not in kw and ok:
            kw["inner_diameter_m"] = 0.0
        count = self.attr(g, "count")
        if count is not _MISSING:
            if not _is_int(count) and not (_is_real(count) and float(count).is_integer()):
                self.bad("/magnet@count", f"must be a positive integer, got {count!r}")
                ok = False
            elif int(count) < 1:
                self.bad("/magnet@count", f"must be a positive integer, got {count!r}")
                ok = False
            else:
                kw["count"] = int(count)
        grade = self.attr(g, "grade")
        if grade is _MISSING:
            kw["grade"] = None
        elif not isinstance(grade, str):
            self.bad("/magnet@grade", f"must be a string, got {grade!r}")
            ok = False
        else:
            kw["grade"] = grade
        rem = self.attr(g, "remanence_T")
        if rem is not _MISSING:
            if not _is_real(rem) or rem <= 0:
                self.bad("/magnet@remanence_T", f"must be a positive finite number, got {rem!r}")
                ok = False
            else:
                kw["remanence_T"] = float(rem)
        moment = self.attr(g, "moment_Am2")
        if moment is _MISSING:
            self.bad("/magnet@moment_Am2", "missing attribute 'moment_Am2' (required, A·m²)")
            ok = False
        elif not _is_real(moment) or moment <= 0:
            self.bad("/magnet@moment_Am2", f"must be a positive finite number, got {moment!r}")
            ok = False
        else:
            kw["moment_Am2"] = float(moment)
        extras = {k: _py(g.attrs[k]) for k in g.attrs if k not in _MAGNET_KNOWN}
        if ok:
            try:
                self.parts["magnet"] = MagnetSpec(shape=shape, extras=extras, **kw)
            except ValueError as e:
                self.bad("/magnet", str(e))

    def configs(self) -> None:
        g = self.group("configs", required=True)
        if g is None:
            return
        B = self.dataset(g, "B", required=True, ndim=4, kinds="f", desc="(C, S, N, 3)")
        if B is None:
            return
        raw_C, S = B.shape[0], B.shape[1]
        if B.shape[3] != 3 or (self.N is not None and B.shape[2] != self.N):
            n_txt = self.N if self.N is not None else "N"
            self.bad("/configs/B", f"has shape {B.shape}, expected (C, S, {n_txt}, 3)"
                     + (" with N from /array/positions" if self.N is not None else ""))
            return
        if S < 1:
            self.bad("/configs/B", f"has shape {B.shape}: no samples per configuration (S = 0)")
            return
        nc = self.n_complete(self.f, "/", raw_C, "/configs/B")
        C = raw_C if nc is None else nc
        if nc is None and "n_complete" in self.f.attrs:
            return  # n_complete itself is broken; already reported

        def rows_ok(ds: h5py.Dataset, where: str, tail: tuple[int, ...], tail_txt: str) -> bool:
            n = ds.shape[0]
            if nc is None and n != C:
                self.bad(where, f"{n} rows but /configs/B has {C} configurations")
                return False
            if nc is not None and n < C:
                self.bad(where, f"{n} rows but n_complete is {C} configurations")
                return False
            if tuple(ds.shape[1:]) != tail:
                self.bad(where, f"has shape {ds.shape}, expected {tail_txt}")
                return False
            return True

        longest = raw_C
        parts: dict[str, Any] = {}
        specs = {
            "pose": (True, (6,), f"({C}, 6)", "fiu"),
            "t": (True, (S,), f"({C}, {S}) with C, S from /configs/B", "fiu"),
            "valid": (False, (S,), f"({C}, {S}) with C, S from /configs/B", "biu"),
            "pose_std": (False, (6,), f"({C}, 6)", "fiu"),
            "temperature": (False, (S,), f"({C}, {S}) with C, S from /configs/B", "fiu"),
            "tcp": (False, (6,), f"({C}, 6)", "fiu"),
        }
        ok = True
        for key, (required, tail, tail_txt, kinds) in specs.items():
            where = f"/configs/{key}"
            ds = self.dataset(g, key, required=required, ndim=1 + len(tail), kinds=kinds,
                              desc=tail_txt)
            if ds is None:
                if key in g or required:
                    ok = False
                continue
            if not rows_ok(ds, where, tail, tail_txt):
                ok = False
                continue
            longest = max(longest, ds.shape[0])
            arr = ds[:C]
            if key == "valid":
                if arr.dtype.kind != "b":
                    if arr.size and not np.isin(arr, (0, 1)).all():
                        self.bad(where, "must be boolean (0/1)")
                        ok = False
                        continue
                arr = arr.astype(bool)
            else:
                arr = np.asarray(arr, dtype=np.float64)
            parts[key] = arr
        if not ok:
            return
        pose = parts["pose"]
        if not np.isfinite(pose).all():
            i = int(np.flatnonzero(~np.isfinite(pose).all(axis=1))[0])
            self.bad("/configs/pose", f"non-finite value in configuration {i}")
            ok = False
        else:
            self._check_axes(pose, "/configs/pose")
        self.where = "/configs/B"
        Bv = B[:C]
        finite = np.isfinite(Bv).all(axis=(2, 3)) if Bv.size else np.ones((C, S), bool)
        valid = parts.get("valid")
        unmarked = ~finite if valid is None else (~finite & valid)
        if unmarked.any():
            c, s = (int(x) for x in np.argwhere(unmarked)[0])
            how = ("no /configs/valid marks it invalid" if valid is None
                   else "not marked invalid in /configs/valid")
            self.bad("/configs/B", f"non-finite reading at configuration {c}, sample {s}: {how} "
                                   f"({int(unmarked.sum())} such readings)")
            ok = False
        extras: dict[str, np.ndarray] = {}
        for key in g:
            if key in _STANDARD_CONFIG:
                continue
            obj = g[key]
            if not isinstance(obj, h5py.Dataset):
                continue
            self.where = f"/configs/{key}"
            if obj.ndim >= 1 and C <= obj.shape[0] <= longest and (nc is not None or obj.shape[0] == C):
                extras[key] = obj[:C]
            else:
                extras[key] = obj[()]
        if nc is not None and longest > C and self.warn:
            warnings.warn(f"{self.name}: /configs: {longest - C} incomplete configuration(s) after "
                          f"n_complete = {C} ignored (interrupted run)", IncompleteDataWarning,
                          stacklevel=4)
        if ok:
            parts["B"] = Bv
            parts["extras"] = extras
            self.parts["configs"] = parts

    def _check_axes(self, pose: np.ndarray, where: str) -> bool:
        if pose.shape[0] == 0:
            return True
        err = np.abs(np.linalg.norm(pose[:, 3:6], axis=1) - 1.0)
        badi = np.flatnonzero(err > AXIS_TOL)
        if badi.size:
            i = int(badi[0])
            self.bad(where, f"axis of row {i} has norm {np.linalg.norm(pose[i, 3:6]):.9g}, "
                            f"not 1 within {AXIS_TOL:g} ({badi.size} such rows)")
            return False
        return True

    def background(self) -> None:
        g = self.group("background", required=False)
        if g is None:
            return
        n_txt = self.N if self.N is not None else "N"
        B = self.dataset(g, "B", required=True, ndim=4, kinds="f", desc=f"(K, S, {n_txt}, 3)")
        t = self.dataset(g, "t", required=True, ndim=2, desc="(K, S)")
        if B is None or t is None:
            return
        if B.shape[3] != 3 or (self.N is not None and B.shape[2] != self.N):
            self.bad("/background/B", f"has shape {B.shape}, expected (K, S, {n_txt}, 3)")
            return
        nc = self.n_complete(g, "/background", min(B.shape[0], t.shape[0]), "/background/B or t")
        if nc is None and "n_complete" in g.attrs:
            return
        K = B.shape[0] if nc is None else nc
        if (nc is None and t.shape[0] != K) or t.shape[1] != B.shape[1]:
            self.bad("/background/t", f"has shape {t.shape}, expected ({K}, {B.shape[1]}) "
                                      "from /background/B")
            return
        Bv, tv = B[:K], np.asarray(t[:K], dtype=np.float64)
        if not np.isfinite(Bv).all():
            k, s = (int(x) for x in np.argwhere(~np.isfinite(Bv).all(axis=(2, 3)))[0])
            self.bad("/background/B", f"non-finite reading at capture {k}, sample {s}")
            return
        if nc is not None and max(B.shape[0], t.shape[0]) > K and self.warn:
            warnings.warn(f"{self.name}: /background: incomplete capture after n_complete = {K} "
                          "ignored (interrupted run)", IncompleteDataWarning, stacklevel=4)
        self.parts["background"] = (Bv, tv)

    def stream(self) -> None:
        g = self.group("stream", required=False)
        if g is None:
            return
        n_txt = self.N if self.N is not None else "N"
        out: dict[str, np.ndarray] = {}
        B = self.dataset(g, "B", required=True, ndim=3, kinds="f", desc=f"(F, {n_txt}, 3)")
        t = self.dataset(g, "t", required=True, ndim=1, desc="(F,)")
        ok = B is not None and t is not None
        if ok:
            if B.shape[2] != 3 or (self.N is not None and B.shape[1] != self.N):
                self.bad("/stream/B", f"has shape {B.shape}, expected (F, {n_txt}, 3)")
                ok = False
            elif t.shape[0] != B.shape[0]:
                self.bad("/stream/t", f"{t.shape[0]} rows but /stream/B has {B.shape[0]} frames")
                ok = False
            else:
                out["B"] = B[()]
                out["t"] = np.asarray(t[()], dtype=np.float64)
                if not np.isfinite(out["B"]).all():
                    i = int(np.flatnonzero(~np.isfinite(out["B"]).all(axis=(1, 2)))[0])
                    self.bad("/stream/B", f"non-finite reading in frame {i}")
                    ok = False
        has_pose, has_pt = "pose" in g, "pose_t" in g
        if has_pose != has_pt:
            missing = "pose_t" if has_pose else "pose"
            self.bad(f"/stream/{missing}", "missing: /stream/pose and /stream/pose_t go together")
            ok = False
        elif has_pose:
            pose = self.dataset(g, "pose", required=True, ndim=2, desc="(G, 6)")
            pt = self.dataset(g, "pose_t", required=True, ndim=1, desc="(G,)")
            if pose is None or pt is None:
                ok = False
            elif pose.shape[1] != 6:
                self.bad("/stream/pose", f"has shape {pose.shape}, expected (G, 6)")
                ok = False
            elif pt.shape[0] != pose.shape[0]:
                self.bad("/stream/pose_t", f"{pt.shape[0]} rows but /stream/pose has {pose.shape[0]}")
                ok = False
            else:
                p = np.asarray(pose[()], dtype=np.float64)
                if not np.isfinite(p).all():
                    self.bad("/stream/pose", "contains non-finite values")
                    ok = False
                elif not self._check_axes(p, "/stream/pose"):
                    ok = False
                out["pose"] = p
                out["pose_t"] = np.asarray(pt[()], dtype=np.float64)
        if ok:
            self.parts["stream"] = out

    def build(self, path: str | None) -> Dataset:
        p = self.parts
        cfg = p["configs"]
        bg = p.get("background")
        return Dataset(
            path=path, attrs=p["attrs"], array=p["array"], magnet=p["magnet"],
            pose=cfg["pose"], B=cfg["B"], t=cfg["t"], valid=cfg.get("valid"),
            pose_std=cfg.get("pose_std"), temperature=cfg.get("temperature"), tcp=cfg.get("tcp"),
            background_B=None if bg is None else bg[0], background_t=None if bg is None else bg[1],
            stream=p.get("stream"), extras=cfg["extras"],
        )


def _open_checked(path: Any, mode: str = "r") -> h5py.File:
    name = _fmt(path)
    if not os.path.exists(path):
        raise DatasetError(f"{name}: /: no such file")
    if os.path.isdir(path):
        raise DatasetError(f"{name}: /: is a directory, not an HDF5 file")
    try:
        is_h5 = h5py.is_hdf5(path)
    except Exception as e:  # unreadable file
        raise DatasetError(f"{name}: /: cannot read file ({type(e).__name__}: {e})") from None
    if not is_h5:
        raise DatasetError(f"{name}: /: not an HDF5 file")
    try:
        return h5py.File(path, mode)
    except Exception as e:
        raise DatasetError(f"{name}: /: cannot open HDF5 file ({type(e).__name__}: {e})") from None


def _inspect(path: Any, f: h5py.File, *, warn: bool, name: str | None = None) -> _Inspector:
    insp = _Inspector(_fmt(path) if name is None else name, f, warn=warn)
    try:
        insp.run()
    except Exception as e:  # anything h5py/numpy raises on a damaged file
        insp.bad(insp.where, f"cannot read ({type(e).__name__}: {e})")
    return insp


def read_dataset(path: Any, *, lazy: bool = False) -> Dataset:
    """Load and validate a dataset file; :class:`DatasetError` on the first problem.

    ``lazy`` is accepted for forward compatibility and currently ignored: everything is
    loaded into memory (validation has to read every reading anyway).
    """
    del lazy
    with _open_checked(path) as f:
        insp = _inspect(path, f, warn=True)
        if insp.problems:
            raise DatasetError(insp.problems[0], insp.problems)
        return insp.build(_fmt(path))


def validate_file(path: Any) -> list[str]:
    """Every problem found in the file, one line each; an empty list means it is valid."""
    try:
        f = _open_checked(path)
    except DatasetError as e:
        return [str(e)]
    with f:
        return _inspect(path, f, warn=False).problems


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def _now_iso() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _attr_value(name: str, where: str, key: str, value: Any) -> Any:
    if isinstance(value, (str, bool, int, float, np.generic, np.ndarray, bytes)):
        return value
    if isinstance(value, (list, tuple)):
        return np.asarray(value)
    raise DatasetError(f"{name}: {where}@{key}: cannot store a {type(value).__name__} as an attribute")


def _write_array(grp: h5py.Group, array: SensorArray) -> None:
    grp.create_dataset("positions", data=np.asarray(array.positions, dtype=np.float64))
    if array.rotations is not None:
        grp.create_dataset("rotations", data=np.asarray(array.rotations, dtype=np.float64))
    if array.grid_shape is not None:
        grp.attrs["grid_shape"] = np.asarray(array.grid_shape, dtype=np.int64)
    if array.sensor_model is not None:
        grp.attrs["sensor_model"] = str(array.sensor_model)
    for key in ("full_scale_T", "lsb_T"):
        v = getattr(array, key)
        if v is not None:
            grp.attrs[key] = float(v)


def _write_magnet(name: str, grp: h5py.Group, magnet: MagnetSpec) -> None:
    try:
        moment = float(magnet.nominal_moment_Am2)
    except ValueError as e:
        raise DatasetError(f"{name}: /magnet@moment_Am2: cannot determine the moment ({e})") from None
    grp.attrs["shape"] = magnet.shape
    if magnet.shape != "dipole":
        grp.attrs["outer_diameter_m"] = float(magnet.outer_diameter_m)
        grp.attrs["inner_diameter_m"] = float(magnet.inner_diameter_m)
        grp.attrs["length_m"] = float(magnet.length_m)
    grp.attrs["count"] = int(magnet.count)
    if magnet.grade is not None:
        grp.attrs["grade"] = str(magnet.grade)
    if magnet.remanence_T is not None:
        grp.attrs["remanence_T"] = float(magnet.remanence_T)
    grp.attrs["moment_Am2"] = moment
    for k, v in (magnet.extras or {}).items():
        if k not in _MAGNET_KNOWN and v is not None:
            grp.attrs[k] = _attr_value(name, "/magnet", k, v)


def _per_config(grp: h5py.Group, key: str, tail: tuple[int, ...], dtype: Any,
                data: np.ndarray | None = None) -> h5py.Dataset:
    """A dataset resizable along its first axis, one row (configuration) per chunk."""
    tail = tuple(int(x) for x in tail)
    shape = (0,) + tail if data is None else data.shape
    chunks = (1,) + tail if all(x > 0 for x in tail) else None
    return grp.create_dataset(key, shape=shape, maxshape=(None,) + tail, chunks=chunks or True,
                              dtype=dtype, data=data)


def _temp_beside(path: str) -> str:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=d)
    os.close(fd)
    return tmp


def _fsync(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def _publish(tmp: str, path: str, *, overwrite: bool) -> None:
    """Move a finished temp file to ``path`` atomically (never clobbering unless overwrite)."""
    _fsync(tmp)
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)  # fails if path exists: no race with another creator
    except FileExistsError:
        raise DatasetError(f"{path}: /: file exists; refusing to overwrite it") from None
    except OSError:  # filesystem without hard links
        if os.path.exists(path):
            raise DatasetError(f"{path}: /: file exists; refusing to overwrite it") from None
        os.replace(tmp, path)
        return
    os.unlink(tmp)


def _check_pose(name: str, where: str, pose: Any, shape: tuple[int, ...]) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != shape:
        raise DatasetError(f"{name}: {where}: pose has shape {p.shape}, expected {shape}")
    rows = p.reshape(-1, 6)
    if not np.isfinite(rows).all():
        raise DatasetError(f"{name}: {where}: pose contains non-finite values")
    if rows.shape[0]:
        err = np.abs(np.linalg.norm(rows[:, 3:6], axis=1) - 1.0)
        if (err > AXIS_TOL).any():
            i = int(np.argmax(err))
            raise DatasetError(f"{name}: {where}: axis {rows[i, 3:6].tolist()} has norm "
                               f"{np.linalg.norm(rows[i, 3:6]):.9g}, not 1 within {AXIS_TOL:g}")
    return p


def _as(name: str, where: str, value: Any, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{name}: {where}: cannot convert to {np.dtype(dtype)} ({e})") from None
    if arr.shape != shape:
        raise DatasetError(f"{name}: {where}: got shape {arr.shape}, expected {shape}")
    return arr


class DatasetWriter:
    """Appends configuration by configuration; each append is flushed to disk so a crash
    loses at most the configuration in progress; a run can be resumed.

    ``optional`` names the optional per-configuration datasets this run records (a subset of
    ``valid``, ``pose_std``, ``temperature``, ``tcp``); project-specific per-configuration
    datasets are declared with :meth:`add_config_dataset` before the first append. A declared
    dataset must then be given to every :meth:`append` (``valid`` defaults to all True).

    ``resume=True`` reopens an existing file (or creates it when absent), checks that array,
    magnet, source and ``n_samples`` match, truncates rows of an interrupted configuration and
    continues at :attr:`n_written`; the file's optional datasets are used whatever
    ``optional`` says, but asking for one the file lacks is refused. ``resume=False`` on an
    existing file is refused unless ``overwrite=True``.
    """

    def __init__(self, path: Any, *, array: SensorArray, magnet: MagnetSpec, n_samples: int,
                 source: str, attrs: dict | None = None, resume: bool = False,
                 dtype: Any = np.float32, optional: set[str] | frozenset = frozenset(),
                 overwrite: bool = False) -> None:
        self.path = _fmt(path)
        self._name = self.path
        self._f: h5py.File | None = None
        if not isinstance(array, SensorArray):
            raise TypeError("array must be a SensorArray")
        if not isinstance(magnet, MagnetSpec):
            raise TypeError("magnet must be a MagnetSpec")
        if source not in SOURCES:
            raise DatasetError(f"{self._name}: /@source: {source!r} is not one of {', '.join(SOURCES)}")
        if not _is_int(int(n_samples)) or int(n_samples) < 1:
            raise DatasetError(f"{self._name}: /configs/B: n_samples must be >= 1, got {n_samples}")
        unknown = set(optional) - set(OPTIONAL_CONFIG)
        if unknown:
            raise DatasetError(f"{self._name}: /configs: unknown optional dataset(s) {sorted(unknown)}; "
                               f"allowed {list(OPTIONAL_CONFIG)} (declare others with add_config_dataset)")
        attrs = dict(attrs or {})
        for key in ("schema", "source") + _BOOKKEEPING_ATTRS:
            if key in attrs:
                raise DatasetError(f"{self._name}: /@{key}: set by the writer, not through attrs")
        self.array, self.magnet, self.S = array, magnet, int(n_samples)
        self.N = array.n
        self._extra: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        exists = os.path.exists(self.path)
        if resume and exists:
            self._resume(source, set(optional), attrs)
        else:
            if exists and not overwrite:
                raise DatasetError(f"{self._name}: /: file exists; refusing to overwrite it "
                                   "(pass resume=True to continue the run, or overwrite=True)")
            self._create(source, set(optional), attrs, np.dtype(dtype), overwrite=exists)

    # setup -----------------------------------------------------------------------------
    def _create(self, source: str, optional: set[str], attrs: dict, dtype: np.dtype,
                *, overwrite: bool) -> None:
        if dtype.kind != "f":
            raise DatasetError(f"{self._name}: /configs/B: dtype must be floating-point, got {dtype}")
        tmp = _temp_beside(self.path)
        try:
            with h5py.File(tmp, "w") as f:
                f.attrs["schema"] = SCHEMA
                f.attrs["created"] = str(attrs.pop("created", None) or _now_iso())
                f.attrs["source"] = source
                for k, v in attrs.items():
                    if v is not None:
                        f.attrs[k] = _attr_value(self._name, "/", k, v)
                f.attrs["n_complete"] = 0
                _write_array(f.create_group("array"), self.array)
                _write_magnet(self._name, f.create_group("magnet"), self.magnet)
                g = f.create_group("configs")
                S, N = self.S, self.N
                _per_config(g, "pose", (6,), np.float64)
                _per_config(g, "B", (S, N, 3), dtype)
                _per_config(g, "t", (S,), np.float64)
                for key in OPTIONAL_CONFIG:
                    if key in optional:
                        tail, dt = self._optional_spec(key)
                        _per_config(g, key, tail, dt)
            _publish(tmp, self.path, overwrite=overwrite)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        self._f = h5py.File(self.path, "r+")
        self._optional = set(optional)
        self._n = 0

    def _optional_spec(self, key: str) -> tuple[tuple[int, ...], Any]:
        return {"valid": ((self.S,), bool), "pose_std": ((6,), np.float64),
                "temperature": ((self.S,), np.float64), "tcp": ((6,), np.float64)}[key]

    def _resume(self, source: str, optional: set[str], attrs: dict) -> None:
        f = _open_checked(self.path, "r+")
        try:
            insp = _inspect(self.path, f, warn=False)
            if insp.problems:
                raise DatasetError(insp.problems[0], insp.problems)
            ds = insp.build(self.path)
            name = self._name
            diffs = _array_diffs(ds.array, self.array)
            if diffs:
                raise DatasetError(f"{name}: /array: does not match the array of this run "
                                   f"(differs in {', '.join(diffs)}); refusing to resume")
            diffs = _magnet_diffs(ds.magnet, self.magnet)
            if diffs:
                raise DatasetError(f"{name}: /magnet: does not match the magnet of this run "
                                   f"(differs in {', '.join(diffs)}); refusing to resume")
            if ds.n_samples != self.S:
                raise DatasetError(f"{name}: /configs/B: file has {ds.n_samples} samples per "
                                   f"configuration, this run {self.S}; refusing to resume")
            if ds.attrs.get("source") != source:
                raise DatasetError(f"{name}: /@source: file says {ds.attrs.get('source')!r}, this "
                                   f"run {source!r}; refusing to resume")
            g = f["configs"]
            have = {k for k in OPTIONAL_CONFIG if k in g}
            missing = optional - have
            if missing:
                raise DatasetError(f"{name}: /configs/{sorted(missing)[0]}: not in the file; an "
                                   "optional dataset cannot be added to a run in progress")
            C = ds.n_configs
            longest = C
            for key in g:
                obj = g[key]
                if isinstance(obj, h5py.Dataset) and obj.ndim >= 1 and obj.maxshape[0] is None:
                    longest = max(longest, obj.shape[0])
                    if key not in _STANDARD_CONFIG:
                        self._extra[key] = (tuple(obj.shape[1:]), obj.dtype)
            for key in g:
                obj = g[key]
                if isinstance(obj, h5py.Dataset) and obj.ndim >= 1 and obj.maxshape[0] is None \
                        and obj.shape[0] > C:
                    obj.resize(C, axis=0)
            if longest > C:
                warnings.warn(f"{name}: /configs: discarded {longest - C} incomplete "
                              f"configuration(s) after n_complete = {C}", IncompleteDataWarning,
                              stacklevel=3)
            if "background" in f:
                bg = f["background"]
                K = ds.background_B.shape[0] if ds.background_B is not None else 0
                for key in ("B", "t"):
                    if key in bg and bg[key].maxshape[0] is None and bg[key].shape[0] > K:
                        bg[key].resize(K, axis=0)
                        warnings.warn(f"{name}: /background/{key}: discarded an incomplete "
                                      f"capture after n_complete = {K}", IncompleteDataWarning,
                                      stacklevel=3)
                if "n_complete" in bg.attrs:
                    bg.attrs["n_complete"] = K
            if _STREAM_TMP in f:
                del f[_STREAM_TMP]
            f.attrs["n_complete"] = C
            attrs.pop("created", None)
            for k, v in attrs.items():
                if v is not None:
                    f.attrs[k] = _attr_value(name, "/", k, v)
            f.flush()
        except BaseException:
            f.close()
            raise
        self._f = f
        self._optional = have
        self._n = C

    # API -------------------------------------------------------------------------------
    @property
    def n_written(self) -> int:
        """Configurations completely written so far."""
        return self._n

    def _file(self) -> h5py.File:
        if self._f is None:
            raise DatasetError(f"{self._name}: /: writer is closed")
        return self._f

    @property
    def h5(self) -> h5py.File:
        """The open file, for reading what is already written (write through the methods)."""
        return self._file()

    def add_config_dataset(self, name: str, shape_tail: tuple[int, ...] = (),
                           dtype: Any = np.float64) -> None:
        """Declare a project-specific per-configuration dataset ``/configs/<name>``."""
        f = self._file()
        where = f"/configs/{name}"
        if not name or "/" in name or name in _STANDARD_CONFIG or name in f["configs"]:
            raise DatasetError(f"{self._name}: {where}: name is taken or not allowed")
        if self._n:
            raise DatasetError(f"{self._name}: {where}: declare extra datasets before the first "
                               "configuration is appended")
        tail = tuple(int(x) for x in shape_tail)
        _per_config(f["configs"], name, tail, np.dtype(dtype))
        self._extra[name] = (tail, np.dtype(dtype))
        f.flush()

    def append(self, pose: Any, B: Any, t: Any, *, valid: Any = None, pose_std: Any = None,
               temperature: Any = None, tcp: Any = None, **extra: Any) -> int:
        """Write one configuration; returns its index. B is (S, N, 3) tesla, t is (S,) s."""
        f = self._file()
        name, S, N = self._name, self.S, self.N
        g = f["configs"]
        rows: dict[str, np.ndarray] = {
            "pose": _check_pose(name, "/configs/pose", pose, (6,)),
            "B": _as(name, "/configs/B", B, (S, N, 3), g["B"].dtype),
            "t": _as(name, "/configs/t", t, (S,), np.float64),
        }
        given = {"valid": valid, "pose_std": pose_std, "temperature": temperature, "tcp": tcp}
        for key, value in given.items():
            where = f"/configs/{key}"
            if key not in self._optional:
                if value is not None:
                    raise DatasetError(f"{name}: {where}: not declared for this run "
                                       "(pass it in optional= when creating the writer)")
                continue
            tail, dt = self._optional_spec(key)
            if value is None:
                if key != "valid":
                    raise DatasetError(f"{name}: {where}: declared for this run but not given")
                value = np.ones(tail, dtype=bool)
            rows[key] = _as(name, where, value, tail, dt)
        for key, value in extra.items():
            if key not in self._extra:
                raise DatasetError(f"{name}: /configs/{key}: not declared "
                                   "(use add_config_dataset first)")
        for key, (tail, dt) in self._extra.items():
            if key not in extra:
                raise DatasetError(f"{name}: /configs/{key}: declared for this run but not given")
            rows[key] = _as(name, f"/configs/{key}", extra[key], tail, dt)
        finite = np.isfinite(rows["B"]).all(axis=(1, 2))
        ok = rows["valid"] if "valid" in rows else np.ones(S, dtype=bool)
        if (~finite & ok).any():
            s = int(np.flatnonzero(~finite & ok)[0])
            raise DatasetError(f"{name}: /configs/B: non-finite reading at sample {s} of "
                               f"configuration {self._n} must be marked invalid")
        n = self._n
        for key, row in rows.items():  # a crash in here leaves n_complete at n
            ds = g[key]
            if ds.shape[0] != n + 1:
                ds.resize(n + 1, axis=0)
            ds[n] = row
        f.attrs["n_complete"] = n + 1
        f.flush()
        self._n = n + 1
        return n

    def write_background(self, B: Any, t: Any) -> None:
        """Append one background capture: B (S', N, 3) tesla, t (S',) s."""
        f = self._file()
        name = self._name
        Bv = np.asarray(B)
        if Bv.ndim != 3 or Bv.shape[1:] != (self.N, 3) or Bv.shape[0] < 1:
            raise DatasetError(f"{name}: /background/B: capture has shape {Bv.shape}, "
                               f"expected (S, {self.N}, 3)")
        Sb = Bv.shape[0]
        if "background" not in f:
            g = f.create_group("background")
            _per_config(g, "B", (Sb, self.N, 3), f["configs/B"].dtype)
            _per_config(g, "t", (Sb,), np.float64)
            g.attrs["n_complete"] = 0
        g = f["background"]
        if g["B"].shape[1] != Sb:
            raise DatasetError(f"{name}: /background/B: capture has {Sb} samples, earlier "
                               f"captures {g['B'].shape[1]}")
        Bv = _as(name, "/background/B", Bv, (Sb, self.N, 3), g["B"].dtype)
        tv = _as(name, "/background/t", t, (Sb,), np.float64)
        if not np.isfinite(Bv).all():
            raise DatasetError(f"{name}: /background/B: capture contains non-finite readings")
        k = int(g.attrs.get("n_complete", g["B"].shape[0]))
        for key, row in (("B", Bv), ("t", tv)):
            g[key].resize(k + 1, axis=0)
            g[key][k] = row
        g.attrs["n_complete"] = k + 1
        f.flush()

    def write_stream(self, B: Any, t: Any, pose: Any = None, pose_t: Any = None) -> None:
        """Write (or replace) the continuous recording: B (F, N, 3), t (F,), pose (G, 6),
        pose_t (G,). The group is built aside and moved into place, so it is never half there."""
        f = self._file()
        name = self._name
        Bv = np.asarray(B)
        if Bv.ndim != 3 or Bv.shape[1:] != (self.N, 3):
            raise DatasetError(f"{name}: /stream/B: has shape {Bv.shape}, expected (F, {self.N}, 3)")
        F = Bv.shape[0]
        Bv = _as(name, "/stream/B", Bv, Bv.shape, f["configs/B"].dtype)
        tv = _as(name, "/stream/t", t, (F,), np.float64)
        if not np.isfinite(Bv).all():
            raise DatasetError(f"{name}: /stream/B: contains non-finite readings")
        if (pose is None) != (pose_t is None):
            raise DatasetError(f"{name}: /stream/pose: pose and pose_t go together")
        if pose is not None:
            pv = np.asarray(pose, dtype=np.float64)
            if pv.ndim != 2 or pv.shape[1] != 6:
                raise DatasetError(f"{name}: /stream/pose: has shape {pv.shape}, expected (G, 6)")
            pv = _check_pose(name, "/stream/pose", pv, pv.shape)
            ptv = _as(name, "/stream/pose_t", pose_t, (pv.shape[0],), np.float64)
        if _STREAM_TMP in f:
            del f[_STREAM_TMP]
        g = f.create_group(_STREAM_TMP)
        g.create_dataset("B", data=Bv)
        g.create_dataset("t", data=tv)
        if pose is not None:
            g.create_dataset("pose", data=pv)
            g.create_dataset("pose_t", data=ptv)
        f.flush()
        if "stream" in f:
            del f["stream"]
        f.move(_STREAM_TMP, "stream")
        f.flush()

    def set_attr(self, key: str, value: Any) -> None:
        """Set a root attribute (not ``schema`` or ``n_complete``)."""
        f = self._file()
        if key in ("schema",) + _BOOKKEEPING_ATTRS:
            raise DatasetError(f"{self._name}: /@{key}: set by the writer")
        if key == "source" and value not in SOURCES:
            raise DatasetError(f"{self._name}: /@source: {value!r} is not one of {', '.join(SOURCES)}")
        f.attrs[key] = _attr_value(self._name, "/", key, value)
        f.flush()

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.flush()
            finally:
                self._f.close()
                self._f = None

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def _close(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)


def _array_diffs(a: SensorArray, b: SensorArray) -> list[str]:
    d = []
    if a.positions.shape != b.positions.shape or not np.allclose(a.positions, b.positions,
                                                                 rtol=0, atol=1e-12):
        d.append("positions")
    elif not np.allclose(a.rotation_stack, b.rotation_stack, rtol=0, atol=1e-12):
        d.append("rotations")
    if a.grid_shape != b.grid_shape:
        d.append("grid_shape")
    if a.sensor_model != b.sensor_model:
        d.append("sensor_model")
    for key in ("full_scale_T", "lsb_T"):
        if not _close(getattr(a, key), getattr(b, key)):
            d.append(key)
    return d


def _magnet_diffs(a: MagnetSpec, b: MagnetSpec) -> list[str]:
    d = [k for k in ("shape", "count", "grade") if getattr(a, k) != getattr(b, k)]
    if a.shape != "dipole":
        d += [k for k in ("outer_diameter_m", "inner_diameter_m", "length_m")
              if not _close(getattr(a, k), getattr(b, k))]
    if not _close(a.remanence_T, b.remanence_T):
        d.append("remanence_T")
    try:
        if not _close(a.nominal_moment_Am2, b.nominal_moment_Am2):
            d.append("moment_Am2")
    except ValueError:
        d.append("moment_Am2")
    return d


def write_dataset(path: Any, ds: Dataset, *, overwrite: bool = False) -> None:
    """Write a whole dataset at once, atomically (temp file in the same folder, then rename).

    The file is validated before it replaces anything, so an invalid dataset never lands at
    ``path``; :class:`DatasetError` then. An existing file is refused unless ``overwrite``.
    ``schema`` is always written as :data:`SCHEMA`; ``created`` is kept from ``ds.attrs`` or
    set to now; ``source`` must be in ``ds.attrs``.
    """
    name = _fmt(path)
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise DatasetError(f"{name}: /: file exists; refusing to overwrite it (overwrite=True)")
    attrs = {k: v for k, v in (ds.attrs or {}).items() if k not in ("schema",) + _BOOKKEEPING_ATTRS}
    if attrs.get("source") not in SOURCES:
        raise DatasetError(f"{name}: /@source: {attrs.get('source')!r} is not one of {', '.join(SOURCES)}")
    attrs["created"] = str(attrs.get("created") or _now_iso())
    B = np.asarray(ds.B)
    if B.ndim != 4:
        raise DatasetError(f"{name}: /configs/B: has shape {B.shape}, expected (C, S, N, 3)")
    if B.dtype.kind != "f":
        B = B.astype(np.float64)
    C = B.shape[0]
    tmp = _temp_beside(path)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = SCHEMA
            for k, v in attrs.items():
                if v is not None:
                    f.attrs[k] = _attr_value(name, "/", k, v)
            f.attrs["n_complete"] = C
            _write_array(f.create_group("array"), ds.array)
            _write_magnet(name, f.create_group("magnet"), ds.magnet)
            g = f.create_group("configs")

            def put(grp: h5py.Group, key: str, value: Any, dtype: Any) -> None:
                arr = np.asarray(value, dtype=dtype)
                if arr.ndim >= 1:
                    _per_config(grp, key, arr.shape[1:], arr.dtype, data=arr)
                else:
                    grp.create_dataset(key, data=arr)

            put(g, "pose", ds.pose, np.float64)
            put(g, "B", B, B.dtype)
            put(g, "t", ds.t, np.float64)
            for key, dt in (("valid", bool), ("pose_std", np.float64),
                            ("temperature", np.float64), ("tcp", np.float64)):
                if getattr(ds, key) is not None:
                    put(g, key, getattr(ds, key), dt)
            for key, value in (ds.extras or {}).items():
                if key in _STANDARD_CONFIG or "/" in key:
                    raise DatasetError(f"{name}: /configs/{key}: extra name is taken or not allowed")
                arr = np.asarray(value)
                if arr.ndim >= 1 and arr.shape[0] == C:
                    put(g, key, arr, arr.dtype)
                else:
                    g.create_dataset(key, data=arr)
            if ds.background_B is not None or ds.background_t is not None:
                bg = f.create_group("background")
                if ds.background_B is not None:
                    bB = np.asarray(ds.background_B)
                    put(bg, "B", bB, bB.dtype if bB.dtype.kind == "f" else np.float64)
                if ds.background_t is not None:
                    put(bg, "t", ds.background_t, np.float64)
            if ds.stream is not None:
                st = f.create_group("stream")
                for key, value in ds.stream.items():
                    arr = np.asarray(value)
                    st.create_dataset(key, data=arr if key == "B" and arr.dtype.kind == "f"
                                      else arr.astype(np.float64))
        with h5py.File(tmp, "r") as f:
            problems = _inspect(tmp, f, warn=False, name=name).problems
        if problems:
            raise DatasetError(problems[0], problems)
        _publish(tmp, path, overwrite=overwrite)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, DatasetError) or not isinstance(e, Exception):
            raise
        raise DatasetError(f"{name}: /: cannot write dataset ({type(e).__name__}: {e})") from e
