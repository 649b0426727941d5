"""Calibration datasets (``pirnet-calib/1``) in memory, and reading them from a file.

The format is declared in :mod:`calib.data.schema` (from ``shared/spec/dataset-format.md``);
reading is the boundary where files are checked, so everything behind it may trust a
:class:`Dataset`.

* :func:`read_dataset` loads a file into memory and refuses, with :class:`DatasetError`, any
  file that breaks a rule of the spec; :func:`validate_file` lists every problem found
  (the checks are in :mod:`calib.data.validate`).
* Writing is in :mod:`calib.data.writer`.

Problem messages are one line: ``<file as given>: <HDF5 path>: <what is wrong>``. An
attribute is named ``<object path>@<attribute>``, e.g. ``run.h5: /magnet@moment_Am2: ...``.

Rows beyond the root attribute ``n_complete`` (a crash in the middle of an append) are
ignored, with an :class:`IncompleteDataWarning`; a file without ``n_complete`` (written by
another tool) is read in full. ``/background`` carries its own ``n_complete`` the same way.
"""

from __future__ import annotations

import dataclasses
import os
import re
import warnings
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from calib.data.checking import hdf5_reason
from calib.data.files import hdf5_truncation
from calib.data.schema import CONFIG_NAMES
from calib.data.validate import inspect_file
from calib.errors import CalibError
from calib.messages import one_line
from pirnet.geometry import MagnetSpec, SensorArray


class DatasetError(CalibError):
    """A dataset file that cannot be used, or a write that would produce one.

    The message is one line naming the file path, the HDF5 path inside it and what is wrong,
    e.g. ``"run.h5: /configs/pose: 288 rows but /configs/B has 287 configurations"``.
    ``problems`` holds every problem found when more than one was (the message is the first).
    """

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        message = one_line(message)
        super().__init__(message)
        self.problems = list(problems) if problems else [message]


class IncompleteDataWarning(UserWarning):
    """Rows written after the last complete configuration (an interrupted run) were ignored."""


def path_name(path: Any) -> str:
    """The file as given, for messages."""
    return os.fspath(path) if isinstance(path, (str, os.PathLike)) else str(path)


@dataclass
class Dataset:
    """An in-memory, validated calibration dataset (see the spec for every field).

    ``pose``, ``B``, ``t``, ``valid``, ``pose_std``, ``temperature`` and ``tcp`` are the per-
    configuration datasets of :data:`calib.data.schema.CONFIG` (the optional ones None when
    the file has none); ``extras`` the project's own datasets in ``/configs``.
    ``survey_rms_m`` (N,) and ``survey_count`` (N,) describe a sensor survey reduced from
    repeated surveys (a tracker that re-surveys the sensors in every frame): the RMS 3-D
    distance of each sensor's surveys from the position kept, and how many there were
    (``/array/survey_rms_m``, ``/array/survey_count``; None when the file has none).
    """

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
    survey_rms_m: np.ndarray | None = None
    survey_count: np.ndarray | None = None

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
        C = self.n_configs
        rows = {k: None if getattr(self, k) is None else np.asarray(getattr(self, k))[c]
                for k in CONFIG_NAMES}
        extras = {k: (np.asarray(v)[c] if np.ndim(v) >= 1 and np.shape(v)[0] == C else v)
                  for k, v in self.extras.items()}
        attrs = dict(self.attrs)
        attrs["configs_taken"] = c.tolist()  # provenance: which of the file's configurations
        return dataclasses.replace(self, attrs=attrs, extras=extras, **rows)

    def valid_mask(self) -> np.ndarray:
        """(C, S) bool: the readings that may be used (all True when ``valid`` is absent)."""
        if self.valid is None:
            return np.ones(self.B.shape[:2], dtype=bool)
        return np.asarray(self.valid, dtype=bool)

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


_LOCKED = re.compile(r"unable to lock file", re.I)
_ERRNO = re.compile(r"errno = (\d+)")

# A file cut short is an incomplete copy: a writer of ours that is stopped (Ctrl-C, killed)
# leaves the file as of its last flushed configuration (calib.data.writer flushes each one),
# which opens, validates and resumes; checked by killing writers at random moments.
TRUNCATED_ADVICE = ("an incomplete copy or download; copy it again from the original "
                    "(stopping calib collect or simulate, even killing it, leaves a readable "
                    "file, not a cut one; calib collect --resume continues a collection)")


def open_problem(name: str, path: Any, e: BaseException) -> str:
    """The one-line message for an existing HDF5 file that h5py cannot open (``e``): cut
    short, damaged, in use by a writer, or refused by the system; never HDF5's raw text."""
    size = os.path.getsize(path)
    reason = hdf5_reason(e) or one_line(e)
    cut = hdf5_truncation(reason)
    if cut:
        eof, stored = cut
        return f"{name}: truncated HDF5 file ({eof} of its {stored} bytes): {TRUNCATED_ADVICE}"
    if _LOCKED.search(reason):
        return (f"{name}: in use: another program has it open for writing (is calib collect "
                "or simulate still running on it?); try again once it has finished")
    if "already open" in reason:
        return f"{name}: cannot open the file: it is already open ({reason})"
    code = getattr(e, "errno", None)
    if code is None and _ERRNO.search(reason):
        code = int(_ERRNO.search(reason).group(1))
    if code:  # the system refused (permissions, I/O error): not a problem of the content
        return f"{name}: cannot open the file ({os.strerror(code)})"
    if hdf5_reason(e) is None:
        return f"{name}: cannot open the file ({type(e).__name__}: {reason})"
    return (f"{name}: truncated or damaged HDF5 file ({size} bytes; HDF5 cannot read its "
            f"header: {reason}); copy it again from the original")


def open_checked(path: Any, mode: str = "r") -> h5py.File:
    """The HDF5 file at ``path``; DatasetError (one line) when it is missing, a folder, not
    HDF5, cut short or damaged (:func:`open_problem`)."""
    name = path_name(path)
    if not os.path.exists(path):
        raise DatasetError(f"{name}: no such file")
    if os.path.isdir(path):
        raise DatasetError(f"{name}: is a folder, not an HDF5 file")
    try:
        is_h5 = h5py.is_hdf5(path)
    except Exception as e:  # unreadable file
        code = getattr(e, "errno", None)
        why = os.strerror(code) if code else f"{type(e).__name__}: {one_line(e)}"
        raise DatasetError(f"{name}: cannot read the file ({why})") from None
    if not is_h5:
        raise DatasetError(f"{name}: not an HDF5 file")
    try:
        return h5py.File(path, mode)
    except Exception as e:
        raise DatasetError(open_problem(name, path, e)) from None


def load_open(name: str, f: h5py.File, *, warn: bool) -> Dataset:
    """The checked content of the open file ``f``; DatasetError on the first problem. With
    ``warn``, rows of an interrupted run that were ignored give an IncompleteDataWarning."""
    found = inspect_file(name, f)
    if found.problems:
        raise DatasetError(found.problems[0], found.problems)
    if warn:
        for note in found.notes:
            warnings.warn(note, IncompleteDataWarning, stacklevel=3)
    p = found.parts
    cfg = p["configs"]
    bg = p.get("background")
    survey = p.get("survey") or (None, None)
    return Dataset(path=name, attrs=p["attrs"], array=p["array"], magnet=p["magnet"],
                   background_B=None if bg is None else bg[0],
                   background_t=None if bg is None else bg[1], stream=p.get("stream"),
                   extras=cfg["extras"], survey_rms_m=survey[0], survey_count=survey[1],
                   **{k: cfg.get(k) for k in CONFIG_NAMES})


def survey_line(ds: Dataset) -> str | None:
    """The sensor survey's scatter in one line (None without one), e.g. ``sensor survey: 63
    surveys per sensor, scatter RMS 0.021 mm (max 0.081 mm, sensor 10)``: the RMS over every
    survey, and the sensor with the largest RMS, named by its label."""
    if ds.survey_rms_m is None:
        return None
    rms, n = np.asarray(ds.survey_rms_m, np.float64), np.asarray(ds.survey_count, np.int64)
    lo, hi = int(n.min()), int(n.max())
    if hi == 1:
        return "sensor survey: one survey per sensor (no scatter measured)"
    many = f"{lo} surveys" if lo == hi else f"{lo} to {hi} surveys"
    total = float(np.sqrt(np.sum(n * rms ** 2) / np.sum(n)))
    worst = int(np.argmax(rms))
    return (f"sensor survey: {many} per sensor, scatter RMS {total * 1e3:.3f} mm (max "
            f"{rms[worst] * 1e3:.3f} mm, sensor {ds.array.label(worst)})")


def summary_lines(path: Any) -> list[str]:
    """What ``calib validate`` says of a valid file beyond its validity (its sensor survey)."""
    with open_checked(path) as f:
        ds = load_open(path_name(path), f, warn=False)
    line = survey_line(ds)
    return [] if line is None else [line]


def read_dataset(path: Any) -> Dataset:
    """Load and validate a dataset file; :class:`DatasetError` on the first problem."""
    with open_checked(path) as f:
        return load_open(path_name(path), f, warn=True)


def validate_file(path: Any) -> list[str]:
    """Every problem found in the file, one line each; an empty list means it is valid."""
    try:
        f = open_checked(path)
    except DatasetError as e:
        return [str(e)]
    with f:
        return inspect_file(path_name(path), f).problems
