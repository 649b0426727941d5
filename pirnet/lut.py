"""PIRNet-LUT (paper §II-C): the correction table of a corrected model, and its query.

**The grid** (:class:`LUTGrid`) is a regular 5-D grid of *true* poses: positions x, y, z
(metres) times axes on a (polar θ, azimuth φ) grid (radians). Entries are stored in the
order ``(z, x, y, θ, φ)``; a **shard** is one ``(z, x)`` row — every y and every axis of one
x at one height — which is one contiguous slab of the table. The poles (θ = 0 and π) are
one axis each: they are computed once and copied to every azimuth of their row, so an
interpolation there has no azimuth to depend on.

**An entry**: for the grid pose (p, u), the corrected model's field ``B = model.field(p, u)``
(noise-free) is solved by the *uncorrected* point-dipole LM, warm-started at (p, u) with
``chi2_accept = inf`` (the first converged start is accepted) → (p_LM, u_LM). The entry is
the translation correction ``Δp = p − p_LM`` (m) and the unit quaternion ``q`` with
``u = q ⊗ u_LM`` (:func:`pirnet.pose.quat_between` ``(u_LM, u)``, ``w ≥ 0``), and a status
(0: the LM converged; :data:`STATUS_NOT_CONVERGED`; :data:`STATUS_NOT_FINITE`).

**The query** (:class:`LookupTable`): multilinear interpolation of Δp over the 32 vertices
around a pose (trilinear in position × bilinear in (θ, φ), azimuth periodic on a full
circle), nested slerp (:func:`pirnet.pose.nb_quat_slerp`, the formula of
:func:`~pirnet.pose.quat_slerp`) of the q's along the same five axes, composed by eq. 6:
``p = p_LM + Δp``, ``u = q ⊗ u_LM``. It is compiled (numba): one frame per kernel call, a
plain loop for a few frames and a thread per frame for a batch. The table is keyed by the true pose
and a query holds an LM estimate; the direct lookup evaluates the correction at the
estimate, the inverse lookup solves ``p = p_LM + Δp(p, u)``, ``u = q(p, u) ⊗ u_LM`` by a
few fixed-point iterations (the direct lookup is the first). A pose outside the grid's box
or angular range, or whose vertices include a failed entry, is **flagged and returned
uncorrected** (never extrapolated, never clamped).

This module is pure computation over any :class:`~pirnet.forward.ForwardModel`; the table
file, shards, resume and executors live in :mod:`calib.lut`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import numba as nb
import numpy as np

from . import lm
from .forward import DipoleModel
from .pose import angles_to_axis, nb_axis_to_angles, nb_quat_rotate, nb_quat_slerp, quat_between

#: the LM that makes the entries: warm start at the grid pose, first converged start accepted
BUILD_OPTIONS = lm.LMOptions(chi2_accept=float("inf"))

STATUS_OK = 0
STATUS_NOT_CONVERGED = 1
STATUS_NOT_FINITE = 2
STATUS_NOT_COMPUTED = 255  # the fill value of a table file's shards not built yet

FLAG_OUTSIDE = 1  # position outside the grid's box (or not finite)
FLAG_ANGLE = 2  # axis outside the grid's angular range (a grid that does not cover the sphere)
FLAG_ENTRY = 4  # a vertex the interpolation needs holds no good entry (LM did not converge)

#: poses per model call of a build (see compute_entries; measured in docs/lut.md)
DEFAULT_BATCH = 256

_EDGE = 1e-6  # fraction of a step a query may lie beyond the box and still count as on it


# --------------------------------------------------------------------------------------
# the grid


@dataclass(frozen=True)
class Axis:
    """``n`` values ``start + k · step``; ``periodic``: the axis closes on itself (an azimuth
    whose n steps make a full turn)."""

    start: float
    step: float
    n: int
    periodic: bool = False

    @classmethod
    def count(cls, lo: float, hi: float, n: int, *, periodic_turn: bool = False) -> Axis:
        """``n`` values from ``lo`` to ``hi`` inclusive (as ``np.linspace``); ValueError when
        ``n < 2`` or ``hi <= lo``. ``periodic_turn``: the axis is an angle, periodic when
        ``hi + step`` is a full turn (a range beyond a full turn: ValueError)."""
        if n != int(n) or n < 2:
            raise ValueError(f"expected a whole number of points n >= 2, got {n!r}")
        if not hi > lo:
            raise ValueError(f"range [{lo:g}, {hi:g}] is empty (lo must be below hi)")
        n = int(n)
        step = (hi - lo) / (n - 1)
        if periodic_turn and n * step > 2 * math.pi + 1e-9:
            raise ValueError("an azimuth range must span less than a full turn (the end wraps to the start)")
        return cls(float(lo), float(step), n, bool(periodic_turn and abs(n * step - 2 * math.pi) < 1e-9))

    @property
    def values(self) -> np.ndarray:
        return self.start + self.step * np.arange(self.n)

    @property
    def stop(self) -> float:
        return self.start + self.step * (self.n - 1)

    def to_dict(self) -> dict:
        return {"start": self.start, "step": self.step, "n": self.n, "periodic": self.periodic}

    @classmethod
    def from_dict(cls, d: dict) -> Axis:
        return cls(float(d["start"]), float(d["step"]), int(d["n"]), bool(d.get("periodic", False)))


@dataclass(frozen=True)
class LUTGrid:
    """Positions (m) × axes (rad); storage order (z, x, y, θ, φ); a shard is one (z, x)."""

    x: Axis
    y: Axis
    z: Axis
    polar: Axis
    azimuth: Axis
    name: str = ""

    def __post_init__(self) -> None:
        for k in ("x", "y", "z", "polar", "azimuth"):
            if getattr(self, k).n < 2:
                raise ValueError(f"the {k} axis needs at least 2 points")
        if self.polar.start < -1e-12 or self.polar.stop > math.pi + 1e-12:
            raise ValueError("polar angles must lie in [0, 180]°")

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        return (self.z.n, self.x.n, self.y.n, self.polar.n, self.azimuth.n)

    @property
    def n_entries(self) -> int:
        return int(np.prod(self.shape))

    @property
    def n_shards(self) -> int:
        return self.z.n * self.x.n

    @property
    def shard_shape(self) -> tuple[int, int, int]:
        return (self.y.n, self.polar.n, self.azimuth.n)

    @property
    def shard_entries(self) -> int:
        return int(np.prod(self.shard_shape))

    @property
    def full_sphere(self) -> bool:
        return (self.polar_is_pole(0) and self.polar_is_pole(self.polar.n - 1) and self.azimuth.periodic)

    def polar_is_pole(self, i: int) -> bool:
        th = self.polar.start + i * self.polar.step
        return abs(th) < 1e-9 or abs(th - math.pi) < 1e-9

    def shard_index(self, shard: int) -> tuple[int, int]:
        """(iz, ix) of a shard."""
        if not 0 <= shard < self.n_shards:
            raise IndexError(f"shard {shard} of {self.n_shards}")
        return divmod(int(shard), self.x.n)

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """The distinct grid axes (K, 3) — one per pole — and the map (nθ, nφ) → index."""
        th, ph = self.polar.values, self.azimuth.values
        axes: list[list[float]] = []
        index = np.empty((self.polar.n, self.azimuth.n), dtype=np.int64)
        for i in range(self.polar.n):
            if self.polar_is_pole(i):
                index[i, :] = len(axes)
                axes.append([0.0, 0.0, 1.0 if th[i] < 1.0 else -1.0])
            else:
                index[i, :] = len(axes) + np.arange(self.azimuth.n)
                axes.extend(angles_to_axis(np.full(self.azimuth.n, th[i]), ph).tolist())
        return np.asarray(axes, dtype=np.float64), index

    def shard_poses(self, shard: int) -> tuple[np.ndarray, np.ndarray]:
        """The distinct poses of a shard (M, 6) and the map (ny, nθ, nφ) → pose index."""
        iz, ix = self.shard_index(shard)
        axes, aidx = self.axes()
        K = axes.shape[0]
        ys = self.y.values
        poses = np.empty((self.y.n, K, 6))
        poses[..., 0] = self.x.values[ix]
        poses[..., 1] = ys[:, None]
        poses[..., 2] = self.z.values[iz]
        poses[..., 3:] = axes[None]
        index = np.arange(self.y.n)[:, None, None] * K + aidx[None]
        return poses.reshape(-1, 6), index

    def distinct_entries(self) -> int:
        """Entries that are computed (the poles once per position)."""
        return self.x.n * self.y.n * self.z.n * self.axes()[0].shape[0]

    def to_dict(self) -> dict:
        return {"name": self.name, **{k: getattr(self, k).to_dict() for k in ("x", "y", "z", "polar", "azimuth")},
                "order": ["z", "x", "y", "polar", "azimuth"], "units": "m, rad"}

    @classmethod
    def from_dict(cls, d: dict) -> LUTGrid:
        x, y, z, polar, azimuth = (Axis.from_dict(d[k]) for k in ("x", "y", "z", "polar", "azimuth"))
        return cls(x, y, z, polar, azimuth, name=d.get("name", ""))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


# --------------------------------------------------------------------------------------
# entries


@dataclass
class Entries:
    """Corrections of M poses (float64): Δp (M, 3) m, q (M, 4), status (M,) uint8, and the
    LM estimates (M, 6) they came from."""

    dp: np.ndarray
    q: np.ndarray
    status: np.ndarray
    pose_lm: np.ndarray


def compute_entries(model, poses: np.ndarray, *, batch: int | None = DEFAULT_BATCH, clip_T: float | None = None,
                    options: lm.LMOptions = BUILD_OPTIONS) -> Entries:
    """The table entries of true poses (M, 6) for ``model`` (any ForwardModel: a PIRNetModel,
    a Physics): its noise-free field solved by the point-dipole LM of the same array and
    nominal moment, warm-started at the pose. ``clip_T``: readings at or above it (|component|)
    are left out of the fit, as the runtime leaves out saturated readings. ``batch``: poses
    per model call (None: all at once; the network's cost per pose is lowest for a few hundred,
    docs/lut.md); the LM then solves all M at once (a compiled thread per frame, so its
    result does not depend on the batching)."""
    poses = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 6)
    M = poses.shape[0]
    dip = DipoleModel(model.array, float(model.moment))
    step = M if not batch else max(1, int(batch))
    B = np.empty((M, model.array.n, 3))
    for i in range(0, M, step):
        B[i:i + step] = model.field(poses[i:i + step])
    valid = None if clip_T is None else np.abs(B) < clip_T
    r = lm.solve(dip, B, x0=poses, valid=valid, options=options)
    out_pose, conv = r.pose, r.converged
    dp = poses[:, :3] - out_pose[:, :3]
    q = quat_between(out_pose[:, 3:6], poses[:, 3:6])
    finite = np.isfinite(dp).all(axis=1) & np.isfinite(q).all(axis=1)
    status = np.where(~finite, STATUS_NOT_FINITE, np.where(conv, STATUS_OK, STATUS_NOT_CONVERGED)).astype(np.uint8)
    dp[~finite] = 0.0
    q[~finite] = (1.0, 0.0, 0.0, 0.0)
    return Entries(dp, q, status, out_pose)


@dataclass
class ShardResult:
    """One shard's slab of the table: Δp (ny, nθ, nφ, 3) and q (…, 4) float32, status uint8."""

    shard: int
    dp: np.ndarray
    q: np.ndarray
    status: np.ndarray
    seconds: float = 0.0


def compute_shard(model, grid: LUTGrid, shard: int, *, batch: int | None = DEFAULT_BATCH,
                  clip_T: float | None = None) -> ShardResult:
    """Every entry of one shard (the poles computed once and copied to their row)."""
    t0 = time.perf_counter()
    poses, index = grid.shard_poses(shard)
    e = compute_entries(model, poses, batch=batch, clip_T=clip_T)
    return ShardResult(shard, e.dp.astype(np.float32)[index], e.q.astype(np.float32)[index], e.status[index],
                       time.perf_counter() - t0)


# --------------------------------------------------------------------------------------
# the compiled query: one frame per call of _frame (a thread per frame in _query_par)

MODE_LOOKUP, MODE_INSIDE, MODE_CORRECT = 0, 1, 2
_nbj = nb.njit(cache=True, nogil=True)


@_nbj
def _axis1(v, start, step, n):
    """One axis of a pose: (beyond the axis' range, base index, fraction in [0, 1])."""
    f = (v - start) / step
    i = min(max(math.floor(f), 0.0), n - 2.0)
    return f < -_EDGE or f > n - 1 + _EDGE, int(i), min(max(f - i, 0.0), 1.0)


@_nbj
def _locate1(x, y, z, ux, uy, uz, gf, gi, clamp):
    """Flags, the base indices (z, x, y, θ, φ) and the next azimuth's, and the fractions
    (z, x, y, θ, φ) of one pose; ``clamp``: nothing beyond the grid is flagged. ``gf``: the
    axes' starts (5) then steps (5); ``gi``: counts (5), periodic azimuth (0/1), strides (4)."""
    flags = 0
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(ux)
            and math.isfinite(uy) and math.isfinite(uz)):
        flags = FLAG_OUTSIDE
        x, y, z, ux, uy, uz = 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    theta, phi = nb_axis_to_angles(ux, uy, uz)
    oz, iz, tz = _axis1(z, gf[0], gf[5], gi[0])
    ox, ix, tx = _axis1(x, gf[1], gf[6], gi[1])
    oy, iy, ty = _axis1(y, gf[2], gf[7], gi[2])
    ot, it, tt = _axis1(theta, gf[3], gf[8], gi[3])
    if not clamp:
        if oz or ox or oy:
            flags |= FLAG_OUTSIDE
        if ot:
            flags |= FLAG_ANGLE
    n = gi[4]
    f = (phi - gf[4]) / gf[9]
    if gi[5]:  # periodic: f mod n (as np.mod: in [0, n), +0 for 0)
        f = np.fmod(f, np.float64(n))
        if f < 0.0:
            f += n
        elif f == 0.0:
            f = 0.0
        if f >= n:  # the addition can round up to n
            f = 0.0
        j = int(math.floor(f))
        tf = f - j
        j1 = (j + 1) % n
    else:
        if f < -_EDGE:
            f += 2.0 * math.pi / gf[9]  # (-π, π] vs a range from 0
        of, j, tf = _axis1(f, 0.0, 1.0, n)
        # an axis at a pole has every azimuth: no azimuth range applies to it
        if not clamp and of and not (theta < 1e-9 or theta > math.pi - 1e-9):
            flags |= FLAG_ANGLE
        j1 = j + 1
    return flags, (iz, ix, iy, it, j, j1), (tz, tx, ty, tt, tf)


@_nbj
def _lookup1(dp, q, st, gf, gi, x, y, z, ux, uy, uz, clamp, buf):
    """The correction at one pose: (flags, Δp 3-tuple, q 4-tuple); a flagged pose gets 0, 1.
    ``buf``: (32, 4) scratch for the vertices' quaternions."""
    flags, b, t = _locate1(x, y, z, ux, uy, uz, gf, gi, clamp)
    j1 = b[5]
    if flags:
        return flags, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
    s0, s1, s2, s3 = gi[6], gi[7], gi[8], gi[9]
    d0 = d1 = d2 = 0.0
    for v in range(32):  # vertex bits (z, x, y, θ, φ), φ lowest: the storage order
        bz, bx, by, bt, bf = (v >> 4) & 1, (v >> 3) & 1, (v >> 2) & 1, (v >> 1) & 1, v & 1
        lin = (b[0] + bz) * s0 + (b[1] + bx) * s1 + (b[2] + by) * s2 + (b[3] + bt) * s3 + (j1 if bf else b[4])
        w = 1.0
        w *= t[0] if bz else 1.0 - t[0]
        w *= t[1] if bx else 1.0 - t[1]
        w *= t[2] if by else 1.0 - t[2]
        w *= t[3] if bt else 1.0 - t[3]
        w *= t[4] if bf else 1.0 - t[4]
        if w > 0.0 and st[lin] != STATUS_OK:
            return FLAG_ENTRY, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
        d0 += w * np.float64(dp[lin, 0])
        d1 += w * np.float64(dp[lin, 1])
        d2 += w * np.float64(dp[lin, 2])
        for c in range(4):
            buf[v, c] = q[lin, c]
    m = 32
    for k in range(4, -1, -1):  # nested slerp along φ, θ, y, x, z
        m //= 2
        tk = t[k]
        for i in range(m):
            r = nb_quat_slerp((buf[2 * i, 0], buf[2 * i, 1], buf[2 * i, 2], buf[2 * i, 3]),
                              (buf[2 * i + 1, 0], buf[2 * i + 1, 1], buf[2 * i + 1, 2], buf[2 * i + 1, 3]), tk)
            buf[i, 0], buf[i, 1], buf[i, 2], buf[i, 3] = r
    return 0, (d0, d1, d2), (buf[0, 0], buf[0, 1], buf[0, 2], buf[0, 3])


@_nbj
def _frame(dp, q, st, gf, gi, poses, p, mode, clamp, iterations, out, qout, flags, buf):
    """One frame ``p`` of a query: MODE_LOOKUP (Δp → out[p, :3], q → qout[p]), MODE_INSIDE
    (flags only) or MODE_CORRECT (``iterations`` 0: the direct lookup, else the inverse
    lookup's fixed-point steps; the corrected pose → out[p])."""
    x, y, z, ux, uy, uz = poses[p, 0], poses[p, 1], poses[p, 2], poses[p, 3], poses[p, 4], poses[p, 5]
    if mode == MODE_INSIDE:
        flags[p] = _locate1(x, y, z, ux, uy, uz, gf, gi, False)[0]
        return
    if mode == MODE_LOOKUP:
        f, d, r = _lookup1(dp, q, st, gf, gi, x, y, z, ux, uy, uz, clamp, buf)
        flags[p] = f
        out[p, 0], out[p, 1], out[p, 2] = d
        qout[p, 0], qout[p, 1], qout[p, 2], qout[p, 3] = r
        return
    nu = math.sqrt(ux * ux + uy * uy + uz * uz)
    ul = (ux / nu, uy / nu, uz / nu)
    cx, cy, cz, cux, cuy, cuz = x, y, z, ux, uy, uz
    inverse = iterations > 0
    f = 0
    for _ in range(max(1, iterations)):
        f, d, r = _lookup1(dp, q, st, gf, gi, cx, cy, cz, cux, cuy, cuz, inverse, buf)
        cx, cy, cz = x + d[0], y + d[1], z + d[2]
        cux, cuy, cuz = nb_quat_rotate(r, ul)
    if inverse:
        f |= _locate1(cx, cy, cz, cux, cuy, cuz, gf, gi, False)[0]
    flags[p] = f
    if f:
        cx, cy, cz, cux, cuy, cuz = x, y, z, ux, uy, uz
    out[p, 0], out[p, 1], out[p, 2], out[p, 3], out[p, 4], out[p, 5] = cx, cy, cz, cux, cuy, cuz


@nb.njit(cache=True, nogil=True, parallel=True)
def _query_par(dp, q, st, gf, gi, poses, mode, clamp, iterations, out, qout, flags):
    for p in nb.prange(poses.shape[0]):
        _frame(dp, q, st, gf, gi, poses, p, mode, clamp, iterations, out, qout, flags, np.empty((32, 4)))


@_nbj
def _query_seq(dp, q, st, gf, gi, poses, mode, clamp, iterations, out, qout, flags):
    buf = np.empty((32, 4))
    for p in range(poses.shape[0]):
        _frame(dp, q, st, gf, gi, poses, p, mode, clamp, iterations, out, qout, flags, buf)


_PAR_FROM = 16  # frames from which a query runs a thread per frame
_NO_Q = np.empty((0, 4))  # qout of the modes that return no q


# --------------------------------------------------------------------------------------
# the query


class LookupTable:
    """A built table: ``grid``, Δp (nz, nx, ny, nθ, nφ, 3), q (…, 4), status (…) — numpy
    arrays or memory maps of the file — and the file's attributes."""

    def __init__(self, grid: LUTGrid, dp: np.ndarray, q: np.ndarray, status: np.ndarray,
                 attrs: dict | None = None, path: str | None = None) -> None:
        if dp.shape != grid.shape + (3,) or q.shape != grid.shape + (4,) or status.shape != grid.shape:
            raise ValueError(f"table arrays {dp.shape}, {q.shape}, {status.shape} do not fit the grid {grid.shape}")
        self.grid, self.attrs, self.path = grid, dict(attrs or {}), path
        self.dp, self.q, self.status = dp, q, status
        # plain ndarray views (of the memory map, when it is one): no subclass overhead per query
        self._dp = np.asarray(dp).reshape(-1, 3)
        self._q = np.asarray(q).reshape(-1, 4)
        self._st = np.asarray(status).reshape(-1)
        nz, nx, ny, nt, nf = grid.shape
        axes = (grid.z, grid.x, grid.y, grid.polar, grid.azimuth)
        # the grid as the kernels take it: starts and steps; counts, periodic, strides
        self._gf = np.array([a.start for a in axes] + [a.step for a in axes], dtype=np.float64)
        self._gi = np.array([a.n for a in axes] + [int(grid.azimuth.periodic)]
                            + [nx * ny * nt * nf, ny * nt * nf, nt * nf, nf], dtype=np.int64)

    # ------------------------------------------------------------ the query (compiled)
    def _run(self, poses, mode: int, clamp: bool = False, iterations: int = 0):
        pl = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 6)
        P = pl.shape[0]
        out = np.empty((P, 6))
        qout = np.empty((P, 4)) if mode == MODE_LOOKUP else _NO_Q
        flags = np.empty(P, dtype=np.uint8)
        fn = _query_par if P >= _PAR_FROM else _query_seq
        fn(self._dp, self._q, self._st, self._gf, self._gi, pl, mode, clamp, iterations, out, qout, flags)
        return out, qout, flags

    def lookup(self, poses, *, clamp: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The correction keyed at ``poses`` (P, 6) (true poses): Δp (P, 3), q (P, 4), flags
        (P,). A flagged pose gets Δp = 0, q = 1. ``clamp``: a pose beyond the grid takes the
        correction at the nearest point of the grid, unflagged (the inverse lookup's
        intermediate guesses)."""
        out, q, flags = self._run(poses, MODE_LOOKUP, clamp)
        return out[:, :3], q, flags

    def inside(self, poses) -> np.ndarray:
        """Flags (P,) of poses beyond the grid's box or angular range (0: inside)."""
        return self._run(poses, MODE_INSIDE)[2]

    def correct(self, poses_lm, *, inverse: bool = False, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Corrected poses (P, 6) and flags (P,) for LM estimates ``poses_lm`` (P, 6), eq. 6;
        a single pose (6,) gives a pose (6,) and one flag.

        Direct (default): the correction at the estimate, which must lie on the grid.
        ``inverse``: the fixed point ``p = p_LM + Δp(p, u)``, ``u = q(p, u) ⊗ u_LM``,
        ``iterations`` steps from the estimate (the first step is the direct lookup); the
        guesses on the way are looked up clamped to the grid (a true pose on the box's edge
        has estimates on either side), and the result must lie on the grid. A flagged pose
        is returned as given. Compiled: a plain loop below 16 frames, a thread per frame
        from 16."""
        single = np.ndim(poses_lm) == 1
        out, _, flags = self._run(poses_lm, MODE_CORRECT, False, max(1, int(iterations)) if inverse else 0)
        return (out[0], flags[0]) if single else (out, flags)
