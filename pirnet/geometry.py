"""Sensor arrays and magnet specifications.

Everything is SI: metres, tesla, A·m². Positions are in the *array frame* of the dataset
format: origin at the array's geometric centre, z normal to the sensor plane pointing into
the workspace, x along the first grid index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MU0 = 4e-7 * math.pi  # vacuum permeability, T·m/A (the 2019 SI value differs by 1e-10)

# Typical remanence of sintered NdFeB grades (tesla), used when a spec gives a grade only.
GRADE_REMANENCE_T = {
    "N35": 1.19,
    "N38": 1.24,
    "N40": 1.27,
    "N42": 1.30,
    "N45": 1.33,
    "N48": 1.38,
    "N50": 1.42,
    "N52": 1.45,
}


@dataclass(frozen=True)
class SensorArray:
    """N triaxial sensors: where each one sits and how its axes are turned.

    ``rotations[i]`` maps vectors from sensor i's own axes to the array frame, so a
    field ``b`` in the array frame reads ``rotations[i].T @ b`` on sensor i.
    ``grid_shape`` is (rows, cols) when the sensors form a regular grid stored row-major.
    ``labels`` are the sensors' names as the lab wrote them (``"1"`` .. ``"16"`` for a lab
    that numbers from 1, or any names); everything shown to a user names sensor i by
    :meth:`label`, never by its 0-based index unless no labels were given.
    """

    positions: np.ndarray
    rotations: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    sensor_model: str | None = None
    full_scale_T: float | None = None
    lsb_T: float | None = None
    labels: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        pos = np.ascontiguousarray(self.positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"positions must be (N, 3), got {pos.shape}")
        object.__setattr__(self, "positions", pos)
        if self.rotations is not None:
            rot = np.ascontiguousarray(self.rotations, dtype=np.float64)
            if rot.shape != (pos.shape[0], 3, 3):
                raise ValueError(f"rotations must be ({pos.shape[0]}, 3, 3), got {rot.shape}")
            object.__setattr__(self, "rotations", None if np.allclose(rot, np.eye(3)) else rot)
        if self.grid_shape is not None:
            gs = (int(self.grid_shape[0]), int(self.grid_shape[1]))
            if gs[0] * gs[1] != pos.shape[0]:
                raise ValueError(f"grid_shape {gs} does not multiply out to N={pos.shape[0]}")
            object.__setattr__(self, "grid_shape", gs)
        if self.labels is not None:
            labels = tuple(str(x) for x in self.labels)
            if len(labels) != pos.shape[0]:
                raise ValueError(f"labels: {len(labels)} names for N={pos.shape[0]} sensors")
            if len(set(labels)) != len(labels):
                dup = sorted({x for x in labels if labels.count(x) > 1})
                raise ValueError(f"labels: {dup[0]!r} names more than one sensor")
            if any(not x.strip() for x in labels):
                raise ValueError("labels: an empty sensor name")
            default = tuple(str(i) for i in range(pos.shape[0]))
            object.__setattr__(self, "labels", None if labels == default else labels)

    @classmethod
    def grid(
        cls,
        rows: int = 5,
        cols: int = 5,
        pitch_m: float = 0.04,
        pitch_y_m: float | None = None,
        **kw,
    ) -> SensorArray:
        """A regular planar grid centred on the origin; row index runs along x."""
        py = pitch_m if pitch_y_m is None else pitch_y_m
        xs = (np.arange(rows) - (rows - 1) / 2) * pitch_m
        ys = (np.arange(cols) - (cols - 1) / 2) * py
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        pos = np.stack([gx.ravel(), gy.ravel(), np.zeros(rows * cols)], axis=1)
        return cls(positions=pos, grid_shape=(rows, cols), **kw)

    @property
    def n(self) -> int:
        return self.positions.shape[0]

    def label(self, i: int) -> str:
        """Sensor ``i`` (0-based index) as the user names it."""
        return self.labels[int(i)] if self.labels is not None else str(int(i))

    @property
    def sensor_names(self) -> list[str]:
        """Every sensor's :meth:`label`, in index order."""
        return [self.label(i) for i in range(self.n)]

    def index_of(self, name: str | int) -> int:
        """The 0-based index of the sensor the user names ``name`` (``ValueError`` if none)."""
        names = self.sensor_names
        if str(name) in names:
            return names.index(str(name))
        raise ValueError(f"no sensor {str(name)!r} (sensors {names[0]} .. {names[-1]})")

    @property
    def rotation_stack(self) -> np.ndarray:
        """(N, 3, 3) rotations, identity where none are set."""
        if self.rotations is None:
            return np.broadcast_to(np.eye(3), (self.n, 3, 3)).copy()
        return self.rotations

    @property
    def pitch_m(self) -> tuple[float, float] | None:
        """Grid spacing along x (rows) and y (cols), for finite differences on the grid."""
        if self.grid_shape is None:
            return None
        r, c = self.grid_shape
        g = self.positions.reshape(r, c, 3)
        px = float(np.mean(np.diff(g[:, 0, 0]))) if r > 1 else float("nan")
        py = float(np.mean(np.diff(g[0, :, 1]))) if c > 1 else float("nan")
        return px, py

    def to_sensor_axes(self, b_array: np.ndarray) -> np.ndarray:
        """Express array-frame fields (..., N, 3) in each sensor's own axes."""
        if self.rotations is None:
            return b_array
        return np.einsum("nji,...nj->...ni", self.rotations, b_array)

    def to_array_frame(self, b_sensor: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_sensor_axes`."""
        if self.rotations is None:
            return b_sensor
        return np.einsum("nij,...nj->...ni", self.rotations, b_sensor)


MAGNET_SHAPES = ("ring", "cylinder", "stack", "sphere", "cuboid", "dipole")


@dataclass(frozen=True)
class MagnetSpec:
    """A permanent magnet, axially magnetised along its symmetry axis.

    For ``stack`` the dimensions are those of one element and ``count`` elements sit
    end to end, centred on the magnet centre. ``moment_Am2`` overrides the nominal
    moment computed from remanence and volume (it must, for ``dipole``).
    """

    shape: str = "ring"
    outer_diameter_m: float = 0.010
    inner_diameter_m: float = 0.005
    length_m: float = 0.010
    count: int = 1
    grade: str | None = "N45"
    remanence_T: float | None = None
    moment_Am2: float | None = None
    extras: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.shape not in MAGNET_SHAPES:
            raise ValueError(f"magnet shape must be one of {MAGNET_SHAPES}, got {self.shape!r}")
        if self.shape == "dipole" and self.moment_Am2 is None:
            raise ValueError("a 'dipole' magnet needs moment_Am2")
        if self.shape in ("ring", "cylinder", "stack"):
            if not (self.outer_diameter_m > 0 and self.length_m > 0):
                raise ValueError("outer_diameter_m and length_m must be positive")
            if not 0 <= self.inner_diameter_m < self.outer_diameter_m:
                raise ValueError("inner_diameter_m must be in [0, outer_diameter_m)")
        if self.count < 1:
            raise ValueError("count must be >= 1")

    @property
    def remanence(self) -> float:
        if self.remanence_T is not None:
            return float(self.remanence_T)
        if self.grade and self.grade.upper() in GRADE_REMANENCE_T:
            return GRADE_REMANENCE_T[self.grade.upper()]
        raise ValueError("magnet needs remanence_T or a known grade")

    @property
    def volume_m3(self) -> float:
        if self.shape in ("ring", "cylinder", "stack"):
            area = math.pi / 4 * (self.outer_diameter_m**2 - self.inner_diameter_m**2)
            return area * self.length_m * self.count
        if self.shape == "sphere":
            return math.pi / 6 * self.outer_diameter_m**3
        if self.shape == "cuboid":
            # outer_diameter_m is the square side, length_m the magnetised length
            return self.outer_diameter_m**2 * self.length_m
        raise ValueError("a dipole has no volume")

    @property
    def nominal_moment_Am2(self) -> float:
        """Moment magnitude: given, or remanence × volume / µ0."""
        if self.moment_Am2 is not None:
            return float(self.moment_Am2)
        return self.remanence * self.volume_m3 / MU0

    @classmethod
    def paper_ring(cls) -> MagnetSpec:
        """The paper's Ø10/Ø5 × 10 mm N45 ring magnet."""
        return cls("ring", 0.010, 0.005, 0.010, grade="N45")

    @classmethod
    def paper_capsule(cls) -> MagnetSpec:
        """The paper's capsule: four stacked Ø3 × 1 mm N45 discs."""
        return cls("stack", 0.003, 0.0, 0.001, count=4, grade="N45")
