"""Fitting effects of the catalog on training configurations, scoring them on held-out ones.

Parameters are fitted with the poses held at the ground truth (the tracker's), by
Levenberg–Marquardt on the whitened residual W·(B_model(p_gt; θ) − B̄). Each effect's
Jacobian with respect to its own block is taken by central differences of the one forward
model (:class:`pirnet.augmented.Physics`). Per-sensor blocks are differenced for all sensors
at once (a sensor's parameters move only its own readings), so an N × 3 block costs six
evaluations, not 6N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib.diagnosis.data import DiagnosisData
from pirnet.augmented import PER_SENSOR, Physics, n_params

#: central-difference step per effect (parameter units)
FD_STEP = {
    "background": 1e-8, "sensor_offset": 1e-8, "sensor_gain": 1e-5, "sensor_misalignment": 1e-5,
    "sensor_position": 1e-6, "array_pose": np.r_[np.full(3, 1e-6), np.full(3, 1e-5)],
    "moment_scale": 1e-5, "magnet_offset": 1e-6, "magnetization_tilt": 1e-5,
    "ferromagnetic": np.r_[np.full(3, 1e-5), 1e-4], "saturation": 1e-4,
    "temperature_drift": np.r_[1e-5, np.full(3, 1e-9)],
}


def applicable(effect: str, d: DiagnosisData) -> str | None:
    """None if the effect can be fitted on this data, else why not."""
    ds = d.ds
    if effect == "magnetization_tilt" and d.ctx.body_R is None:
        return "needs the body's roll (/configs/body_quat_wxyz)"
    if effect == "finite_size" and ds.magnet.shape not in ("ring", "cylinder", "stack"):
        return f"no finite geometry for a {ds.magnet.shape!r} magnet"
    if effect == "saturation" and not ds.array.full_scale_T:
        return "the file gives no full scale (/array@full_scale_T)"
    if effect == "temperature_drift" and d.ctx.temperature_C is None:
        return "neither temperature nor time varies"
    if effect == "temperature_drift" and np.ptp(d.ctx.temperature_C) <= 0:
        return "temperature does not vary over the run"
    return None


def initial(effect: str, d: DiagnosisData, base: Physics, idx: np.ndarray) -> np.ndarray:
    k = n_params(effect, d.ds.array.n, d.ctx.body_R is not None)
    x = np.zeros(k)
    if effect == "ferromagnetic":
        x = _ferro_seed(d, base, idx)
    return x


def _ferro_seed(d: DiagnosisData, base: Physics, idx: np.ndarray) -> np.ndarray:
    """Best place for an induced dipole on a grid around the array, closed form in volume."""
    pos = d.ds.array.positions
    half = max(float(np.abs(pos[:, :2]).max()), 0.05)
    xs = np.linspace(-2.0 * half, 2.0 * half, 9)
    zs = np.array([-0.5, -0.2, 0.2]) * half
    grid = np.stack(np.meshgrid(xs, xs, zs, indexing="ij"), -1).reshape(-1, 3)
    b0 = base.predict(d.pose[idx], d.ctx.take(idx))
    r = b0 - d.B[idx]
    w = d.w[idx]
    best, best_x = 0.0, np.r_[grid[0], math.log(1e-7)]
    for q in grid:
        trial = base.with_params({**base.params, "ferromagnetic": np.r_[q, 0.0]})  # v = 1 m³
        g = trial.predict(d.pose[idx], d.ctx.take(idx)) - b0
        a = np.sum(w**2 * g * g)
        if a <= 0:
            continue
        v = -np.sum(w**2 * g * r) / a
        if v <= 0:
            continue
        gain = v * v * a  # χ² decrease of the best volume at this place
        if gain > best:
            best, best_x = gain, np.r_[q, math.log(v)]
    return best_x


@dataclass
class Fit:
    physics: Physics
    cost: float
    iterations: int


def sensor_columns(phys: Physics, effect: str, d: DiagnosisData, idx: np.ndarray) -> np.ndarray:
    """A per-sensor block's whitened Jacobian, compactly: (len(idx), N, 3, 3), [c, i, b, a] =
    ∂ reading (c, i, b) / ∂ parameter (i, a) — sensor i's parameters move only its readings."""
    x0 = phys.params[effect].reshape(-1, 3)
    ctx = d.ctx.take(idx)
    poses = d.pose[idx]
    h = np.broadcast_to(np.asarray(FD_STEP.get(effect, 1e-6), float), (3,))
    w = d.w[idx]
    out = np.empty(w.shape + (3,))
    for a in range(3):
        xp, xm = x0.copy(), x0.copy()
        xp[:, a] += h[a]
        xm[:, a] -= h[a]
        dp = phys.with_params({**phys.params, effect: xp.reshape(-1)}).predict(poses, ctx)
        dm = phys.with_params({**phys.params, effect: xm.reshape(-1)}).predict(poses, ctx)
        out[..., a] = (dp - dm) / (2 * h[a]) * w
    return out


def _global_columns(phys: Physics, effect: str, d: DiagnosisData, idx: np.ndarray) -> np.ndarray:
    x0 = phys.params[effect]
    k = x0.size
    ctx = d.ctx.take(idx)
    poses = d.pose[idx]
    h = np.broadcast_to(np.asarray(FD_STEP.get(effect, 1e-6), float), (k,))
    w = d.w[idx]
    J = np.zeros((w.size, k))
    for j in range(k):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h[j]
        xm[j] -= h[j]
        dp = phys.with_params({**phys.params, effect: xp}).predict(poses, ctx)
        dm = phys.with_params({**phys.params, effect: xm}).predict(poses, ctx)
        J[:, j] = ((dp - dm) / (2 * h[j]) * w).reshape(-1)
    return J


def jacobian(phys: Physics, effect: str, d: DiagnosisData, idx: np.ndarray) -> np.ndarray:
    """∂ readings / ∂ block: (len(idx)·N·3, k), whitened."""
    if effect not in PER_SENSOR:
        return _global_columns(phys, effect, d, idx)
    N = d.ds.array.n
    Jc = sensor_columns(phys, effect, d, idx)
    J = np.zeros((len(idx) * N * 3, 3 * N))
    on = np.arange(N)
    J.reshape(len(idx), N, 3, N, 3)[:, on, :, on, :] = Jc.transpose(1, 0, 2, 3)
    return J


def normal_equations(phys: Physics, free: list[str], d: DiagnosisData, idx: np.ndarray,
                     r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """JᵀJ and Jᵀr of the whitened Jacobian of the blocks ``free`` (in that order) at the
    whitened residual r, without forming the per-sensor blocks densely: their products are
    taken sensor by sensor (:func:`sensor_columns`), N × fewer operations than the dense
    product, which otherwise dominates the fit on 15 000 readings and 200 parameters."""
    C, N = len(idx), d.ds.array.n
    sizes = [phys.params[e].size for e in free]
    offsets = np.cumsum([0] + sizes)[:-1]
    K = int(sum(sizes))
    A, g = np.zeros((K, K)), np.zeros(K)
    r = r.reshape(-1)
    glob = [(o, k, e) for e, o, k in zip(free, offsets, sizes) if e not in PER_SENSOR]
    per = [(o, e) for e, o in zip(free, offsets) if e in PER_SENSOR]
    Jg = gi = None
    if glob:
        Jg = np.concatenate([_global_columns(phys, e, d, idx) for _, _, e in glob], axis=1)
        gi = np.concatenate([np.arange(o, o + k) for o, k, _ in glob])
        A[np.ix_(gi, gi)] = Jg.T @ Jg
        g[gi] = Jg.T @ r
    if per:
        Jp = np.concatenate([sensor_columns(phys, e, d, idx) for _, e in per], axis=3)  # (C, N, 3, m)
        # cols[i, j]: the dense column of the j-th per-sensor parameter of sensor i
        cols = np.stack([np.concatenate([o + 3 * i + np.arange(3) for o, _ in per]) for i in range(N)])
        A[cols[:, :, None], cols[:, None, :]] = np.einsum("cnbk,cnbl->nkl", Jp, Jp)
        g[cols] = np.einsum("cnbk,cnb->nk", Jp, r.reshape(C, N, 3))
        if glob:
            Agp = np.einsum("cnbg,cnbk->ngk", Jg.reshape(C, N, 3, -1), Jp)  # (N, g, m)
            A[gi[None, :, None], cols[:, None, :]] = Agp
            A[cols[:, :, None], gi[None, None, :]] = Agp.transpose(0, 2, 1)
    return A, g


def residual(phys: Physics, d: DiagnosisData, idx: np.ndarray) -> np.ndarray:
    """Whitened residual (len(idx), N, 3) of the model at the ground-truth poses."""
    return (phys.predict(d.pose[idx], d.ctx.take(idx)) - d.B[idx]) * d.w[idx]


def fit(base: Physics, effects: list[str], d: DiagnosisData, idx: np.ndarray,
        max_iter: int = 12) -> Fit:
    """Fit the blocks of ``effects`` jointly (others in ``base`` held), LM in θ."""
    params = {**base.params}
    for e in effects:
        if e not in params:
            params[e] = initial(e, d, base.with_params(params), idx)
    phys = base.with_params(params)
    free = [e for e in effects if params[e].size]
    r = residual(phys, d, idx).reshape(-1)
    cost = 0.5 * float(r @ r)
    if not free:
        return Fit(phys, cost, 0)
    lam = 1e-6
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        A, g = normal_equations(phys, free, d, idx, r)
        D = np.maximum(np.diag(A), 1e-30)
        improved = False
        for _ in range(8):
            try:
                step = -np.linalg.solve(A + lam * np.diag(D), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = _apply(phys, free, step)
            rt = residual(trial, d, idx).reshape(-1)
            ct = 0.5 * float(rt @ rt)
            if ct < cost:
                rel = (cost - ct) / max(cost, 1e-300)
                phys, r, cost = trial, rt, ct
                lam = max(lam / 10, 1e-12)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-7:
            break
    return Fit(phys, cost, it)


def _apply(phys: Physics, free: list[str], step: np.ndarray) -> Physics:
    params = {**phys.params}
    k = 0
    for e in free:
        n = params[e].size
        params[e] = params[e] + step[k:k + n]
        k += n
    return phys.with_params(params)


def column_space(phys: Physics, effect: str, d: DiagnosisData, idx: np.ndarray) -> np.ndarray | None:
    """Orthonormal basis of the effect's whitened Jacobian columns at the current model."""
    params = {**phys.params}
    if effect not in params:
        params[effect] = initial(effect, d, phys, idx) if effect == "ferromagnetic" else \
            np.zeros(n_params(effect, d.ds.array.n, d.ctx.body_R is not None))
    p2 = phys.with_params(params)
    if params[effect].size == 0:
        # a switch: its "direction" is the change it makes
        v = (p2.predict(d.pose[idx], d.ctx.take(idx)) - phys.predict(d.pose[idx], d.ctx.take(idx)))
        v = (v * d.w[idx]).reshape(-1, 1)
    else:
        v = jacobian(p2, effect, d, idx)
    keep = np.linalg.norm(v, axis=0) > 0
    if not keep.any():
        return None
    q, s, _ = np.linalg.svd(v[:, keep], full_matrices=False)
    return q[:, s > s[0] * 1e-9]


def max_canonical_correlation(qa: np.ndarray | None, qb: np.ndarray | None) -> float:
    if qa is None or qb is None:
        return 0.0
    return float(np.linalg.svd(qa.T @ qb, compute_uv=False)[0])
