"""Batched 5-DoF Levenberg–Marquardt over any forward model.

State of one frame (ambient): position (3), unit axis (3), optionally a uniform background
field in the array frame (3) and a moment scale (1). The model predicts

    B_pred = scale · F(pose) + R_iᵀ b

and LM minimises ½‖W (B_pred − B_meas)‖², W = 1/σ per reading (0 for invalid readings).

The axis is updated in the tangent plane of the sphere (``u ← normalize(u + e1 δ1 + e2 δ2)``),
so there are 5 (+3 +1) free parameters and no singularity at the poles. Damping follows
Nielsen's gain-ratio rule with Marquardt's diagonal scaling, which makes the step
independent of the parameters' units.

One algorithm, two drivers over the same compiled step functions (:mod:`pirnet.lm_kernels`:
``_build``, ``_propose``, ``_update``):

* the dipole model runs entirely compiled, one frame per thread (the fast path, used for
  single-frame latency and batched throughput);
* any other :class:`~pirnet.forward.ForwardModel` (augmented physics, PIRNet) is evaluated
  batched from Python once per iteration, and the same step functions update every frame.

Cold starts need no nearby guess: :mod:`pirnet.seed` scores a coarse grid of positions in
closed form (the field is linear in the moment vector), and LM is started from the best
few; a warm start (previous frame) is tried first when given, with the cold start as its
fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .forward import DipoleModel, ForwardModel
from .lm_kernels import (basis_batch, build_batch, invert_batch, propose_batch, solve_dipole_par, solve_dipole_seq,
                         update_batch)
from .seed import SeedGrid

NOMINAL_SIGMA_T = 1e-7  # residual scale when the noise is not given (0.1 µT)

@dataclass(frozen=True)
class LMOptions:
    max_iter: int = 60
    estimate_background: bool = False
    estimate_scale: bool = False
    n_starts: int = 3
    lambda0: float = 1e-3
    ftol: float = 1e-12  # relative cost decrease under which an accepted step ends the solve
    chi2_accept: float = 10.0  # reduced χ² below which the first start is not second-guessed


@dataclass
class LMResult:
    pose: np.ndarray  # (P, 6)
    background: np.ndarray | None  # (P, 3) array frame, T
    scale: np.ndarray | None  # (P,)
    iterations: np.ndarray  # (P,) total LM iterations over the starts tried
    converged: np.ndarray  # (P,) bool
    cost: np.ndarray  # (P,) ½ Σ (r/σ)²
    rms_T: np.ndarray  # (P,) RMS of the residual over the valid readings, T
    cov: np.ndarray  # (P, n, n) covariance in tangent coordinates (pos 3, axis 2, bg 3, scale 1)
    basis: np.ndarray  # (P, 2, 3) the tangent basis (e1, e2) of the axis at the solution
    n_valid: np.ndarray  # (P,) readings used
    noise_known: bool

    @property
    def pos_cov(self) -> np.ndarray:
        return self.cov[:, :3, :3]

    @property
    def pos_std_m(self) -> np.ndarray:
        """√trace of the position covariance: the expected RMS position error (the CRLB
        when the noise was given)."""
        return np.sqrt(np.trace(self.pos_cov, axis1=1, axis2=2))

    @property
    def ori_std_rad(self) -> np.ndarray:
        """√trace of the axis covariance in the tangent plane: expected RMS angle error."""
        return np.sqrt(np.trace(self.cov[:, 3:5, 3:5], axis1=1, axis2=2))

    @property
    def reduced_chi2(self) -> np.ndarray:
        dof = np.maximum(self.n_valid - self.cov.shape[1], 1)
        return 2.0 * self.cost / dof

    def __len__(self) -> int:
        return self.pose.shape[0]


# --------------------------------------------------------------------------------------
# public API


def _weights(B: np.ndarray, noise_T, valid) -> tuple[np.ndarray, bool, bool]:
    """1/σ per reading (P, 3N), 0 for invalid or non-finite readings; noise known; B finite."""
    P, N = B.shape[0], B.shape[1]
    known = noise_T is not None
    sig = np.asarray(noise_T if known else NOMINAL_SIGMA_T, dtype=np.float64)
    if sig.ndim == 0:
        w = np.full((P, N, 3), 1.0 / float(sig))
    else:
        w = np.empty((P, N, 3))
        np.divide(1.0, sig, out=w)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        w *= v[..., None] if v.ndim == 2 else v
    finite = bool(np.isfinite(B).all())
    if not finite:
        w[~np.isfinite(B)] = 0.0
    return w.reshape(P, 3 * N), known, finite


def _warm_states(x0, P: int, nx: int) -> np.ndarray:
    """Warm starts (P, nx) from poses (P, 6) or full states; nuisance defaults 0 / 1."""
    x0 = np.asarray(x0, dtype=np.float64).reshape(P, -1)
    warm = np.zeros((P, nx))
    k = min(nx, x0.shape[1])
    warm[:, :k] = x0[:, :k]
    if x0.shape[1] < nx and nx in (7, 10):
        warm[:, nx - 1] = 1.0
    return warm


def solve(
    model: ForwardModel,
    B: np.ndarray,
    *,
    noise_T=None,
    valid=None,
    x0=None,
    options: LMOptions = LMOptions(),
    seeder: SeedGrid | None = None,
    force_generic: bool = False,
) -> LMResult:
    """Localize every frame of ``B`` (P, N, 3) (a single frame (N, 3) is accepted too).

    ``noise_T``: σ per reading (scalar, (N, 3) or (P, N, 3)); when None the covariance is
    scaled by the residual variance instead of being the Cramér–Rao bound.
    ``valid``: (P, N) or (P, N, 3) mask of readings to use (saturated sensors: False).
    ``x0``: warm start (P, 6) or (P, nx), tried before the cold-start seeds; when it does
    not converge to an acceptable χ² the cold-start seeds follow.
    """
    B = np.asarray(B, dtype=np.float64)
    if B.ndim == 2:
        B = B[None]
        if valid is not None:
            valid = np.asarray(valid)[None]
    P, N = B.shape[:2]
    w, known, finite = _weights(B, noise_T, valid)
    bm = np.ascontiguousarray(B.reshape(P, 3 * N) if finite else np.nan_to_num(B.reshape(P, 3 * N)))
    use_bg, use_scale = options.estimate_background, options.estimate_scale
    nx = 6 + 3 * use_bg + use_scale
    n = nx - 1
    seeder = seeder or SeedGrid.default(model.array, model.moment, use_bg)
    if seeder.with_background != use_bg:
        raise ValueError("seeder background setting does not match the LM options")
    warm = _warm_states(x0, P, nx) if x0 is not None else np.zeros((1, nx))
    x_out = np.empty((P, nx))
    st_out = np.zeros((P, 3))
    cov = np.empty((P, n, n))
    aux = np.zeros((P, 2))
    arr = model.array
    rot = arr.rotations if arr.rotations is not None else _NO_ROT
    has_rot = arr.rotations is not None
    if isinstance(model, DipoleModel) and not force_generic:
        if P >= 16:  # one BLAS product scores every frame against every grid position
            Y, uniform = seeder.projections(bm, w)
            fn = solve_dipole_par
        else:  # a few frames: scored inside the compiled call
            Y, uniform = _EMPTY_Y, _EMPTY_U
            fn = solve_dipole_seq
        fn(bm, w, Y, uniform, seeder.Q, warm, x0 is not None, seeder.G, seeder.Rinv, seeder.centers,
           min(options.n_starts, seeder.centers.shape[0]), arr.positions, rot, has_rot,
           float(model.moment), use_bg, use_scale, options.max_iter, options.lambda0,
           options.ftol, options.chi2_accept, x_out, st_out, cov, aux)
    else:
        # a model with pose-independent terms (background, offsets) states them, so that the
        # closed-form seeds, which assume a pure dipole, see the magnet's field alone
        static = getattr(model, "static_reading", None)
        bs = bm if static is None else np.ascontiguousarray(bm - np.asarray(static()).reshape(1, -1))
        seeds = seeder.states(bs, w, options.n_starts, use_bg, use_scale)
        if x0 is not None:
            seeds = np.concatenate([warm[:, None], seeds], axis=1)
        _generic(model, bm, w, seeds, rot, has_rot, options, x_out, st_out, cov, aux)
    ss, nv = aux[:, 0], aux[:, 1]
    if not known:
        cov *= (2.0 * st_out[:, 0] / np.maximum(nv - n, 1))[:, None, None]
    basis = np.empty((P, 2, 3))
    basis_batch(x_out, basis)
    si = 6 + 3 * use_bg
    return LMResult(
        pose=x_out[:, :6].copy(),
        background=x_out[:, 6:9].copy() if use_bg else None,
        scale=x_out[:, si].copy() if use_scale else None,
        iterations=st_out[:, 2].astype(np.int64),
        converged=st_out[:, 1] == 1.0,
        cost=st_out[:, 0].copy(),
        rms_T=np.sqrt(ss / np.maximum(nv, 1)),
        cov=cov,
        basis=basis,
        n_valid=nv.astype(np.int64),
        noise_known=known,
    )


_NO_ROT = np.zeros((1, 3, 3))
_EMPTY_Y = np.zeros((0, 1))
_EMPTY_U = np.zeros(0, dtype=np.bool_)


def _generic(model, bm, w, seeds, rot, has_rot, opts, x_out, st_out, cov_out, aux_out):
    """Python-batched driver: the model is evaluated for all active frames at once, and the
    same compiled step functions as the dipole path update every frame."""
    P, S, nx = seeds.shape
    n = nx - 1
    best = np.full(P, np.inf)
    total_it = np.zeros(P)
    todo = np.arange(P)
    use_bg, use_scale = opts.estimate_background, opts.estimate_scale

    def evaluate(X, idx):
        F, Jp = model.field_and_jacobian(X[:, :6])
        m = X.shape[0]
        A, g = np.empty((m, n, n)), np.empty((m, n))
        cost, ss, nv = np.empty(m), np.empty(m), np.empty(m, dtype=np.int64)
        build_batch(np.ascontiguousarray(F, dtype=np.float64),
                     np.ascontiguousarray(Jp, dtype=np.float64), X, bm[idx], w[idx], rot,
                     has_rot, use_bg, use_scale, A, g, cost, ss, nv)
        return A, g, cost, ss, nv

    for s in range(S):
        if todo.size == 0:
            break
        X = np.ascontiguousarray(seeds[todo, s])
        A, g, cost, ss, nv = evaluate(X, todo)
        st = np.zeros((todo.size, 6))
        st[:, 0] = cost
        st[:, 1] = opts.lambda0
        st[:, 2] = 2.0
        st[nv <= n, 3] = 1.0
        while True:
            act = np.flatnonzero((st[:, 3] == 0.0) & (st[:, 5] < opts.max_iter))
            if act.size == 0:
                break
            Xc = np.empty((act.size, nx))
            pred = np.empty(act.size)
            propose_batch(X[act], A[act], g[act], st[act, 1].copy(), Xc, pred)
            cc = np.full(act.size, np.inf)
            ok = np.flatnonzero(pred > 0.0)
            Ac = np.empty((act.size, n, n))
            gc = np.empty((act.size, n))
            ssc = np.zeros(act.size)
            if ok.size:
                Ac[ok], gc[ok], cc[ok], ssc[ok], _ = evaluate(np.ascontiguousarray(Xc[ok]),
                                                              todo[act[ok]])
            sub = st[act]
            accepted = np.zeros(act.size, dtype=np.bool_)
            update_batch(sub, cc, pred, opts.ftol, accepted)
            st[act] = sub
            acc = act[accepted]
            X[acc], A[acc], g[acc], ss[acc] = Xc[accepted], Ac[accepted], gc[accepted], ssc[accepted]
        total_it[todo] += st[:, 5]
        better = st[:, 0] < best[todo]
        idx = todo[better]
        best[idx] = st[better, 0]
        x_out[idx] = X[better]
        st_out[idx, 0] = st[better, 0]
        st_out[idx, 1] = st[better, 4]
        aux_out[idx, 0] = ss[better]
        aux_out[idx, 1] = nv[better]
        cv = np.empty((int(better.sum()), n, n))
        invert_batch(np.ascontiguousarray(A[better]), cv)
        cov_out[idx] = cv
        good = (st[:, 4] == 1.0) & (2.0 * st[:, 0] / np.maximum(nv - n, 1) < opts.chi2_accept)
        todo = todo[~good]
    st_out[:, 2] = total_it
