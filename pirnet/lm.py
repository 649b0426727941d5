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
``_build``, ``_propose``, ``_update``) and the same multi-start acceptance rule
(:class:`LMOptions`):

* a model with a compiled core (the dipole, the augmented physics, PIRNet over either;
  :class:`~pirnet.forward.CompiledCore`) runs entirely compiled, one frame per thread (the
  fast path, used for single-frame latency and batched throughput); what the core leaves out
  (PIRNet's ΔB; the finite magnet is a tabulated core effect) is linearised at the solution and the solve
  repeated until the pose stops moving (:func:`_compiled`);
* any other :class:`~pirnet.forward.ForwardModel` — or any model with ``force_generic`` — is
  evaluated batched from Python once per iteration, and the same step functions update every
  frame.

Cold starts need no nearby guess: :mod:`pirnet.seed` scores a coarse grid of positions in
closed form (the field is linear in the moment vector), and LM is started from the best
few; a warm start (previous frame) is tried first when given, with the cold start as its
fallback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .forward import CompiledCore, ForwardModel, Remainder, _remainder_arrays
from .lm_kernels import (
    F_RIN,
    F_ROUT,
    basis_batch,
    build_batch,
    invert_batch,
    propose_batch,
    solve_core_par,
    solve_core_seq,
    solve_frame,
    start_accepted,
    update_batch,
)
from .lm_passes import Passes, commit_pass
from .seed import SeedGrid

NOMINAL_SIGMA_T = 1e-7  # residual scale when the noise is not given (0.1 µT)

@dataclass(frozen=True)
class LMOptions:
    """Solver settings.

    **Multi-start acceptance.** The starts (warm start, then the ``n_starts`` best seeds) are
    tried in turn; a converged start ends the search when any of these holds
    (:func:`pirnet.lm_kernels.start_accepted`, the same rule in both drivers):

    * its reduced χ² is below ``chi2_accept`` — it fits to the noise (``chi2_accept=np.inf``:
      the first converged start is accepted, as the LUT builder wants when it warm-starts at
      the true pose);
    * it leaves less than ``residual_accept`` of the frame's field energy unexplained
      (cost ≤ residual_accept · ½‖W (B − B_no magnet)‖²). This is the rule that makes a
      mismatched model (every real bench: model error ≫ noise, so no start reaches the χ²)
      cost what a matched one costs: the global minimum of a model a few per cent off leaves
      (few %)² of the energy (≤ 0.6 % on the default simulated bench, ≤ 2 % with a 10 % gain
      error per sensor), while the wrong basins of a 5-DoF dipole fit leave ≥ 20 % (measured
      over the whole sphere of axes and a workspace to 0.35 m, docs/solver.md);
    * its cost agrees within ``agree_rtol`` with the best converged earlier start (two starts
      found the same minimum).

    **Passes** (models with a remainder, :class:`pirnet.forward.Remainder`; :func:`_compiled`):
    after the core solve, the remainder is evaluated at the solution and LM re-solved from it,
    until the position moves less than ``pass_tol`` m and the axis less than ``pass_tol`` rad,
    at most ``max_passes`` times. Until a pass moves less than ``linearise_below`` (m and rad
    together) the remainder enters by its value alone; then it is linearised (value and
    Jacobian), and later passes within ``chord_radius`` of that point evaluate the value alone
    and keep that Jacobian (chords; for PIRNet one network row instead of six).
    ``chord_radius=0`` linearises at every pass (the exact reference the tests compare with).
    """

    max_iter: int = 60
    estimate_background: bool = False
    estimate_scale: bool = False
    n_starts: int = 3
    lambda0: float = 1e-3
    ftol: float = 1e-12  # relative cost decrease under which an accepted step ends the solve
    chi2_accept: float = 10.0  # reduced χ² below which a converged start is accepted
    residual_accept: float = 0.05  # unexplained fraction of the field energy accepted
    agree_rtol: float = 0.03  # two converged starts within this relative cost: accepted
    max_passes: int = 6  # evaluations of a model's remainder
    pass_tol: float = 1e-7  # m and rad: a pass moving the pose less ends the passes
    chord_radius: float = 5e-5  # m and rad: a chord keeps the last Jacobian within this of it (0: never)
    linearise_below: float = 2e-3  # m and rad: the first linearisation once a pass moves less

    def __post_init__(self) -> None:
        if self.n_starts < 1:
            raise ValueError(f"n_starts must be >= 1, got {self.n_starts}")

    def kernel_options(self, moment: float) -> np.ndarray:
        """[moment, max_iter, λ0, ftol, estimate_background, estimate_scale] as
        :func:`pirnet.lm_kernels.solve_frame` takes them; made once per moment, read only."""
        cache = self.__dict__.setdefault("_kernel_options", {})
        arr = cache.get(moment)
        if arr is None:
            arr = np.array([moment, self.max_iter, self.lambda0, self.ftol, self.estimate_background,
                            self.estimate_scale], dtype=np.float64)
            arr.flags.writeable = False
            cache[moment] = arr
        return arr

    def acceptance(self) -> np.ndarray:
        """The acceptance rule as the kernels take it: (χ², residual, agreement); made once
        (the options are frozen), read only."""
        acc = self.__dict__.get("_acceptance")
        if acc is None:
            acc = np.array([self.chi2_accept, self.residual_accept, self.agree_rtol])
            acc.flags.writeable = False
            object.__setattr__(self, "_acceptance", acc)
        return acc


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
    sig = noise_T if known else NOMINAL_SIGMA_T
    if isinstance(sig, float | int) or np.ndim(sig) == 0:
        w = np.full((P, N, 3), 1.0 / float(sig))
    else:
        w = np.empty((P, N, 3))
        np.divide(1.0, np.asarray(sig, dtype=np.float64), out=w)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        w *= v[..., None] if v.ndim == 2 else v
    # a finite sum means every reading is finite (one NaN or inf makes it NaN or inf); an
    # overflowing sum of finite readings falls back to the element-wise check
    finite = math.isfinite(float(np.add.reduce(B, axis=None))) or bool(np.isfinite(B).all())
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
    ``x0``: warm start (P, 6) or (P, nx), tried before the cold-start seeds; when it is
    not accepted (:class:`LMOptions`) the cold-start seeds follow.

    A model offering ``compiled_core()`` (:class:`~pirnet.forward.CompiledCore`: the dipole,
    the augmented physics, PIRNet over either) is solved in the compiled kernel, one frame
    per thread; its ``remainder(poses)`` (:class:`~pirnet.forward.Remainder`: PIRNet's
    ΔB; a model's own slow part, as the magpylib path of the finite magnet), if any, is handled by passes (:func:`_compiled`).
    ``force_generic``: the model is evaluated through ``field_and_jacobian`` from Python once
    per iteration instead (the reference path; every model has it).
    """
    B = np.asarray(B, dtype=np.float64)
    if B.ndim not in (2, 3) or B.shape[-2:] != (model.array.n, 3):
        raise ValueError(f"readings of shape {B.shape} for an array of {model.array.n} sensors: give (N, 3) or "
                         f"(P, N, 3) with N = {model.array.n}")
    core = None if force_generic else _core_of(model)
    if B.ndim == 2:
        if core is not None and not core.has_remainder:  # one frame: one compiled call
            return _one_frame(model, core, B, noise_T, valid, x0, options, seeder)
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
    if core is not None:
        _compiled(model, core, bm, w, x0 is not None, warm, seeder, options, x_out, st_out, cov, aux)
    else:
        # a model with pose-independent terms (background, offsets) states them, so that the
        # closed-form seeds, which assume a pure dipole, see the magnet's field alone
        static = getattr(model, "static_reading", None)
        bs = bm if static is None else np.ascontiguousarray(bm - np.asarray(static()).reshape(1, -1))
        seeds = seeder.states(bs, w, options.n_starts, use_bg, use_scale)
        if x0 is not None:
            seeds = np.concatenate([warm[:, None], seeds], axis=1)
        sig = 0.5 * np.einsum("pm,pm->p", w * bs, w * bs)
        _generic(model, bm, w, seeds, rot, has_rot, options, sig, x_out, st_out, cov, aux)
    basis = np.empty((P, 2, 3))
    basis_batch(x_out, basis)
    return _result(x_out, st_out, cov, aux, basis, known, use_bg, use_scale)


def _result(x_out, st_out, cov, aux, basis, known: bool, use_bg: bool, use_scale: bool) -> LMResult:
    """The result of a solve from the kernels' arrays (this call's own: views need no copy);
    the covariance scaled by the residual variance when the noise was not given."""
    nx = x_out.shape[1]
    ss, nv = aux[:, 0], aux[:, 1]
    if not known:
        cov *= (2.0 * st_out[:, 0] / np.maximum(nv - (nx - 1), 1))[:, None, None]
    si = 6 + 3 * use_bg
    return LMResult(
        pose=x_out[:, :6] if nx == 6 else x_out[:, :6].copy(),
        background=x_out[:, 6:9].copy() if use_bg else None,
        scale=x_out[:, si].copy() if use_scale else None,
        iterations=st_out[:, 2].astype(np.int64),
        converged=st_out[:, 1] == 1.0,
        cost=st_out[:, 0],
        rms_T=np.sqrt(ss / np.maximum(nv, 1)),
        cov=cov,
        basis=basis,
        n_valid=nv.astype(np.int64),
        noise_known=known,
    )


def _one_frame(model, core: CompiledCore, B: np.ndarray, noise_T, valid, x0, opts: LMOptions,
               seeder: SeedGrid | None) -> LMResult:
    """:func:`solve` of one frame (N, 3) of a compiled core without remainder in one compiled
    call (:func:`pirnet.lm_kernels.solve_frame`: weights, seeds, LM, the tangent basis) — the
    general path's arithmetic, with the dozens of small numpy steps around its kernel (most of
    a single frame's time once the caches are cold) gone. The same result bit for bit."""
    N = B.shape[0]
    known = noise_T is not None
    sig = noise_T if known else NOMINAL_SIGMA_T
    if isinstance(sig, float | int) or np.ndim(sig) == 0:
        key = (float(sig), N)
        inv = _INV_SIGMA.get(key)
        if inv is None:
            if len(_INV_SIGMA) > 64:
                _INV_SIGMA.clear()
            inv = _INV_SIGMA[key] = np.full(3 * N, 1.0 / float(sig))
    else:  # as _weights broadcasts it
        w = np.empty((1, N, 3))
        np.divide(1.0, np.asarray(sig, dtype=np.float64), out=w)
        inv = w.reshape(3 * N)
    if valid is None:
        ok = _ALL_VALID.get(N)
        if ok is None:
            ok = _ALL_VALID[N] = np.ones((N, 3), dtype=np.bool_)
    else:
        v = np.asarray(valid, dtype=np.bool_).reshape(N, -1)
        ok = np.ascontiguousarray(np.broadcast_to(v, (N, 3)))
    use_bg, use_scale = opts.estimate_background, opts.estimate_scale
    nx = 6 + 3 * use_bg + use_scale
    seeder = seeder or SeedGrid.default(model.array, model.moment, use_bg)
    if seeder.with_background != use_bg:
        raise ValueError("seeder background setting does not match the LM options")
    warm = _warm_states(x0, 1, nx) if x0 is not None else np.zeros((1, nx))
    x_out, st_out = np.empty((1, nx)), np.zeros((1, 3))
    cov, aux, basis = np.empty((1, nx - 1, nx - 1)), np.zeros((1, 2)), np.empty((1, 2, 3))
    static = core.static_reading_flat()
    ktuple, cpar, cflag = core.kernel_args()
    solve_frame(np.ascontiguousarray(B), inv, ok, _NO_STATIC if static is None else static[0], warm, x0 is not None,
                seeder.kernel_tuple(), min(opts.n_starts, seeder.centers.shape[0]), ktuple, cpar, cflag,
                opts.kernel_options(float(core.moment)), opts.acceptance(), x_out, st_out, cov, aux, basis)
    return _result(x_out, st_out, cov, aux, basis, known, use_bg, use_scale)


_INV_SIGMA: dict = {}
_ALL_VALID: dict = {}
_NO_STATIC = np.zeros(0)
_NO_ROT = np.zeros((1, 3, 3))
_EMPTY_Y = np.zeros((0, 1))
_EMPTY_U = np.zeros(0, dtype=np.bool_)


def _core_of(model) -> CompiledCore | None:
    fn = getattr(model, "compiled_core", None)
    return fn() if fn is not None else None


def _compiled(model, core: CompiledCore, bm, w, has_warm, warm, seeder, opts, x_out, st_out, cov, aux):
    """The compiled driver, with passes over a model's remainder R (PIRNet's ΔB).

    **Passes.** Pass 0 solves the core model c(x) (+ R at the warm start when one is given)
    from the warm start and the cold-start seeds. Each further pass evaluates R at the current
    solution x_ref (one batched call for every frame still moving) and re-solves, warm-started
    at x_ref alone, the model

        m_ref(x) = c(x) + R(x_ref) + J̃ (x − x_ref),

    until the pose moves less than ``pass_tol`` (or ``max_passes``). J̃ is R's Jacobian
    J_R(x_lin) from the last *linearisation* (a call of ``model.remainder``: value and
    Jacobian, 6 network rows per frame for PIRNet); in between, a *chord* pass
    (``model.remainder_value``: the value alone, one network row) keeps it, as long as x_ref
    is within ``chord_radius`` of x_lin. The first evaluation of a frame is a
    value (J̃ = 0: the core's solution is 10–70 mm·rad from the full one on a net whose ΔB is
    3 % of the field, too far for a Jacobian worth keeping; these value passes contract by
    ~1–30 % each), repeated until a pass moves less than ``linearise_below``; the next
    evaluation linearises, ≲ 0.1 mm·rad from the end point on matched data; later ones are chords while
    within ``chord_radius`` of it. (``chord_radius = 0``: every pass linearises — the exact
    reference the tests compare against.)

    **Why the end point is the full model's.** m_ref and the full model c + R agree in value
    at x = x_ref, and in Jacobian up to δJ = J̃ − J_R(x_ref). A pass ends at x* stationary for
    m_ref's cost, J_refᵀ W² r_ref = 0; when the passes stop, x* = x_ref (to ``pass_tol``), so
    r_ref = r_full and J_ref = J_full + δJ, hence J_fullᵀ W² r_full = −δJᵀ W² r_full: with a
    fresh linearisation (δJ = 0) x* is a stationary point of the full cost and the covariance
    (the inverse of the final normal matrix) its Gauss–Newton covariance. A chord leaves the
    bias δx ≈ −(JᵀW²J)⁻¹ δJᵀ W² r, |δx| ≤ ‖(JᵀW²J)^(−1/2)‖ · ‖W δJ (JᵀW²J)^(−1/2)‖ · ‖W r‖ ≈
    ε · CRLB · ‖W r‖ / √dof-ish, with ε = ‖δJ‖/‖J‖ ∝ |x_lin − x*|: measured ε ≈ 1.7 per
    m·rad on a net whose ΔB is 3 % of the field, so within ``chord_radius`` = 5e-5, ε ≲ 1e-4.
    Measured against passes that re-linearise every time (tests/test_fast_models.py): ≤ 2e-6
    of the CRLB on matched data, ≤ 1.1e-4 of it (2 nm) on mismatched data (reduced χ² ~200).
    The covariance carries the same relative error ε. The value passes (J̃ = 0) converge
    towards the point where J_coreᵀ W² r = 0 instead, which on mismatched data (r ≫ noise) is
    ~1 mm·rad off; the linearisation there is then followed by a second one.

    **No confirming linearisation.** The pass that shows the pose has stopped (moved less than
    ``pass_tol``) is a chord: one network row. (A predicted end — the next move bounded from
    the secant curvature of R — was tried and dropped: on a ReLU network the secant along one
    direction under-predicted the next move by up to ~3600×.)

    Frames still moving after ``max_passes`` are reported not converged. ``iterations``
    counts the LM iterations of every pass.
    """
    P, nx = x_out.shape
    use_bg, use_scale = opts.estimate_background, opts.estimate_scale
    static = core.static_reading_flat()
    bseed = bm if static is None else np.ascontiguousarray(bm - static)
    ktuple, cpar, cflag0 = core.kernel_args()
    acc = opts.acceptance()
    n_grid = min(opts.n_starts, seeder.centers.shape[0])
    N = core.n

    def run(idx, rem: Remainder | None, xref, start, warm_on, grid, outs):
        rin, Jin, rout, Jout, xr = _remainder_arrays(rem, xref, N)
        cflag = cflag0.copy()
        cflag[F_RIN] = rem is not None and rem.field is not None
        cflag[F_ROUT] = rem is not None and rem.reading is not None
        sub = idx is not None
        b, bs, ww = (bm[idx], bseed[idx], w[idx]) if sub else (bm, bseed, w)
        m = b.shape[0]
        if m >= 16 and grid > 0:  # one BLAS product scores every frame against every grid position
            Y, uniform = seeder.projections(bs, ww)
            fn = solve_core_par
        else:  # a few frames: scored inside the compiled call
            Y, uniform = _EMPTY_Y, _EMPTY_U
            fn = solve_core_par if m >= 16 else solve_core_seq
        fn(b, bs, ww, Y, uniform, seeder.Q, start, warm_on, seeder.G, seeder.Rinv, seeder.centers, grid,
           ktuple, cpar, cflag, rin, Jin, rout, Jout, xr, float(core.moment), use_bg, use_scale,
           opts.max_iter, opts.lambda0, opts.ftol, acc, *outs)

    if not core.has_remainder:
        run(None, None, warm[:, :6], warm, has_warm, n_grid, (x_out, st_out, cov, aux))
        return
    passes = Passes(model, P, N, opts)
    rem0 = passes.evaluate(np.arange(P), warm[:, :6]) if has_warm else None
    run(None, rem0, warm[:, :6], warm, has_warm, n_grid, (x_out, st_out, cov, aux))
    idx = np.arange(P)
    for k in range(opts.max_passes):
        xref = np.ascontiguousarray(x_out[idx])
        rem = passes.evaluate(idx, xref[:, :6])
        if k == 0 and rem0 is None and rem is not None:  # a remainder that vanishes (an untrained PIRNet): done
            keep = np.zeros(idx.size, dtype=bool)
            for a in (rem.field, rem.field_jac, rem.reading, rem.reading_jac):
                if a is not None:
                    keep |= np.any(a.reshape(idx.size, -1) != 0.0, axis=1)
            if not keep.all():
                idx, xref, rem = idx[keep], xref[keep], rem.take(keep)
                if idx.size == 0:
                    break
        m = idx.size
        outs = (np.empty((m, nx)), np.zeros((m, 3)), np.empty((m,) + cov.shape[1:]), np.zeros((m, 2)))
        run(idx, rem, xref[:, :6], xref, True, 0, outs)
        xn, stn, cvn, axn = outs
        idx = idx[commit_pass(idx, xn, stn, cvn, axn, xref, x_out, st_out, cov, aux, opts.pass_tol)]
        if idx.size == 0:
            break
    st_out[idx, 1] = 0.0  # still moving after the last pass: not a fixed point


def _generic(model, bm, w, seeds, rot, has_rot, opts, sig, x_out, st_out, cov_out, aux_out):
    """Python-batched driver: the model is evaluated for all active frames at once, and the
    same compiled step functions as the dipole path update every frame."""
    P, S, nx = seeds.shape
    n = nx - 1
    best = np.full(P, np.inf)
    best_conv = np.full(P, np.inf)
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
        good = np.array([start_accepted(st[i, 0], st[i, 4] == 1.0, nv[i], n, s, best_conv[todo[i]],
                                        sig[todo[i]], opts.chi2_accept, opts.residual_accept,
                                        opts.agree_rtol) for i in range(todo.size)], dtype=bool)
        conv = (st[:, 4] == 1.0) & (st[:, 0] < best_conv[todo])
        best_conv[todo[conv]] = st[conv, 0]
        todo = todo[~good]
    st_out[:, 2] = total_it
