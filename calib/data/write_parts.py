"""The pieces of a ``pirnet-calib/1`` file as the writers of :mod:`calib.data.writer` write them.

* a new file's start: the root attributes, ``/array`` (with the sensor survey's scatter) and
  ``/magnet`` (:func:`start_file`); resizable per-configuration datasets, one row per chunk
  (:func:`per_config`); every group of a whole :class:`~calib.data.dataset.Dataset`
  (:func:`write_whole`);
* one background capture appended to ``/background`` (:func:`append_background`) and the
  continuous recording put in place at ``/stream`` (:func:`put_stream`), each with its own
  ``n_complete`` or built aside, so that neither is ever half there;
* the checks of the values given (:func:`checked_array`, :func:`check_pose`), with one-line
  :class:`~calib.data.dataset.DatasetError` messages. Shapes come from
  :data:`calib.data.schema.LAYOUT`.
"""

from __future__ import annotations

from typing import Any

import h5py
import numpy as np

from calib.data.check_setup import survey_problem
from calib.data.dataset import Dataset, DatasetError
from calib.data.schema import (
    AXIS_TOL,
    CONFIG,
    CONFIG_NAMES,
    MAGNET_ATTRS,
    N_COMPLETE,
    SCHEMA,
    STREAM_TMP,
    Entry,
    axis_errors,
    entries,
    entry,
    numpy_dtype,
    shape_text,
    sizes_of,
)
from pirnet.geometry import MagnetSpec, SensorArray

BACKGROUND = entries("background", "dataset")
_STREAM = {e.name: e for e in entries("stream", "dataset")}


def attr_to_store(name: str, where: str, key: str, value: Any) -> Any:
    """``value`` as HDF5 stores an attribute (a list or tuple as an array); DatasetError for a type it cannot store."""
    if isinstance(value, (str, bool, int, float, np.generic, np.ndarray, bytes)):
        return value
    if isinstance(value, (list, tuple)):
        return np.asarray(value)
    raise DatasetError(f"{name}: {where}@{key}: cannot store a {type(value).__name__} as an attribute")


def set_attrs(name: str, obj: Any, where: str, attrs: dict) -> None:
    """Set the attributes ``attrs`` of ``obj`` (at ``where``), leaving out those that are None."""
    for k, v in attrs.items():
        if v is not None:
            obj.attrs[k] = attr_to_store(name, where, k, v)


def _write_array(grp: h5py.Group, array: SensorArray) -> None:
    grp.create_dataset("positions", data=np.asarray(array.positions, dtype=np.float64))
    if array.rotations is not None:
        grp.create_dataset("rotations", data=np.asarray(array.rotations, dtype=np.float64))
    if array.grid_shape is not None:
        grp.attrs["grid_shape"] = np.asarray(array.grid_shape, dtype=np.int64)
    if array.sensor_model is not None:
        grp.attrs["sensor_model"] = str(array.sensor_model)
    if array.labels is not None:
        grp.create_dataset("labels", data=np.array(array.labels, dtype=object),
                           dtype=h5py.string_dtype())
    for key in ("full_scale_T", "lsb_T"):
        v = getattr(array, key)
        if v is not None:
            grp.attrs[key] = float(v)


def _write_survey(name: str, grp: h5py.Group, survey: tuple[Any, Any] | None) -> None:
    """/array/survey_rms_m and /array/survey_count (both or neither), checked."""
    if survey is None or all(x is None for x in survey):
        return
    if any(x is None for x in survey):
        raise DatasetError(f"{name}: /array/survey_rms_m: survey_rms_m and survey_count go together")
    N = grp["positions"].shape[0]
    rms = checked_array(name, "/array/survey_rms_m", survey[0], (N,), np.float64)
    count = np.asarray(survey[1])
    if count.dtype.kind not in "iu":
        raise DatasetError(f"{name}: /array/survey_count: must be integers, got {count.dtype}")
    count = checked_array(name, "/array/survey_count", count, (N,), np.int64)
    problem = survey_problem(rms, count)
    if problem:
        raise DatasetError(f"{name}: {problem[0]}: {problem[1]}")
    grp.create_dataset("survey_rms_m", data=rms)
    grp.create_dataset("survey_count", data=count)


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
    set_attrs(name, grp, "/magnet", {k: v for k, v in (magnet.extras or {}).items()
                                      if k not in MAGNET_ATTRS})


def start_file(name: str, f: h5py.File, array: SensorArray, magnet: MagnetSpec,
                attrs: dict, n_complete: int, survey: tuple[Any, Any] | None = None) -> h5py.Group:
    """Root attributes, /array (with the sensor survey's scatter, ``(rms_m, count)``) and
    /magnet of a new file; returns the empty /configs."""
    f.attrs["schema"] = SCHEMA
    set_attrs(name, f, "/", attrs)
    f.attrs[N_COMPLETE] = n_complete
    _write_array(f.create_group("array"), array)
    _write_survey(name, f["array"], survey)
    _write_magnet(name, f.create_group("magnet"), magnet)
    return f.create_group("configs")


def per_config(grp: h5py.Group, key: str, tail: tuple[int, ...], dtype: Any,
                data: np.ndarray | None = None) -> h5py.Dataset:
    """A dataset resizable along its first axis, one row (configuration) per chunk."""
    tail = tuple(int(x) for x in tail)
    shape = (0,) + tail if data is None else data.shape
    chunks = (1,) + tail if all(x > 0 for x in tail) else None
    return grp.create_dataset(key, shape=shape, maxshape=(None,) + tail, chunks=chunks or True,
                              dtype=dtype, data=data)


def _store_dtype(e: Entry, arr: np.ndarray) -> np.dtype:
    """The dtype entry ``e`` is stored with: a ``float`` one keeps a floating dtype."""
    return numpy_dtype(e, arr.dtype if arr.dtype.kind == "f" else np.float64)


def check_pose(name: str, where: str, pose: Any, shape: tuple[int, ...]) -> np.ndarray:
    """Poses of the given shape, finite, with unit axes within AXIS_TOL, as float64."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != shape:
        raise DatasetError(f"{name}: {where}: pose has shape {p.shape}, expected {shape}")
    rows = p.reshape(-1, 6)
    if not np.isfinite(rows).all():
        raise DatasetError(f"{name}: {where}: pose contains non-finite values")
    badi = axis_errors(rows)
    if badi.size:
        i = int(badi[0])
        raise DatasetError(f"{name}: {where}: axis {rows[i, 3:6].tolist()} has norm "
                           f"{np.linalg.norm(rows[i, 3:6]):.9g}, not 1 within {AXIS_TOL:g}")
    return p


def checked_array(name: str, where: str, value: Any, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """``value`` as an array of ``dtype`` and exactly ``shape``; DatasetError otherwise."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{name}: {where}: cannot convert to {np.dtype(dtype)} ({e})") from None
    if arr.shape != shape:
        raise DatasetError(f"{name}: {where}: got shape {arr.shape}, expected {shape}")
    return arr



def write_whole(name: str, f: h5py.File, ds: Dataset, attrs: dict, B: np.ndarray) -> None:
    """Every group of ``ds`` into the new file ``f`` (B already floating-point)."""
    C = B.shape[0]
    g = start_file(name, f, ds.array, ds.magnet, attrs, C, (ds.survey_rms_m, ds.survey_count))

    def put(grp: h5py.Group, key: str, arr: np.ndarray) -> None:
        if arr.ndim >= 1:
            per_config(grp, key, arr.shape[1:], arr.dtype, data=arr)
        else:
            grp.create_dataset(key, data=arr)

    for e in CONFIG:
        value = B if e.name == "B" else getattr(ds, e.name)
        if value is not None:
            value = np.asarray(value)
            put(g, e.name, value.astype(_store_dtype(e, value), copy=False))
    for key, value in (ds.extras or {}).items():
        if key in CONFIG_NAMES or "/" in key:
            raise DatasetError(f"{name}: /configs/{key}: extra name is taken or not allowed")
        arr = np.asarray(value)
        if arr.ndim >= 1 and arr.shape[0] == C:
            put(g, key, arr)
        else:
            g.create_dataset(key, data=arr)
    given = {"B": ds.background_B, "t": ds.background_t}
    if any(v is not None for v in given.values()):
        bg = f.create_group("background")
        for e in BACKGROUND:
            if given[e.name] is not None:
                value = np.asarray(given[e.name])
                put(bg, e.name, value.astype(_store_dtype(e, value), copy=False))
    if ds.stream is not None:
        st = f.create_group("stream")
        for key, value in ds.stream.items():
            arr = np.asarray(value)
            dt = _store_dtype(_STREAM[key], arr) if key in _STREAM else np.float64
            st.create_dataset(key, data=arr.astype(dt, copy=False))


def append_background(f: h5py.File, name: str, N: int, B: Any, t: Any) -> None:
    """Append one background capture to the open file ``f`` (named ``name``, ``N`` sensors):
    B (S', N, 3) tesla, t (S',) s; ``/background`` is created with the first one."""
    eB = entry("/background/B")
    Bv = np.asarray(B)
    if Bv.ndim != 3 or Bv.shape != sizes_of(eB.tail, S=Bv.shape[0], N=N) or Bv.shape[0] < 1:
        raise DatasetError(f"{name}: /background/B: capture has shape {Bv.shape}, "
                           f"expected {shape_text(eB.tail, N=N)}")
    Sb = Bv.shape[0]
    if "background" not in f:
        g = f.create_group("background")
        for e in BACKGROUND:
            per_config(g, e.name, sizes_of(e.tail, S=Sb, N=N),
                       numpy_dtype(e, f["configs/B"].dtype))
        g.attrs[N_COMPLETE] = 0
    g = f["background"]
    if g["B"].shape[1] != Sb:
        raise DatasetError(f"{name}: /background/B: capture has {Sb} samples, earlier "
                           f"captures {g['B'].shape[1]}")
    given = {"B": Bv, "t": t}
    rows = {e.name: checked_array(name, e.path, given[e.name], sizes_of(e.tail, S=Sb, N=N),
                                  numpy_dtype(e, g["B"].dtype)) for e in BACKGROUND}
    if not np.isfinite(rows["B"]).all():
        raise DatasetError(f"{name}: /background/B: capture contains non-finite readings")
    k = int(g.attrs.get(N_COMPLETE, g["B"].shape[0]))
    for key, row in rows.items():
        g[key].resize(k + 1, axis=0)
        g[key][k] = row
    g.attrs[N_COMPLETE] = k + 1
    f.flush()


def put_stream(f: h5py.File, name: str, N: int, B: Any, t: Any, pose: Any = None,
               pose_t: Any = None) -> None:
    """Write (or replace) the continuous recording of the open file ``f`` (named ``name``,
    ``N`` sensors): B (F, N, 3), t (F,), pose (G, 6), pose_t (G,). The group is built aside
    and moved into place, so it is never half there."""
    eB, ep = _STREAM["B"], _STREAM["pose"]
    Bv = np.asarray(B)
    if Bv.ndim != 3 or Bv.shape[1:] != sizes_of(eB.tail, N=N):
        raise DatasetError(f"{name}: /stream/B: has shape {Bv.shape}, expected {shape_text(eB.shape, N=N)}")
    F = Bv.shape[0]
    rows = {"B": checked_array(name, "/stream/B", Bv, Bv.shape, f["configs/B"].dtype),
            "t": checked_array(name, "/stream/t", t, (F,), numpy_dtype(_STREAM["t"]))}
    if not np.isfinite(rows["B"]).all():
        raise DatasetError(f"{name}: /stream/B: contains non-finite readings")
    if (pose is None) != (pose_t is None):
        raise DatasetError(f"{name}: /stream/pose: pose and pose_t go together")
    if pose is not None:
        pv = np.asarray(pose, dtype=np.float64)
        if pv.ndim != 2 or pv.shape[1:] != sizes_of(ep.tail):
            raise DatasetError(f"{name}: /stream/pose: has shape {pv.shape}, expected {shape_text(ep.shape)}")
        rows["pose"] = check_pose(name, "/stream/pose", pv, pv.shape)
        rows["pose_t"] = checked_array(name, "/stream/pose_t", pose_t, (pv.shape[0],),
                                       numpy_dtype(_STREAM["pose_t"]))
    if STREAM_TMP in f:
        del f[STREAM_TMP]
    g = f.create_group(STREAM_TMP)
    for key, row in rows.items():
        g.create_dataset(key, data=row)
    f.flush()
    if "stream" in f:
        del f["stream"]
    f.move(STREAM_TMP, "stream")
    f.flush()
