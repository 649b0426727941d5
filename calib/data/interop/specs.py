"""The parts of a validated import mapping (:class:`Mapping` and its tables), as
:mod:`calib.data.interop.mapping` parses them from ``procedures/import/*.toml``. Values are SI;
column and variable names are kept as the mapping writes them. ``docs/import-export.md``
documents every key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from decimal import Decimal

import numpy as np

from calib.config.loader import ProcedureError
from pirnet.geometry import MagnetSpec

LAYOUTS = ("long", "wide", "arrays")
GROUPINGS = ("column", "every", "frame")
CAPTURES = ("same", "all", "every")
RESERVED_ATTRS = ("schema", "source", "n_complete")
DEFAULT_BACKGROUND_VALUES = (1.0, "true", "yes")
SENSOR_ROTATION_TOL = 1e-6  # what the format demands of /array/rotations
SURVEY_REDUCE = ("mean", "first")
# sensors.survey.tol_m / tol_deg by rule: "mean" refuses an outlier survey (a tracker's scatter
# passes), "first" demands repeated surveys that agree (the rule before surveys were reduced)
SURVEY_TOLERANCES = {"mean": (5e-4, 1.0), "first": (1e-6, 0.01)}
BACKGROUND_ROWS = ("axes", "sensors")  # a background matrix: 3 × N (a row per axis) or N × 3

EXTRA_PER = ("configuration", "reading", "sensor")
EXTRA_DTYPES = ("float64", "float32", "int64", "int32", "int16", "int8", "uint64", "uint32",
                "uint16", "uint8", "bool")


@dataclass(frozen=True)
class Orientation:
    """An orientation convention and its columns (see :mod:`calib.data.interop.orient`)."""

    key: str  # the mapping table it came from, for messages ("pose", "sensors.survey")
    convention: str
    columns: tuple[str, ...] | None
    magnetic_axis: np.ndarray | None
    angle_unit: str = "rad"
    matrix_order: str = "row"
    unit_tol: float = 1e-3


@dataclass(frozen=True)
class TableSpec:
    layout: str
    format: str | None = None
    delimiter: str | None = None
    struct: str | None = None
    frame: str | None = None
    comment: str = ""
    skip_rows: int = 0
    variable: str | None = None  # .mat: the MATLAB table (or timetable) variable


@dataclass(frozen=True)
class FieldSpec:
    exp10: int
    unit: str
    dtype: str = "float64"
    columns: tuple[str, str, str] | None = None
    pattern: str | None = None
    axes: tuple[str, str, str] = ("x", "y", "z")
    variable: str | None = None


@dataclass(frozen=True)
class SurveySpec:
    table: str | None = None  # path template; None: the columns are in the main table
    index: str | None = None
    position: tuple[str, str, str] | None = None
    position_pattern: str | None = None
    orientation: Orientation | None = None
    reduce: str = "mean"  # the position kept from repeated surveys: their mean, or the first
    tol_m: float = SURVEY_TOLERANCES["mean"][0]  # a survey farther from the kept one is refused
    tol_deg: float = SURVEY_TOLERANCES["mean"][1]
    variable: str | None = None  # .mat: the MATLAB table holding the survey


@dataclass(frozen=True)
class SensorSpec:
    count: int | None = None
    index: str | None = None
    index_base: int = 0
    exp10: int = 0
    positions: np.ndarray | None = None  # (N, 3) m, inline
    grid_shape: tuple[int, int] | None = None
    pitch_m: tuple[float, float] | None = None
    rotations: np.ndarray | None = None  # (N, 3, 3) or (3, 3) for every sensor
    positions_variable: str | None = None
    rotations_variable: str | None = None
    survey: SurveySpec | None = None
    sensor_model: str | None = None
    full_scale_T: float | None = None
    lsb_T: float | None = None
    names: tuple[str, ...] | None = None  # the sensors' labels, as the lab writes them
    survey_rms_m: np.ndarray | None = None  # (N,) a reduced survey's scatter, inline (export)
    survey_count: np.ndarray | None = None  # (N,) int64


@dataclass(frozen=True)
class PoseSpec:
    exp10: int
    orientation: Orientation
    position: tuple[str, str, str] | None = None
    variable: str | None = None
    std: tuple[str, ...] | str | None = None
    agree_tol_m: float = 1e-3
    agree_tol_deg: float = 1.0


@dataclass(frozen=True)
class ExtraSpec:
    """One of the project's own datasets ``/configs/<name>`` (``[configs.extras]``).

    ``per``: ``configuration`` (shape C × ``shape``; the value is repeated on every row of the
    configuration), ``reading`` (C × S × ``shape``; on every row of the reading) or ``sensor``
    (C × S × N × ``shape``: a column per row in the long layout, ``pattern`` with ``{i}``
    per sensor and ``{j}`` per element of ``shape`` in the wide layout). ``columns`` hold the
    flattened ``shape`` (row-major) in the long and wide layouts; ``variable`` names the whole
    array in the ``arrays`` layout. ``dtype`` None: float64 from a table, as stored from a
    variable; ``shape`` None: as stored (``arrays``)."""

    name: str
    per: str = "configuration"
    columns: tuple[str, ...] | None = None
    pattern: str | None = None
    variable: str | None = None
    shape: tuple[int, ...] | None = ()
    dtype: str | None = None

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1


@dataclass(frozen=True)
class ConfigSpec:
    by: str = "column"
    column: str | None = None
    frames: int | None = None
    sample: str | None = None
    pad_short: bool = False
    tcp: tuple[str, ...] | str | None = None
    extras: dict = field(default_factory=dict)  # name → ExtraSpec


@dataclass(frozen=True)
class BackgroundSpec:
    column: str | None = None
    values: tuple = DEFAULT_BACKGROUND_VALUES
    table: str | None = None
    capture: str = "same"
    frames: int | None = None
    # arrays: the K × S' × N × 3 variable (with time_variable); long, wide: a MATLAB table;
    # any layout: a constant 3 × N / N × 3 matrix (one reading per sensor, no time)
    variable: str | None = None
    time_variable: str | None = None
    dtype: str | None = None  # None: field.dtype
    exp10: int | None = None  # a background table's or variable's unit; None: field.unit
    rows: str | None = None  # a background matrix's rows: "axes" (3 × N) or "sensors" (N × 3)


@dataclass(frozen=True)
class ReadingSpec:
    time: str | None = None
    time_exp10: int = 0
    period_s: float | None = None
    time_origin: str = "table"
    valid: str | None = None
    temperature: str | None = None
    temperature_offset: Decimal | None = None


@dataclass(frozen=True)
class Mapping:
    """A validated import mapping (SI values; column names as written)."""

    file: str
    table: TableSpec
    field: FieldSpec
    sensors: SensorSpec
    pose: PoseSpec
    configs: ConfigSpec
    background: BackgroundSpec
    readings: ReadingSpec
    magnet: MagnetSpec
    frame_build: str = "given"
    x_from: tuple[int, int] | None = None
    attrs: dict = field(default_factory=dict)
    description: str = ""

    def fail(self, key: str, what: str) -> ProcedureError:
        return ProcedureError(f"{self.file}: {key}: {what}")

    def sensor_label(self, i: int) -> str:
        """Sensor ``i`` (0-based) as the lab names it: ``sensors.names``, else its number
        counted from ``sensors.index_base``."""
        names = self.sensors.names
        if names is not None and 0 <= i < len(names):
            return names[i]
        return str(int(i) + self.sensors.index_base)

    @property
    def background_exp10(self) -> int:
        return self.field.exp10 if self.background.exp10 is None else self.background.exp10
