"""Writing calibration datasets (``pirnet-calib/1``): configuration by configuration, resumably
(:class:`DatasetWriter`), or a whole :class:`~calib.data.dataset.Dataset` at once
(:func:`write_dataset`). The datasets written are those of :data:`calib.data.schema.LAYOUT`.

Crash safety: every per-configuration dataset is resizable along C and chunked one
configuration per chunk. The root attribute ``n_complete`` counts configurations whose
datasets are *all* written; it is updated and the file flushed after each configuration.
Rows beyond ``n_complete`` (a crash in the middle of an append) are ignored by the reader
and truncated by a resuming writer. ``/background`` carries its own ``n_complete``. A new
file is built beside its name and published atomically (:mod:`calib.data.files`).

``whole=True`` (``calib simulate``, a live recording) publishes instead the finished file
only: it is written as a temporary file beside its name and published when the writer is
done (:meth:`DatasetWriter.publish`, or leaving its ``with`` block without an exception);
closed otherwise, it is removed. An interrupted run then leaves nothing, never a cut file.
Every write is a :func:`calib.interrupts.critical` section: a Ctrl-C is raised between two
configurations, never inside h5py.

This module holds the two writers; the groups they write (a new file's start, a whole
dataset's groups, a background capture, the stream) and the checks of the values given are
in :mod:`calib.data.write_parts`.
"""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from datetime import UTC, datetime
from typing import Any

import h5py
import numpy as np

from calib.data.dataset import (
    Dataset,
    DatasetError,
    IncompleteDataWarning,
    load_open,
    open_checked,
    path_name,
)
from calib.data.files import OutputError, atomic_path, publish, temp_beside
from calib.data.schema import (
    CONFIG,
    CONFIG_NAMES,
    N_COMPLETE,
    OPTIONAL_CONFIG,
    SOURCES,
    STREAM_TMP,
    Entry,
    entry,
    numpy_dtype,
    shape_text,
    sizes_of,
    unmarked_nonfinite,
)
from calib.data.validate import inspect_file
from calib.data.write_parts import (
    BACKGROUND,
    append_background,
    attr_to_store,
    check_pose,
    checked_array,
    per_config,
    put_stream,
    set_attrs,
    start_file,
    write_whole,
)
from calib.interrupts import critical
from pirnet.geometry import MagnetSpec, SensorArray


def _now_iso() -> str:
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _refuse_existing(path: str) -> DatasetError:
    return DatasetError(f"{path}: /: file exists; refusing to overwrite it")


def _close(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)


def _same_values(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(np.asarray(a), np.asarray(b))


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
    if a.labels != b.labels:
        d.append("labels")
    d += [k for k in ("full_scale_T", "lsb_T") if not _close(getattr(a, k), getattr(b, k))]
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


class DatasetWriter:
    """Appends configuration by configuration; each append is flushed to disk so a crash
    loses at most the configuration in progress; a run can be resumed.

    ``optional`` names the optional per-configuration datasets this run records (a subset of
    ``valid``, ``pose_std``, ``temperature``, ``tcp``); project-specific per-configuration
    datasets are declared with :meth:`add_config_dataset` before the first append. A declared
    dataset must then be given to every :meth:`append` (``valid`` defaults to all True).

    ``survey = (rms_m, count)``: the scatter of the sensor survey the array's positions were
    reduced from (``/array/survey_rms_m``, ``/array/survey_count``).

    ``resume=True`` reopens an existing file (or creates it when absent), checks that array,
    magnet, survey, source and ``n_samples`` match, truncates rows of an interrupted configuration and
    continues at :attr:`n_written`; the file's optional datasets are used whatever
    ``optional`` says, but asking for one the file lacks is refused. ``resume=False`` on an
    existing file is refused unless ``overwrite=True``.

    ``whole=True``: the file is written as a temporary file and published whole (see the
    module); not with ``resume``.
    """

    def __init__(self, path: Any, *, array: SensorArray, magnet: MagnetSpec, n_samples: int,
                 source: str, attrs: dict | None = None, resume: bool = False,
                 dtype: Any = np.float32, optional: set[str] | frozenset = frozenset(),
                 overwrite: bool = False, survey: tuple[Any, Any] | None = None,
                 whole: bool = False) -> None:
        self.path = path_name(path)
        self._name = self.path
        self._f: h5py.File | None = None
        self._tmp: str | None = None  # whole: the temporary file, until published
        self._overwrite = overwrite
        if whole and resume:
            raise ValueError("DatasetWriter: a file published whole cannot be resumed")
        if not isinstance(array, SensorArray):
            raise TypeError("array must be a SensorArray")
        if not isinstance(magnet, MagnetSpec):
            raise TypeError("magnet must be a MagnetSpec")
        if source not in SOURCES:
            raise DatasetError(f"{self._name}: /@source: {source!r} is not one of {', '.join(SOURCES)}")
        if int(n_samples) < 1:
            raise DatasetError(f"{self._name}: /configs/B: n_samples must be >= 1, got {n_samples}")
        unknown = set(optional) - set(OPTIONAL_CONFIG)
        if unknown:
            raise DatasetError(f"{self._name}: /configs: unknown optional dataset(s) {sorted(unknown)}; "
                               f"allowed {list(OPTIONAL_CONFIG)} (declare others with add_config_dataset)")
        attrs = dict(attrs or {})
        for key in ("schema", "source", N_COMPLETE):
            if key in attrs:
                raise DatasetError(f"{self._name}: /@{key}: set by the writer, not through attrs")
        self.array, self.magnet, self.S = array, magnet, int(n_samples)
        self.survey = survey
        self.N = array.n
        self._extra: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        exists = os.path.exists(self.path)
        with critical():
            if resume and exists:
                self._resume(source, set(optional), attrs)
            else:
                if exists and not overwrite:
                    raise DatasetError(f"{self._name}: /: file exists; refusing to overwrite it "
                                       "(--resume continues the run, --overwrite replaces it)")
                if whole:
                    self._create_whole(source, set(optional), attrs, np.dtype(dtype))
                else:
                    self._create(source, set(optional), attrs, np.dtype(dtype), overwrite=exists)

    # setup -----------------------------------------------------------------------------
    def _tail(self, e: Entry) -> tuple[int, ...]:
        return sizes_of(e.tail, S=self.S, N=self.N)

    def _create(self, source: str, optional: set[str], attrs: dict, dtype: np.dtype,
                *, overwrite: bool) -> None:
        if dtype.kind != "f":
            raise DatasetError(f"{self._name}: /configs/B: dtype must be floating-point, got {dtype}")
        root = {"created": str(attrs.pop("created", None) or _now_iso()), "source": source, **attrs}
        try:
            with atomic_path(self.path, overwrite=overwrite) as tmp:
                with h5py.File(tmp, "w") as f:
                    g = start_file(self._name, f, self.array, self.magnet, root, 0, self.survey)
                    for e in CONFIG:
                        if e.required or e.name in optional:
                            per_config(g, e.name, self._tail(e), numpy_dtype(e, dtype))
        except OutputError:
            raise _refuse_existing(self.path) from None
        self._f = h5py.File(self.path, "r+")
        self._optional = set(optional)
        self._n = 0

    def _create_whole(self, source: str, optional: set[str], attrs: dict, dtype: np.dtype) -> None:
        if dtype.kind != "f":
            raise DatasetError(f"{self._name}: /configs/B: dtype must be floating-point, got {dtype}")
        root = {"created": str(attrs.pop("created", None) or _now_iso()), "source": source, **attrs}
        self._tmp = temp_beside(self.path)
        try:
            f = h5py.File(self._tmp, "w")
            g = start_file(self._name, f, self.array, self.magnet, root, 0, self.survey)
            for e in CONFIG:
                if e.required or e.name in optional:
                    per_config(g, e.name, self._tail(e), numpy_dtype(e, dtype))
        except BaseException:
            os.unlink(self._tmp)
            self._tmp = None
            raise
        self._f = f
        self._optional = set(optional)
        self._n = 0

    def publish(self) -> None:
        """A whole file's end: close it and move it into place (refused, and the file
        removed, when its name has been taken meanwhile without ``overwrite``)."""
        if self._tmp is None:
            raise DatasetError(f"{self._name}: /: not a file published whole, or published already")
        with critical():
            f = self._file()
            f.flush()
            f.close()
            self._f = None
            tmp, self._tmp = self._tmp, None
            try:
                publish(tmp, self.path, overwrite=self._overwrite)
            except OutputError:
                raise _refuse_existing(self.path) from None
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)

    def _check_resumable(self, ds: Dataset, source: str) -> None:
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
        given = (None, None) if self.survey is None else self.survey
        if not all(_same_values(a, b) for a, b in zip((ds.survey_rms_m, ds.survey_count), given)):
            raise DatasetError(f"{name}: /array/survey_rms_m: does not match the sensor survey of "
                               "this run; refusing to resume")
        if ds.attrs.get("source") != source:
            raise DatasetError(f"{name}: /@source: file says {ds.attrs.get('source')!r}, this "
                               f"run {source!r}; refusing to resume")

    def _truncate_configs(self, g: h5py.Group, C: int) -> None:
        """Drop rows beyond the C complete configurations; learn the file's extra datasets."""
        longest = C
        for key in g:
            obj = g[key]
            if isinstance(obj, h5py.Dataset) and obj.ndim >= 1 and obj.maxshape[0] is None:
                longest = max(longest, obj.shape[0])
                if key not in CONFIG_NAMES:
                    self._extra[key] = (tuple(obj.shape[1:]), obj.dtype)
                if obj.shape[0] > C:
                    obj.resize(C, axis=0)
        if longest > C:
            warnings.warn(f"{self._name}: /configs: discarded {longest - C} incomplete "
                          f"configuration(s) after n_complete = {C}", IncompleteDataWarning,
                          stacklevel=4)

    def _truncate_background(self, bg: h5py.Group, K: int) -> None:
        for e in BACKGROUND:
            obj = bg.get(e.name)
            if obj is not None and obj.maxshape[0] is None and obj.shape[0] > K:
                obj.resize(K, axis=0)
                warnings.warn(f"{self._name}: {e.path}: discarded an incomplete "
                              f"capture after n_complete = {K}", IncompleteDataWarning,
                              stacklevel=4)
        if N_COMPLETE in bg.attrs:
            bg.attrs[N_COMPLETE] = K

    def _resume(self, source: str, optional: set[str], attrs: dict) -> None:
        f = open_checked(self.path, "r+")
        try:
            ds = load_open(self._name, f, warn=False)
            self._check_resumable(ds, source)
            g = f["configs"]
            have = {k for k in OPTIONAL_CONFIG if k in g}
            missing = optional - have
            if missing:
                raise DatasetError(f"{self._name}: /configs/{sorted(missing)[0]}: not in the file; an "
                                   "optional dataset cannot be added to a run in progress")
            C = ds.n_configs
            self._truncate_configs(g, C)
            if "background" in f:
                K = ds.background_B.shape[0] if ds.background_B is not None else 0
                self._truncate_background(f["background"], K)
            if STREAM_TMP in f:
                del f[STREAM_TMP]
            f.attrs[N_COMPLETE] = C
            attrs.pop("created", None)
            set_attrs(self._name, f, "/", attrs)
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
        if not name or "/" in name or name in CONFIG_NAMES or name in f["configs"]:
            raise DatasetError(f"{self._name}: {where}: name is taken or not allowed")
        if self._n:
            raise DatasetError(f"{self._name}: {where}: declare extra datasets before the first "
                               "configuration is appended")
        tail = tuple(int(x) for x in shape_tail)
        with critical():
            per_config(f["configs"], name, tail, np.dtype(dtype))
            self._extra[name] = (tail, np.dtype(dtype))
            f.flush()

    def _rows(self, given: dict[str, Any], extra: dict[str, Any]) -> dict[str, np.ndarray]:
        """One configuration's rows, checked: the table's datasets, then the extra ones."""
        name, g = self._name, self._file()["configs"]
        rows: dict[str, np.ndarray] = {}
        for e in CONFIG:
            value = given[e.name]
            if not e.required and e.name not in self._optional:
                if value is not None:
                    raise DatasetError(f"{name}: {e.path}: not declared for this run "
                                       "(pass it in optional= when creating the writer)")
                continue
            tail = self._tail(e)
            if value is None and not e.required:
                if e.name != "valid":
                    raise DatasetError(f"{name}: {e.path}: declared for this run but not given")
                value = np.ones(tail, dtype=bool)
            if e.name == "pose":
                rows[e.name] = check_pose(name, e.path, value, tail)
            else:
                rows[e.name] = checked_array(name, e.path, value, tail, numpy_dtype(e, g["B"].dtype))
        for key in extra:
            if key not in self._extra:
                raise DatasetError(f"{name}: /configs/{key}: not declared "
                                   "(use add_config_dataset first)")
        for key, (tail, dt) in self._extra.items():
            if key not in extra:
                raise DatasetError(f"{name}: /configs/{key}: declared for this run but not given")
            rows[key] = checked_array(name, f"/configs/{key}", extra[key], tail, dt)
        return rows

    def append(self, pose: Any, B: Any, t: Any, *, valid: Any = None, pose_std: Any = None,
               temperature: Any = None, tcp: Any = None, **extra: Any) -> int:
        """Write one configuration; returns its index. B is (S, N, 3) tesla, t is (S,) s."""
        f = self._file()
        rows = self._rows({"pose": pose, "B": B, "t": t, "valid": valid, "pose_std": pose_std,
                           "temperature": temperature, "tcp": tcp}, extra)
        unmarked = unmarked_nonfinite(rows["B"], rows.get("valid"))
        if unmarked.any():
            s = int(np.flatnonzero(unmarked)[0])
            raise DatasetError(f"{self._name}: /configs/B: non-finite reading at sample {s} of "
                               f"configuration {self._n} must be marked invalid")
        n = self._n
        g = f["configs"]
        with critical():  # a Ctrl-C waits for the configuration to be whole
            for key, row in rows.items():  # a crash in here leaves n_complete at n
                ds = g[key]
                if ds.shape[0] != n + 1:
                    ds.resize(n + 1, axis=0)
                ds[n] = row
            self._sync(f)  # the rows on disk before the count that says they are whole (a power cut)
            f.attrs[N_COMPLETE] = n + 1
            self._sync(f)
            self._n = n + 1
        return n

    def write_background(self, B: Any, t: Any) -> None:
        """Append one background capture: B (S', N, 3) tesla, t (S',) s."""
        with critical():
            append_background(self._file(), self._name, self.N, B, t)

    def write_stream(self, B: Any, t: Any, pose: Any = None, pose_t: Any = None) -> None:
        """Write (or replace) the continuous recording: B (F, N, 3), t (F,), pose (G, 6),
        pose_t (G,). The group is built aside and moved into place, so it is never half there."""
        with critical():
            put_stream(self._file(), self._name, self.N, B, t, pose, pose_t)

    def set_attr(self, key: str, value: Any) -> None:
        """Set a root attribute (not ``schema`` or ``n_complete``)."""
        f = self._file()
        if key in ("schema", N_COMPLETE):
            raise DatasetError(f"{self._name}: /@{key}: set by the writer")
        if key == "source" and value not in SOURCES:
            raise DatasetError(f"{self._name}: /@source: {value!r} is not one of {', '.join(SOURCES)}")
        with critical():
            f.attrs[key] = attr_to_store(self._name, "/", key, value)
            f.flush()

    def close(self) -> None:
        """Close the file (a whole file not published is removed)."""
        with critical():
            if self._f is not None:
                try:
                    self._f.flush()
                finally:
                    self._f.close()
                    self._f = None
            if self._tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(self._tmp)
                self._tmp = None

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, kind: Any, *exc: Any) -> None:
        if kind is None and self._tmp is not None:
            self.publish()
        self.close()

    def _sync(self, f) -> None:
        """Flushed, and on disk for a resumable file (a whole-file temp is synced when published)."""
        f.flush()
        if self._tmp is None:
            os.fsync(f.id.get_vfd_handle())

    def __del__(self) -> None:
        try:
            self.close()
        except BaseException:  # a Ctrl-C held by close()'s critical section: never "Exception ignored"
            pass


def write_dataset(path: Any, ds: Dataset, *, overwrite: bool = False) -> None:
    """Write a whole dataset at once, atomically (temp file in the same folder, then rename).

    The file is validated before it replaces anything, so an invalid dataset never lands at
    ``path``; :class:`DatasetError` then. An existing file is refused unless ``overwrite``.
    ``schema`` is always written as :data:`~calib.data.schema.SCHEMA`; ``created`` is kept
    from ``ds.attrs`` or set to now; ``source`` must be in ``ds.attrs``.
    """
    name = path_name(path)
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise DatasetError(f"{name}: file exists; refusing to overwrite it (--overwrite replaces it)")
    attrs = {k: v for k, v in (ds.attrs or {}).items() if k not in ("schema", N_COMPLETE)}
    if attrs.get("source") not in SOURCES:
        raise DatasetError(f"{name}: /@source: {attrs.get('source')!r} is not one of {', '.join(SOURCES)}")
    attrs["created"] = str(attrs.get("created") or _now_iso())
    B = np.asarray(ds.B)
    if B.ndim != 4:
        raise DatasetError(f"{name}: /configs/B: has shape {B.shape}, expected "
                           f"{shape_text(entry('/configs/B').shape)}")
    if B.dtype.kind != "f":
        B = B.astype(np.float64)
    try:
        with atomic_path(path, overwrite=overwrite) as tmp:
            with h5py.File(tmp, "w") as f:
                write_whole(name, f, ds, attrs, B)
            with h5py.File(tmp, "r") as f:
                problems = inspect_file(name, f).problems
            if problems:
                raise DatasetError(problems[0], problems)
    except OutputError:
        raise _refuse_existing(path) from None
    except DatasetError:
        raise
    except Exception as e:
        raise DatasetError(f"{name}: /: cannot write dataset ({type(e).__name__}: {e})") from e
