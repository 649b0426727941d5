"""The ``pirnet-calib/1`` format, declared once (``shared/spec/dataset-format.md``).

:data:`LAYOUT` lists every group, dataset and attribute of the format with its shape, type,
whether it is required, its unit and its meaning. The validator, the writers and
:meth:`calib.data.dataset.Dataset.take` read the datasets from this table, so a per-
configuration dataset added here is checked, written, read and sliced everywhere.

Shapes are written with the format's sizes: ``C`` configurations, ``S`` readings per
configuration, ``N`` sensors, ``K`` background captures, ``F`` stream frames, ``G`` stream
poses; a number is a fixed size. A dataset's type is one of

* ``float64``: any numeric type is accepted and read as float64;
* ``float``: a floating-point type, kept as stored (readings: float32 or float64);
* ``bool``: bool, or integers that are all 0 or 1, read as bool;
* ``int64``: an integer type, read as int64.

``required`` is within the entry's group: a group's datasets are checked only when the group
is there, and a group's own entry says whether the group must be.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA = "pirnet-calib/1"
SCHEMA_RE = re.compile(r"^pirnet-calib/(\d+)(?:\.\d+)*$")
KNOWN_MAJORS = (1,)
SOURCES = ("sim", "bench", "imported")
AXIS_TOL = 1e-6  # |axis| = 1 within this
ROTATION_TOL = 1e-6  # RᵀR = I within this, element-wise

# Bookkeeping of the writers (not part of a dataset's content): the number of configurations
# (of background captures, on /background) whose datasets are all written, and the group a
# stream is built in before it is moved to /stream.
N_COMPLETE = "n_complete"
STREAM_TMP = "_stream_tmp"


@dataclass(frozen=True)
class Entry:
    """One line of the format: a group, a dataset or an attribute (``<object>@<name>``)."""

    path: str
    kind: str  # "group", "dataset" or "attr"
    type: str  # datasets: float64, float or bool (see the module doc); attributes: as stored
    required: bool | str  # True, False, or the condition in words ("for ring/cylinder/stack")
    unit: str = ""
    meaning: str = ""
    shape: tuple[str | int, ...] = ()  # datasets only

    @property
    def group(self) -> str:
        """The group that holds it: ``"configs"`` for ``/configs/pose`` and ``/configs@x``."""
        return self.path.split("@")[0].strip("/").split("/")[0]

    @property
    def name(self) -> str:
        """Its name inside the group (the attribute name for an attribute)."""
        return self.path.split("@")[1] if "@" in self.path else self.path.rsplit("/", 1)[1]

    @property
    def kinds(self) -> str:
        """The numpy dtype kinds a reader accepts for this dataset."""
        return {"float64": "fiu", "float": "f", "bool": "biu", "str": "OSU", "int64": "iu"}[self.type]

    @property
    def tail(self) -> tuple[str | int, ...]:
        """The shape after the first (per-configuration, per-capture, per-frame) axis."""
        return self.shape[1:]


def _d(path: str, shape: tuple, type_: str, required: bool, unit: str, meaning: str) -> Entry:
    return Entry(path, "dataset", type_, required, unit, meaning, shape)


def _a(path: str, type_: str, required: bool | str, unit: str, meaning: str) -> Entry:
    return Entry(path, "attr", type_, required, unit, meaning)


def _g(path: str, required: bool, meaning: str) -> Entry:
    return Entry(path, "group", "group", required, "", meaning)


LAYOUT: tuple[Entry, ...] = (
    _a("/@schema", "str", True, "", f"format and version, {SCHEMA!r}"),
    _a("/@created", "str", True, "ISO-8601 UTC", "when the run started"),
    _a("/@source", "str", True, "", "where the data came from: " + ", ".join(SOURCES)),
    _a("/@magnet_id", "str", False, "", "free identifier"),
    _a("/@array_id", "str", False, "", "free identifier"),
    _a("/@bench", "str", False, "", "free identifier"),
    _g("/array", True, "the sensor array, array frame"),
    _d("/array/positions", ("N", 3), "float64", True, "m", "nominal sensor positions"),
    _d("/array/rotations", ("N", 3, 3), "float64", False, "",
       "sensor-axes → array-frame rotation; identity when absent"),
    _a("/array@grid_shape", "int pair", False, "",
       "(rows, cols) of a regular grid; positions are then row-major"),
    _a("/array@sensor_model", "str", False, "", "e.g. QMC5883L"),
    _d("/array/labels", ("N",), "str", False, "",
       "each sensor's name as the lab wrote it (e.g. 1..16); 0..N-1 when absent"),
    _d("/array/survey_rms_m", ("N",), "float64", False, "m",
       "RMS 3-D distance of each sensor's repeated surveys from the position kept (with survey_count)"),
    _d("/array/survey_count", ("N",), "int64", False, "",
       "how many surveys each sensor's position was reduced from (>= 1; with survey_rms_m)"),
    _a("/array@full_scale_T", "float", False, "T", "readings at or beyond this are saturated"),
    _a("/array@lsb_T", "float", False, "T", "resolution of one count"),
    _g("/magnet", True, "the magnet"),
    _a("/magnet@shape", "str", True, "", "ring, cylinder, stack, sphere, cuboid or dipole"),
    _a("/magnet@outer_diameter_m", "float", "for ring/cylinder/stack", "m",
       "for a stack, one element's"),
    _a("/magnet@inner_diameter_m", "float", "for ring/cylinder/stack", "m", "0 for a solid magnet"),
    _a("/magnet@length_m", "float", "for ring/cylinder/stack", "m", "for a stack, one element's"),
    _a("/magnet@count", "int", False, "", "number of stacked elements (1)"),
    _a("/magnet@grade", "str", False, "", "e.g. N45"),
    _a("/magnet@remanence_T", "float", False, "T", "e.g. 1.32"),
    _a("/magnet@moment_Am2", "float", True, "A·m²", "nominal point-dipole moment magnitude"),
    _g("/configs", True, "the configurations (poses) and their bursts of readings"),
    _d("/configs/pose", ("C", 6), "float64", True, "m, unit axis",
       "ground-truth pose of each configuration (mean over the burst)"),
    _d("/configs/B", ("C", "S", "N", 3), "float", True, "T", "S readings per configuration"),
    _d("/configs/t", ("C", "S"), "float64", True, "s", "time of each reading since the run started"),
    _d("/configs/valid", ("C", "S"), "bool", False, "",
       "false for a reading that must not be used (saturated, corrupt frame, tracker lost)"),
    _d("/configs/pose_std", ("C", 6), "float64", False, "m, unit axis",
       "scatter of the tracker pose during the burst"),
    _d("/configs/temperature", ("C", "S"), "float64", False, "°C", "board temperature per reading"),
    _d("/configs/tcp", ("C", 6), "float64", False, "m, rad",
       "robot TCP pose, base frame, axis-angle"),
    _g("/background", False, "readings with no magnet in range"),
    _d("/background/B", ("K", "S", "N", 3), "float", True, "T",
       "K captures (e.g. before and after the run), S readings each (their own S)"),
    _d("/background/t", ("K", "S"), "float64", True, "s", "time of each background reading"),
    _g("/stream", False, "a continuous recording (dynamic tracking)"),
    _d("/stream/B", ("F", "N", 3), "float", True, "T", "readings of each frame"),
    _d("/stream/t", ("F",), "float64", True, "s", "time of each frame"),
    _d("/stream/pose", ("G", 6), "float64", False, "m, unit axis",
       "ground-truth poses on their own clock (with pose_t)"),
    _d("/stream/pose_t", ("G",), "float64", False, "s", "time of each ground-truth pose"),
)


def entries(group: str, kind: str) -> tuple[Entry, ...]:
    """The table's entries of one kind in one group, in the table's order."""
    return tuple(e for e in LAYOUT if e.group == group and e.kind == kind)


def entry(path: str) -> Entry:
    return next(e for e in LAYOUT if e.path == path)


CONFIG = entries("configs", "dataset")  # the per-configuration datasets, Dataset fields of that name
CONFIG_NAMES = tuple(e.name for e in CONFIG)
OPTIONAL_CONFIG = tuple(e.name for e in CONFIG if not e.required)
ROOT_IDS = tuple(e.name for e in entries("", "attr") if e.required is False)
MAGNET_ATTRS = tuple(e.name for e in entries("magnet", "attr"))
MAGNET_DIMS = tuple(e.name for e in entries("magnet", "attr") if isinstance(e.required, str))


def numpy_dtype(e: Entry, float_dtype: Any = np.float64) -> np.dtype:
    """The dtype a dataset is stored with; ``float_dtype`` for a ``float`` one (readings)."""
    return np.dtype({"float64": np.float64, "bool": bool, "float": float_dtype}[e.type])


def sizes_of(shape: tuple[str | int, ...], **sizes: int) -> tuple[int, ...]:
    """A table shape with its letters replaced by the sizes given (all must be)."""
    return tuple(int(sizes[x]) if isinstance(x, str) else int(x) for x in shape)


def shape_text(shape: tuple[str | int, ...], **sizes: int | None) -> str:
    """A table shape for a message, the sizes known so far filled in: ``(C, S, 6, 3)``."""
    parts = [str(sizes[x]) if isinstance(x, str) and sizes.get(x) is not None else str(x)
             for x in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def axis_errors(rows: np.ndarray) -> np.ndarray:
    """Indices of the poses (rows of 6) whose axis is not a unit vector within AXIS_TOL."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
    if rows.shape[0] == 0:
        return np.zeros(0, dtype=int)
    return np.flatnonzero(np.abs(np.linalg.norm(rows[:, 3:6], axis=1) - 1.0) > AXIS_TOL)


def unmarked_nonfinite(B: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """(..., S) bool: readings with a non-finite value that ``valid`` does not mark invalid.
    B is (..., S, N, 3); without ``valid`` every non-finite reading counts."""
    B = np.asarray(B)
    finite = np.isfinite(B).all(axis=(-2, -1)) if B.size else np.ones(B.shape[:-2], bool)
    return ~finite if valid is None else (~finite & np.asarray(valid, dtype=bool))
