"""The forward-model interface every solver, builder and simulator goes through.

A forward model maps a batch of 5-DoF poses (P, 6) to the readings it predicts (P, N, 3),
in each sensor's own axes, and gives the Jacobian (P, N, 3, 6) with respect to the ambient
pose vector. The point dipole is the reference implementation; the diagnosis' augmented
physics and PIRNet's corrected field (B_sim + ΔB) implement the same protocol, so the LM
solver takes any of them.

A model may also offer the compiled fast path of :func:`pirnet.lm.solve`:

* ``compiled_core() -> CompiledCore``: the arrays of an *effective dipole* the compiled LM
  kernel (:func:`pirnet.lm_kernels.core_frame`) evaluates with its analytic Jacobian — true
  sensor places and axes, the moment, the finite magnet's tabulated correction
  (:mod:`pirnet.finite_table`), per-reading gain, constant readings, soft iron at a point,
  saturation;
* ``remainder(poses) -> Remainder | None``: what the core leaves out (PIRNet's ΔB), with
  its Jacobian at those poses. LM linearises it there and re-solves until the pose stops
  moving (:func:`pirnet.lm.solve`, "passes").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .dipole import dipole_field, dipole_field_and_jacobian
from .finite_table import FiniteTable
from .geometry import MagnetSpec, SensorArray


@dataclass(frozen=True)
class CompiledCore:
    """The kernel arrays of an effective dipole (see :func:`pirnet.lm_kernels.core_frame`).

    reading_i = sat( gain_i ⊙ (R_iᵀ (B_dip(s_i) + B_ind(s_i) [+ R_field]) + pre_i) ) + post_i
                [+ R_reading]

    with B_dip the dipole of ``moment`` at the true sensor places ``sens_pos``, B_ind the
    field of the dipole induced in soft iron at ``ferro_q``, m = ``ferro_c`` · B_dip(q)
    (B_ind,i = ferro_D[i] · m), sat(x) = f(x + sat_bg) − f(sat_bg), f(t) = t (1 − κ (t/FS)²).
    ``finite`` (:class:`pirnet.finite_table.FiniteTable`): the finite magnet's correction
    × ``finite_scale`` added to B_dip, with the dipole taken at û = u/|u| as magpylib's magnet
    is (B_dip + ΔB = the real magnet's field, whatever |u|). Absent stages are None.
    ``has_remainder``: :meth:`remainder` is not identically zero.
    """

    sens_pos: np.ndarray  # (N, 3) m, array frame
    sens_rot: np.ndarray | None  # (N, 3, 3) sensor → array, None: sensor axes = array axes
    moment: float  # A·m²
    gain: np.ndarray | None = None  # (N, 3) multiplicative factor per reading
    pre: np.ndarray | None = None  # (N, 3) T, sensor axes, before gain and saturation
    post: np.ndarray | None = None  # (N, 3) T, sensor axes, last
    ferro_q: np.ndarray | None = None  # (3,) m
    ferro_c: float = 0.0  # m³/µ0: induced moment per field (A·m² / T)
    ferro_D: np.ndarray | None = None  # (N, 3, 3) T per A·m², field of a unit dipole at q
    sat_kappa: float = 0.0
    sat_fs: float = 1.0  # T
    sat_bg: np.ndarray | None = None  # (N, 3) T, the background the sensor also sees
    finite: FiniteTable | None = None  # the finite magnet's correction, tabulated
    finite_scale: float = 1.0  # its moment scale (the table is at the nominal moment)
    has_remainder: bool = False

    @classmethod
    def dipole(cls, array: SensorArray, moment: float) -> CompiledCore:
        return cls(np.ascontiguousarray(array.positions, dtype=np.float64),
                   None if array.rotations is None else np.ascontiguousarray(array.rotations, dtype=np.float64),
                   float(moment))

    @property
    def n(self) -> int:
        return self.sens_pos.shape[0]

    def static_reading(self) -> np.ndarray:
        """The reading with no magnet in range (N, 3): what the seeds subtract."""
        v = np.zeros((self.n, 3)) if self.pre is None else self.pre.copy()
        if self.gain is not None:
            v = v * self.gain
        if self.sat_kappa:
            bg = np.zeros((self.n, 3)) if self.sat_bg is None else self.sat_bg
            fs = self.sat_fs
            t = v + bg
            v = t * (1 - self.sat_kappa * (t / fs) ** 2) - bg * (1 - self.sat_kappa * (bg / fs) ** 2)
        if self.post is not None:
            v = v + self.post
        return v

    def static_reading_flat(self) -> np.ndarray | None:
        """:meth:`static_reading` as one row (1, 3N), or None where it is zero (the dipole):
        what the seeds subtract, made once per core."""
        if "_static_flat" not in self.__dict__:
            v = self.static_reading().reshape(1, -1)
            self.__dict__["_static_flat"] = v if v.any() else None
        return self.__dict__["_static_flat"]

    def kernel_args(self, field_rem: bool = False, reading_rem: bool = False):
        """(core tuple, cpar, cflag) as :func:`pirnet.lm_kernels.core_frame` takes them: made
        once per core and flags (a frame's solve is ~50 µs of compiled work; building these
        arrays each time was a fifth of it). The arrays are shared: callers copy ``cflag``
        before changing it."""
        cache = self.__dict__.setdefault("_kernel_args", {})  # a frozen dataclass: its own dict
        key = (bool(field_rem), bool(reading_rem))
        if key not in cache:
            cache[key] = self._make_kernel_args(*key)
        return cache[key]

    def _make_kernel_args(self, field_rem: bool, reading_rem: bool):
        N = self.n
        z = np.zeros((N, 3))
        rot = self.sens_rot if self.sens_rot is not None else np.zeros((N, 3, 3))
        q = np.zeros(3) if self.ferro_q is None else np.asarray(self.ferro_q, np.float64)
        core = (self.sens_pos, np.ascontiguousarray(rot),
                z + 1.0 if self.gain is None else np.ascontiguousarray(self.gain, np.float64),
                z if self.pre is None else np.ascontiguousarray(self.pre, np.float64),
                z if self.post is None else np.ascontiguousarray(self.post, np.float64),
                np.zeros((N, 3, 3)) if self.ferro_D is None else np.ascontiguousarray(self.ferro_D, np.float64),
                np.ascontiguousarray(q),
                z if self.sat_bg is None else np.ascontiguousarray(self.sat_bg, np.float64),
                np.zeros((1, 1)) if self.finite is None else self.finite.G,
                np.zeros((1, 1)) if self.finite is None else self.finite.H)
        tp = np.zeros(3) if self.finite is None else self.finite.params
        cpar = np.array([self.moment, self.ferro_c, self.sat_kappa, self.sat_fs, self.finite_scale, *tp],
                        dtype=np.float64)
        cflag = np.array([self.sens_rot is not None, self.gain is not None,
                          self.pre is not None or self.post is not None, self.ferro_D is not None,
                          self.sat_kappa != 0.0, field_rem, reading_rem, self.finite is not None],
                         dtype=np.int64)
        return core, cpar, cflag

    def field_and_jacobian(self, poses: np.ndarray, remainder: Remainder | None = None,
                           xref: np.ndarray | None = None):
        """Readings (P, N, 3) and Jacobian (P, N, 3, 6) of the core at ``poses`` (P, 6) —
        plus ``remainder`` linearised at ``xref`` (default: at ``poses``, i.e. its value)."""
        from .lm_kernels import core_batch

        X = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 6))
        P, N = X.shape[0], self.n
        rin, Jin, rout, Jout, xr = _remainder_arrays(remainder, xref if xref is not None else X, N)
        core, cpar, cflag = self.kernel_args(remainder is not None and remainder.field is not None,
                                             remainder is not None and remainder.reading is not None)
        F, J = np.empty((P, N, 3)), np.empty((P, N, 3, 6))
        core_batch(X, core, cpar, cflag, rin, Jin, rout, Jout, xr, F, J)
        return F, J


@dataclass(frozen=True)
class Remainder:
    """What a model adds to its compiled core at a batch of poses (P, ...), with its Jacobian
    with respect to the ambient pose: at the field stage (array frame, before the sensors'
    rotation, gain and saturation) and/or at the reading stage (sensor axes, added last)."""

    field: np.ndarray | None = None  # (P, N, 3) T
    field_jac: np.ndarray | None = None  # (P, N, 3, 6)
    reading: np.ndarray | None = None  # (P, N, 3) T
    reading_jac: np.ndarray | None = None  # (P, N, 3, 6)

    def take(self, idx) -> Remainder:
        f = lambda a: None if a is None else a[idx]  # noqa: E731
        return Remainder(f(self.field), f(self.field_jac), f(self.reading), f(self.reading_jac))


_ABSENT: dict[int, tuple] = {}  # N → the kernels' read-only 1-row zeros for absent stages


def _remainder_arrays(rem: Remainder | None, xref: np.ndarray, N: int):
    """Contiguous (rin, Jin, rout, Jout, xref) for the kernels; 1-row zeros where absent."""
    if N not in _ABSENT:
        _ABSENT[N] = (np.zeros((1, N, 3)), np.zeros((1, N, 3, 6)), np.zeros((1, 6)))
    z, zj, zx = _ABSENT[N]
    c = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    if rem is None:
        return z, zj, z, zj, zx
    rin, Jin = (z, zj) if rem.field is None else (c(rem.field), c(rem.field_jac))
    rout, Jout = (z, zj) if rem.reading is None else (c(rem.reading), c(rem.reading_jac))
    return rin, Jin, rout, Jout, c(np.asarray(xref)[..., :6])


@runtime_checkable
class ForwardModel(Protocol):
    # read-only members: a frozen dataclass (DipoleModel) or a property implements them
    @property
    def array(self) -> SensorArray: ...

    @property
    def moment(self) -> float: ...  # nominal moment magnitude (A·m²), used for seeding

    def field(self, poses: np.ndarray) -> np.ndarray: ...

    def field_and_jacobian(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class DipoleModel:
    """Point dipole of moment ``moment`` (A·m²) seen by ``array``."""

    array: SensorArray
    moment: float

    @classmethod
    def for_magnet(cls, array: SensorArray, magnet: MagnetSpec) -> DipoleModel:
        return cls(array, magnet.nominal_moment_Am2)

    def field(self, poses: np.ndarray) -> np.ndarray:
        return dipole_field(poses, self.array.positions, self.moment, self.array.rotations)

    def field_and_jacobian(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return dipole_field_and_jacobian(
            poses, self.array.positions, self.moment, self.array.rotations
        )

    def compiled_core(self) -> CompiledCore:
        core = self.__dict__.get("_core")  # made once (a frozen dataclass: its own dict)
        if core is None:
            core = self.__dict__["_core"] = CompiledCore.dipole(self.array, self.moment)
        return core

    def remainder(self, poses: np.ndarray) -> None:
        return None
