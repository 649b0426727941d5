"""Adaptive Kalman filter for the 5-DoF pose stream of the localizer.

State (10 error coordinates, SI): position ``p`` (3, m) and velocity ``v`` (3, m/s) — a
constant-velocity model — and the magnet's axis ``u`` on the unit sphere with its angular
rate ``w`` (2, rad/s) in the axis' tangent plane — a constant-rate great circle.

**The axis never leaves the sphere.** The filter carries a rotation ``R = [e1 e2 u]``: the
axis and an orthonormal basis of its tangent plane. The axis part of the state is an
*error state* in that plane (δ along e1, e2, rad); a prediction moves ``u`` along the
geodesic ``exp_u(dt · w)`` and rotates ``e1, e2`` with it (parallel transport, so the
rate's coordinates stay what they were), an update injects δ by the same exponential map
and resets it to 0. No angles, hence no gimbal problem at the poles: the basis is carried,
not recomputed from ``u`` (``pirnet.pose.tangent_basis`` switches its helper axis on a
measure-zero set, which a carried basis never sees). Outputs give the covariance with the
basis it is in (``FilterOutput.cov``, ``.basis``), as ``LMResult.cov`` and ``.basis`` do.

**Time steps** are whatever the frames' times say: ``dt`` enters the transition and the
process noise, so a dropped frame is a longer prediction. The process noise is the
piecewise-constant white acceleration model (Bar-Shalom, "discretized white noise
acceleration"): an acceleration of σ ``accel_std_m_s2`` (m/s²), and an axis angular
acceleration of σ ``axis_accel_std_rad_s2`` (rad/s²), constant over each step. More than
``max_gap_s`` without a measurement (frames the tracker could not trust only predict)
restarts the filter at the next measurement (counted in ``resets``).

**Measurement** ``z = (p, u)`` with its 5×5 covariance in tangent coordinates (``LMResult
.cov[:5, :5]`` with ``LMResult.basis``: position, then the axis along ``tangent_basis``
e1, e2), re-expressed in the carried basis by transporting the measurement's basis to the
predicted axis; without one, the fixed ``meas_pos_std_m`` / ``meas_axis_std_rad``.

**Noise adaptation: covariance matching of the innovation sequence** (Mohamed & Schwarz
1999, "Adaptive Kalman filtering for INS/GPS", the innovation-based adaptive estimate
R̂ = Ĉ_ν − H P⁻ Hᵀ over a moving window), applied to R only and in each frame's *whitened*
coordinates, so that the LM's per-frame covariance keeps its shape and the filter learns a
5×5 multiplier Γ of it: with ``L Lᵀ = R_k`` the frame's nominal covariance,
ν̃ = L⁻¹ ν and M̃ = L⁻¹ H P⁻ Hᵀ L⁻ᵀ, Γ̂ = mean over the last ``window`` frames of
(ν̃ ν̃ᵀ − M̃), its eigenvalues clamped to [``scale_min``, ``scale_max``], and the filter uses
R_k' = L Γ Lᵀ. By default Γ is one scale γ I (γ = trace/5 of the same estimate): the LM's
covariance has the right shape when the noise is what grew, and a 5×5 matrix from a window
of 50 innovations has eigenvalues scattered by a factor of ~4 (Marchenko–Pastur), whose
smallest make the filter overconfident; ``adapt_matrix`` learns the full Γ where the shape
is wrong too (model error along some directions). A CRLB that is right gives Γ ≈ I; noise
that grows (or model error the CRLB does not know) raises Γ until the NIS is back at its
expectation, 5. Q is not adapted (adapting R and Q together from one innovation sequence
is not identifiable in general).

**Innovation gating.** NIS = νᵀ S⁻¹ ν against the χ²(5) quantile ``gate_probability``: a
frame beyond it is *rejected* (prediction only, the output is the prediction) and counted
(``gated``). This is what rejects interference spikes. A rejected innovation still enters
the adaptation window, clipped to the gate (Huber-like): one spike moves Γ by at most
gate/(5·window), while noise that really grew is learnt instead of being rejected for ever.
``max_gated_run`` rejections in a row mean the magnet is not where the filter thinks (a
jump, a lost track): the filter restarts at that measurement (``resets``).

Why not a library: filterpy (the one widely used Kalman package; 1.4.5 from 2018, a 2.0.0
in 2026 that still targets Python 2.7–3.6 and is, by its author, pedagogical) offers
linear/extended/unscented filters on a vector state. None of them carries a state on the
sphere (an error-state filter with a reset), per-frame measurement covariances in a moving
basis, or the whitened covariance matching above; wrapping one would leave only its
``P = F P Fᵀ + Q`` in use. The filter is 10 states of plain numpy instead, as documented
here and tested in tests/test_tracking.py.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from pirnet.pose import tangent_basis

__all__ = ["FilterConfig", "FilterOutput", "PoseFilter", "chi2_gate"]

DOF = 5  # measured: position 3, axis 2


@dataclass(frozen=True)
class FilterConfig:
    """Settings of :class:`PoseFilter`, SI. The defaults suit the bench: a capsule carried by
    the robot (accelerations of a fraction of 1 m/s²), frames at 50–200 Hz."""

    accel_std_m_s2: float = 0.2  # σ of the position's acceleration (process noise)
    axis_accel_std_rad_s2: float = 10.0  # σ of the axis' angular acceleration (process noise)
    meas_pos_std_m: float = 5e-4  # measurement σ per coordinate when no covariance is given
    meas_axis_std_rad: float = 1e-2  # measurement σ of the axis (each tangent direction), no covariance
    adapt: bool = True  # covariance matching of R (Mohamed & Schwarz 1999)
    adapt_matrix: bool = False  # learn a full 5×5 multiplier of R, not one scale
    window: int = 50  # innovations in the adaptation window
    scale_min: float = 1.0  # bounds of the learnt multiplier Γ of R (1: never below the CRLB)
    scale_max: float = 1e4
    gate_probability: float = 0.9999  # χ²(5) quantile of the innovation gate (1: no gate)
    max_gated_run: int = 10  # rejections in a row after which the filter restarts at the measurement
    max_gap_s: float = 0.5  # longer without a measurement restarts the filter
    init_speed_std_m_s: float = 0.1  # σ of the velocity at a (re)start
    init_axis_rate_std_rad_s: float = 2.0  # σ of the axis rate at a (re)start

    def __post_init__(self) -> None:
        positive = ("accel_std_m_s2", "axis_accel_std_rad_s2", "meas_pos_std_m", "meas_axis_std_rad",
                    "scale_min", "scale_max", "max_gap_s", "init_speed_std_m_s", "init_axis_rate_std_rad_s")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in positive and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"FilterConfig.{f.name} must be a positive number, got {v!r}")
        if not (isinstance(self.window, int) and self.window >= 2):
            raise ValueError(f"FilterConfig.window must be an integer >= 2, got {self.window!r}")
        if not (isinstance(self.max_gated_run, int) and self.max_gated_run >= 1):
            raise ValueError(f"FilterConfig.max_gated_run must be an integer >= 1, got {self.max_gated_run!r}")
        if not 0.5 <= self.gate_probability <= 1.0:
            raise ValueError(f"FilterConfig.gate_probability must be in [0.5, 1], got {self.gate_probability!r}")
        if self.scale_min > self.scale_max:
            raise ValueError("FilterConfig.scale_min must not exceed scale_max")

    @property
    def gate(self) -> float:
        """The NIS threshold (inf: no gate)."""
        return chi2_gate(self.gate_probability)


def chi2_gate(probability: float, dof: int = DOF) -> float:
    """The χ²(dof) quantile ``probability`` (inf for 1)."""
    if probability >= 1.0:
        return math.inf
    from scipy.stats import chi2

    return float(chi2.ppf(probability, dof))


@dataclass
class FilterOutput:
    """What the filter says after a frame: the pose (6, m and unit axis) and its 5×5
    covariance in tangent coordinates (position, then the axis along ``basis`` (2, 3):
    e1, e2 of the output axis' tangent plane, right-handed, as ``LMResult.cov`` with
    ``LMResult.basis``); the innovation (5: m, then rad along the predicted axis' basis;
    None when nothing was measured), its NIS (nan: none) and whether the frame was
    rejected by the gate."""

    pose6: np.ndarray
    cov: np.ndarray
    innovation: np.ndarray | None
    nis: float
    gated: bool
    basis: np.ndarray | None = None  # (2, 3) the basis of ``cov``'s axis part
    velocity_m_s: np.ndarray | None = None
    axis_rate_rad_s: float = 0.0
    r_scale: float = 1.0  # trace(Γ)/5: how much the adaptation scaled the measurement covariance
    restarted: bool = False  # the filter (re)started at this frame's measurement


# ------------------------------------------------------------------ sphere helpers


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b of two 3-vectors (np.cross costs ~20 µs of dispatch a call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rodrigues(k: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about the unit axis ``k``."""
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _geodesic_rotation(u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The rotation that moves ``u`` along the great circle of the tangent vector ``d``
    (|d| rad): ``R u = exp_u(d)``; identity for d = 0."""
    a = float(np.linalg.norm(d))
    if a < 1e-15:
        return np.eye(3)
    k = _cross(u, d / a)
    k /= np.linalg.norm(k)
    return _rodrigues(k, a)


def _arc_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest-arc rotation taking unit ``a`` to unit ``b`` (not antiparallel)."""
    v = _cross(a, b)
    c = float(a @ b)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + (K @ K) / (1.0 + c)


def _log(u: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The tangent vector at ``u`` (3,) pointing to ``z`` along the great circle, |·| = angle."""
    c = float(u @ z)
    s = z - c * u
    ns = float(np.linalg.norm(s))
    if ns < 1e-15:
        return np.zeros(3)
    return (math.atan2(ns, c) / ns) * s


def _orthonormalize(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    out = U @ Vt
    if np.linalg.det(out) < 0:  # cannot happen from a rotation, kept for safety
        U[:, -1] *= -1
        out = U @ Vt
    return out


def _sqrt_spd(C: np.ndarray, floor_rel: float = 1e-12) -> np.ndarray:
    """A square root L (L Lᵀ = C) of a symmetric covariance, its eigenvalues floored."""
    lam, V = np.linalg.eigh(0.5 * (C + C.T))
    top = max(float(lam.max()), 1e-300)
    return V * np.sqrt(np.maximum(lam, floor_rel * top))


_POS = slice(0, 3)
_VEL = slice(3, 6)
_AX = slice(6, 8)
_RATE = slice(8, 10)
_MEAS = np.r_[0:3, 6:8]  # the measured error coordinates


class PoseFilter:
    """The adaptive error-state Kalman filter of the module docstring.

    ``update(t_s, pose6, cov=None, basis=None)`` predicts to ``t_s`` and corrects with the
    measured pose (``cov`` 5×5 tangent covariance, in ``basis`` (2, 3) — default
    ``pirnet.pose.tangent_basis`` of the measured axis, the LM's); ``predict(t_s)`` moves
    the filter to ``t_s`` without a measurement (a frame that could not be solved);
    ``reset()`` forgets everything. Times must not go backwards. Counters: ``updates``,
    ``gated``, ``resets``."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()
        self._gate = self.config.gate
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the state, the adaptation and the counters."""
        self.t: float | None = None  # time of the state, s
        self.t_measured: float | None = None  # time of the last measurement the state took in, s
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)  # columns e1, e2, u
        self.w = np.zeros(2)
        self.P = np.eye(10)
        self.gamma = np.eye(DOF)
        self._window: deque = deque(maxlen=self.config.window)
        self._sum = np.zeros((DOF, DOF))
        self._gated_run = 0
        self.updates = 0
        self.gated = 0
        self.resets = 0

    @property
    def initialized(self) -> bool:
        return self.t is not None

    @property
    def axis(self) -> np.ndarray:
        return self.R[:, 2].copy()

    @property
    def r_scale(self) -> float:
        return float(np.trace(self.gamma) / DOF)

    def _restart(self, t_s: float, z_p: np.ndarray, z_u: np.ndarray, Rm: np.ndarray, basis: np.ndarray) -> None:
        """State at the measurement (covariance ``Rm`` in ``basis`` (2, 3) at ``z_u``); the
        adaptation is kept."""
        c = self.config
        self.t = self.t_measured = float(t_s)
        self.p = z_p.copy()
        self.v = np.zeros(3)
        e1 = basis[0] - (basis[0] @ z_u) * z_u
        e1 /= np.linalg.norm(e1)
        e2 = _cross(z_u, e1)
        if float(e2 @ basis[1]) < 0:  # the covariance's axis coordinates would change sign
            raise ValueError("the measurement's tangent basis must be right-handed (e1 × e2 = axis)")
        self.R = np.column_stack([e1, e2, z_u])
        self.w = np.zeros(2)
        self.P = np.zeros((10, 10))
        self.P[np.ix_(_MEAS, _MEAS)] = Rm
        self.P[_VEL, _VEL] = np.eye(3) * c.init_speed_std_m_s ** 2
        self.P[_RATE, _RATE] = np.eye(2) * c.init_axis_rate_std_rad_s ** 2
        self._gated_run = 0

    def _fixed_R(self) -> np.ndarray:
        c = self.config
        return np.diag([c.meas_pos_std_m ** 2] * 3 + [c.meas_axis_std_rad ** 2] * 2)

    # ------------------------------------------------------------------ prediction
    def _propagate(self, dt: float) -> None:
        if dt <= 0.0:
            return
        c = self.config
        self.p = self.p + self.v * dt
        d = dt * (self.R[:, :2] @ self.w)
        self.R = _geodesic_rotation(self.R[:, 2], d) @ self.R
        F = np.eye(10)
        F[_POS, _VEL] = np.eye(3) * dt
        F[_AX, _RATE] = np.eye(2) * dt
        Q = np.zeros((10, 10))
        for (a, b), s in (((_POS, _VEL), c.accel_std_m_s2), ((_AX, _RATE), c.axis_accel_std_rad_s2)):
            n = a.stop - a.start
            q = s * s
            Q[a, a] = np.eye(n) * q * dt ** 4 / 4.0
            Q[a, b] = Q[b, a] = np.eye(n) * q * dt ** 3 / 2.0
            Q[b, b] = np.eye(n) * q * dt ** 2
        self.P = F @ self.P @ F.T + Q
        self.P = 0.5 * (self.P + self.P.T)

    def _advance(self, t_s: float) -> bool:
        """Move the state to ``t_s``; False when it is over ``max_gap_s`` since the last
        measurement (too long to predict over)."""
        assert self.t is not None and self.t_measured is not None  # the callers check `initialized`
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"time must be finite, got {t_s!r}")
        if t_s < self.t:
            raise ValueError(f"time went backwards: {t_s!r} s after {self.t!r} s")
        dt = t_s - self.t
        if t_s - self.t_measured > self.config.max_gap_s:
            return False
        self._propagate(dt)
        self.t = t_s
        if self.updates % 64 == 0:
            self.R = _orthonormalize(self.R)
        return True

    def predict(self, t_s: float) -> FilterOutput:
        """The state moved to ``t_s`` without a measurement. Before the first update, or
        past ``max_gap_s`` since the last measurement, there is nothing to predict: ValueError."""
        if not self.initialized:
            raise ValueError("the filter has no state yet: update it with a measurement first")
        assert self.t_measured is not None  # set with self.t (initialized)
        if not self._advance(t_s):
            raise ValueError(f"{float(t_s) - self.t_measured:.3g} s since the last measurement: over "
                             f"max_gap_s ({self.config.max_gap_s:g} s), nothing to predict")
        return self._output(None, math.nan, False)

    # ------------------------------------------------------------------ update
    def _measurement_R(self, cov, basis, z_u: np.ndarray) -> np.ndarray:
        """The measurement covariance in the carried basis at the predicted axis."""
        if cov is None:
            return self._fixed_R()
        C = np.asarray(cov, dtype=np.float64)[:DOF, :DOF]
        if C.shape != (DOF, DOF) or not np.isfinite(C).all():
            return self._fixed_R()
        if basis is None:
            b1, b2 = tangent_basis(z_u)
        else:  # in the tangent plane of z_u (a LUT-corrected axis is not quite the LM's)
            b1 = np.asarray(basis, float)[0]
            b1 = b1 - (b1 @ z_u) * z_u
            b1 = b1 / np.linalg.norm(b1)
            b2 = _cross(z_u, b1)
        u = self.R[:, 2]
        if float(z_u @ u) > -0.9:  # transport the measurement's basis to the predicted axis
            A = _arc_rotation(z_u, u)
            b1, b2 = A @ b1, A @ b2
        T = self.R[:, :2].T @ np.column_stack([b1, b2])  # (2, 2): carried coords of b1, b2
        J = np.eye(DOF)
        J[3:, 3:] = T
        return J @ C @ J.T

    def update(self, t_s: float, pose6, cov=None, basis=None) -> FilterOutput:
        """Predict to ``t_s``, then correct with the measured ``pose6`` (6,) and its 5×5
        tangent covariance ``cov`` in ``basis`` (2, 3) (None: the config's fixed σ). The
        first frame, one after a gap over ``max_gap_s`` or after ``max_gated_run`` rejections
        in a row (re)starts the filter at the measurement."""
        z = np.asarray(pose6, dtype=np.float64).reshape(6)
        if not np.isfinite(z).all():
            raise ValueError("the measured pose is not finite")
        z_p = z[:3].copy()
        z_u = z[3:] / np.linalg.norm(z[3:])
        if not self.initialized or not self._advance(t_s):
            self.resets += int(self.initialized)
            self._restart(t_s, z_p, z_u, *self._own_R(cov, basis, z_u))
            self.updates += 1
            return self._output(None, math.nan, False, restarted=True)
        R0 = self._measurement_R(cov, basis, z_u)
        L = _sqrt_spd(R0)
        Rk = L @ self.gamma @ L.T if self.config.adapt else R0
        u = self.R[:, 2]
        y = np.concatenate([z_p - self.p, self.R[:, :2].T @ _log(u, z_u)])
        HPH = self.P[np.ix_(_MEAS, _MEAS)]
        S = HPH + Rk
        S = 0.5 * (S + S.T)
        Sinv_y = np.linalg.solve(S, y)
        nis = float(y @ Sinv_y)
        gated = not nis <= self._gate
        if self.config.adapt:
            self._learn(L, y, HPH, nis)
        if gated:
            self.gated += 1
            self._gated_run += 1
            if self._gated_run >= self.config.max_gated_run:
                self._restart(t_s, z_p, z_u, *self._own_R(cov, basis, z_u))
                self.resets += 1
                self.updates += 1
                return self._output(y, nis, True, restarted=True)
            return self._output(y, nis, True)
        self._gated_run = 0
        PHt = self.P[:, _MEAS]
        K = np.linalg.solve(S, PHt.T).T  # (10, 5)
        dx = K @ y
        IKH = np.eye(10)
        IKH[:, _MEAS] -= K
        self.P = IKH @ self.P @ IKH.T + K @ Rk @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.p = self.p + dx[_POS]
        self.v = self.v + dx[_VEL]
        self.R = _geodesic_rotation(u, self.R[:, :2] @ dx[_AX]) @ self.R
        self.w = self.w + dx[_RATE]
        self.t_measured = self.t
        self.updates += 1
        return self._output(y, nis, False)

    def _own_R(self, cov, basis, z_u) -> tuple[np.ndarray, np.ndarray]:
        """The measurement covariance (adapted by Γ) in the measurement's own basis, and that
        basis: what a restart carries."""
        C = None if cov is None else np.asarray(cov, dtype=np.float64)[:DOF, :DOF]
        if C is None or C.shape != (DOF, DOF) or not np.isfinite(C).all():
            C, basis = self._fixed_R(), None
        b = np.array(tangent_basis(z_u)) if basis is None else np.asarray(basis, float)[:2]
        if self.config.adapt:
            L = _sqrt_spd(C)
            C = L @ self.gamma @ L.T
        return C, b

    def _learn(self, L: np.ndarray, y: np.ndarray, HPH: np.ndarray, nis: float) -> None:
        """Covariance matching in the frame's whitened coordinates (module docstring)."""
        Linv = np.linalg.inv(L)
        yw = Linv @ y
        if nis > self._gate:  # an outlier enters clipped to the gate
            yw = yw * math.sqrt(self._gate / nis)
        M = Linv @ HPH @ Linv.T
        if len(self._window) == self._window.maxlen:
            self._sum -= self._window[0]
        term = np.outer(yw, yw) - M
        self._window.append(term)
        self._sum += term
        if len(self._window) < max(5, self.config.window // 3):
            return
        G = self._sum / len(self._window)
        lo, hi = self.config.scale_min, self.config.scale_max
        if not self.config.adapt_matrix:  # one scale: 5× the samples of each of the matrix' terms
            self.gamma = np.eye(DOF) * min(max(float(np.trace(G)) / DOF, lo), hi)
            return
        lam, V = np.linalg.eigh(0.5 * (G + G.T))
        self.gamma = (V * np.clip(lam, lo, hi)) @ V.T

    # ------------------------------------------------------------------ output
    def _output(self, y, nis: float, gated: bool, restarted: bool = False) -> FilterOutput:
        return FilterOutput(pose6=np.concatenate([self.p, self.R[:, 2]]), cov=self.P[np.ix_(_MEAS, _MEAS)].copy(),
                            basis=self.R[:, :2].T.copy(), innovation=None if y is None else y.copy(),
                            nis=nis, gated=gated, velocity_m_s=self.v.copy(),
                            axis_rate_rad_s=float(np.linalg.norm(self.w)), r_scale=self.r_scale,
                            restarted=restarted)
