"""The compiled (numba) kernels of :mod:`pirnet.lm`.

One frame's LM step functions (:mod:`pirnet.lm_steps`: the normal equations, the damped
step, Nielsen's rule, the covariance) are shared by both drivers:

* :func:`solve_core_par` / :func:`solve_core_seq`: a compiled model entirely compiled — the
  dipole, or an effective dipole with per-reading effects and a linearised remainder
  (:func:`core_frame`, :class:`pirnet.forward.CompiledCore`) — cold-start seeds and LM for one
  frame per thread;
* the batched kernels (:func:`build_batch`, :func:`propose_batch`, :func:`update_batch`,
  :func:`invert_batch`) that :func:`pirnet.lm.solve` drives from Python for any other
  forward model, whose fields and Jacobians come batched once per iteration.

State of one frame: position (3), unit axis (3), optionally a uniform background (3) and a
moment scale (1); SI units throughout.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .dipole import dipole_frame
from .finite_table import finite_frame
from .lm_steps import _build, _invert_spd, _propose, _update, tangent_basis_1
from .seed import fill_missing, frame_seeds

_nb = nb.njit(cache=True, nogil=True)


# --------------------------------------------------------------------------------------
# the compiled forward model: an effective dipole with per-reading effects and a linearised
# remainder (pirnet.forward.CompiledCore holds the arrays; the order of the stages is
# pirnet.augmented.Physics.predict's)

#: cflag entries
F_ROT, F_GAIN, F_CONST, F_FERRO, F_SAT, F_RIN, F_ROUT, F_FINITE = 0, 1, 2, 3, 4, 5, 6, 7


@_nb
def core_frame(x, core, cpar, cflag, rin, Jin, rout, Jout, xref, F, Jp, Bq, Jq):
    """The compiled core model's readings F (N, 3) and Jacobian Jp (N, 3, 6) at pose ``x``.

    ``core`` = (sens_pos, sens_rot, gain, pre, post, ferro_D, ferro_q, sat_bg, finite_G,
    finite_H), ``cpar`` = [moment, ferro_c, sat_kappa, sat_fs, finite_scale, finite table
    params (3)], ``cflag`` the stages present (F_*).
    Stages, in :meth:`pirnet.augmented.Physics.predict`'s order:

    1. the array-frame field at the true sensor places: the dipole of moment ``moment``,
       plus the finite magnet's tabulated correction × finite_scale
       (:func:`pirnet.finite_table.finite_frame`; the dipole then taken at û = u/|u|, as
       magpylib's magnet is), plus the induced dipole of soft iron at q, m = c·B_magnet(q)
       (B_ind,i = D_i m, so
       ∂B_ind/∂x = c·D_i·∂B_magnet(q)/∂x, the dipole Jacobian at the field point q), plus
       the field-stage remainder linearised at ``xref``: rin + Jin·(x − xref);
    2. into each sensor's axes (R_iᵀ), plus ``pre`` (the background, already in sensor axes);
    3. × ``gain`` per reading;
    4. saturation x ← f(x + bg) − f(bg), f(t) = t (1 − κ (t/FS)²): J ← f′(x + bg)·J;
    5. plus ``post`` (offsets), plus the reading-stage remainder rout + Jout·(x − xref).
    ``Bq`` (1, 3), ``Jq`` (1, 3, 6) are scratch.
    """
    sens_pos, sens_rot = core[0], core[1]
    has_rot = cflag[F_ROT] != 0
    moment = cpar[0]
    N = sens_pos.shape[0]
    array_stage = cflag[F_FERRO] != 0 or cflag[F_RIN] != 0 or cflag[F_FINITE] != 0
    # 1. the field in the array frame (rotated here when the array stage has more than the
    #    dipole; else dipole_frame rotates inline)
    dipole_frame(x, sens_pos, sens_rot, has_rot and not array_stage, moment, F, Jp, True)
    if array_stage:
        if cflag[F_FINITE] != 0:
            _unit_axis_dipole(x, F, Jp)
            finite_frame(x, sens_pos, core[8], core[9], cpar[5:8], cpar[4], F, Jp)
        if cflag[F_FERRO] != 0:
            D, q, c = core[5], core[6], cpar[1]
            dipole_frame(x, q.reshape(1, 3), sens_rot, False, moment, Bq, Jq, True)
            for i in range(N):
                for a in range(3):
                    acc = 0.0
                    for b in range(3):
                        acc += D[i, a, b] * Bq[0, b]
                    F[i, a] += c * acc
                    for k in range(6):
                        acc = 0.0
                        for b in range(3):
                            acc += D[i, a, b] * Jq[0, b, k]
                        Jp[i, a, k] += c * acc
        if cflag[F_RIN] != 0:
            _add_linear(F, Jp, rin, Jin, x, xref)
        if has_rot:
            for i in range(N):
                b0, b1, b2 = F[i, 0], F[i, 1], F[i, 2]
                for a in range(3):
                    F[i, a] = sens_rot[i, 0, a] * b0 + sens_rot[i, 1, a] * b1 + sens_rot[i, 2, a] * b2
                for k in range(6):
                    j0, j1, j2 = Jp[i, 0, k], Jp[i, 1, k], Jp[i, 2, k]
                    for a in range(3):
                        Jp[i, a, k] = sens_rot[i, 0, a] * j0 + sens_rot[i, 1, a] * j1 + sens_rot[i, 2, a] * j2
    # 2.–5. per reading
    if cflag[F_CONST] != 0 or cflag[F_GAIN] != 0 or cflag[F_SAT] != 0:
        gain, pre, post, sbg = core[2], core[3], core[4], core[7]
        kap, fs = cpar[2], cpar[3]
        for i in range(N):
            for a in range(3):
                v = F[i, a] + pre[i, a]
                d = 1.0
                if cflag[F_GAIN] != 0:
                    v *= gain[i, a]
                    d = gain[i, a]
                if cflag[F_SAT] != 0:
                    t = v + sbg[i, a]
                    t2 = (t / fs) * (t / fs)
                    b = sbg[i, a]
                    v = t * (1.0 - kap * t2) - b * (1.0 - kap * (b / fs) * (b / fs))
                    d *= 1.0 - 3.0 * kap * t2
                F[i, a] = v + post[i, a]
                if d != 1.0:
                    for k in range(6):
                        Jp[i, a, k] *= d
    if cflag[F_ROUT] != 0:
        _add_linear(F, Jp, rout, Jout, x, xref)


@_nb
def _unit_axis_dipole(x, F, Jp):
    """The dipole F(u), Jp (linear in u) → at û = u/|u|: F ← F/|u|, ∂/∂u ← (∂F/∂u − F ûᵀ)/|u|."""
    inv = 1.0 / np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    u0, u1, u2 = x[3] * inv * inv, x[4] * inv * inv, x[5] * inv * inv  # û/|u|
    for i in range(F.shape[0]):
        for a in range(3):
            f = F[i, a] * inv
            F[i, a] = f
            for k in range(3):
                Jp[i, a, k] *= inv
            Jp[i, a, 3] = Jp[i, a, 3] * inv - f * u0
            Jp[i, a, 4] = Jp[i, a, 4] * inv - f * u1
            Jp[i, a, 5] = Jp[i, a, 5] * inv - f * u2


@_nb
def _add_linear(F, Jp, R, JR, x, xref):
    """F += R + JR·(x − xref), Jp += JR (x the ambient 6-vector pose)."""
    for i in range(F.shape[0]):
        for a in range(3):
            acc = R[i, a]
            for k in range(6):
                acc += JR[i, a, k] * (x[k] - xref[k])
                Jp[i, a, k] += JR[i, a, k]
            F[i, a] += acc


@nb.njit(cache=True, parallel=True, nogil=True)
def core_batch(X, core, cpar, cflag, rin, Jin, rout, Jout, xref, F, Jp):
    """:func:`core_frame` over poses X (P, 6); remainder arrays per pose (P, ...) when flagged."""
    for p in nb.prange(X.shape[0]):
        ri = np.int64(p) if cflag[F_RIN] != 0 else np.int64(0)
        ro = np.int64(p) if cflag[F_ROUT] != 0 else np.int64(0)
        xr = np.int64(p) if cflag[F_RIN] != 0 or cflag[F_ROUT] != 0 else np.int64(0)
        core_frame(X[p], core, cpar, cflag, rin[ri], Jin[ri], rout[ro], Jout[ro], xref[xr], F[p], Jp[p],
                   np.empty((1, 3)), np.empty((1, 3, 6)))


@_nb
def start_accepted(cost, converged, nv, n, s, best_conv, sig_cost, chi2_accept, residual_accept, agree_rtol):
    """The multi-start acceptance rule (both drivers; see :class:`pirnet.lm.LMOptions`): a
    converged start ends the search when its reduced χ² is below ``chi2_accept``, or it leaves
    less than ``residual_accept`` of the frame's field energy unexplained, or its cost agrees
    within ``agree_rtol`` with the best converged earlier start (``best_conv``)."""
    if not converged:
        return False
    if 2.0 * cost / max(nv - n, 1) < chi2_accept:
        return True
    if cost <= residual_accept * sig_cost:
        return True
    return best_conv < np.inf and abs(cost - best_conv) <= agree_rtol * min(cost, best_conv)


# --------------------------------------------------------------------------------------
# compiled driver for the dipole model: seeds and LM for one frame per thread


@_nb
def _lm_frame(bm, w, seeds, n_seeds, core, cpar, cflag, rin, Jin, rout, Jout, xref, use_bg,
              use_scale, max_iter, lambda0, ftol, acc, sig_cost, x_out, st_out, cov_out, aux_out):
    """LM on one frame of the compiled core model, from each start state in turn until one is
    accepted (:func:`start_accepted`); the lowest-cost end state is kept. ``acc`` =
    [chi2_accept, residual_accept, agree_rtol]."""
    nx = seeds.shape[1]
    n = nx - 1
    N = core[0].shape[0]
    sens_rot = core[1]
    # every scratch array a view of one allocation (an allocation costs about what 2 % of
    # a frame's solve does; there were 17 of them)
    buf = np.empty(21 * N + 21 + 4 * n * n + 5 * n + 2 * nx + 6)
    o = 0
    F = buf[o:o + 3 * N].reshape((N, 3))
    o += 3 * N
    Jp = buf[o:o + 18 * N].reshape((N, 3, 6))
    o += 18 * N
    Bq = buf[o:o + 3].reshape((1, 3))
    Jq = buf[o + 3:o + 21].reshape((1, 3, 6))
    o += 21
    A = buf[o:o + n * n].reshape((n, n))
    Ac = buf[o + n * n:o + 2 * n * n].reshape((n, n))
    Ms = buf[o + 2 * n * n:o + 3 * n * n].reshape((n, n))
    Ls = buf[o + 3 * n * n:o + 4 * n * n].reshape((n, n))
    Ls[:, :] = 0.0
    o += 4 * n * n
    g = buf[o:o + n]
    gc = buf[o + n:o + 2 * n]
    delta = buf[o + 2 * n:o + 3 * n]
    rhs = buf[o + 3 * n:o + 4 * n]
    r = buf[o + 4 * n:o + 5 * n]
    o += 5 * n
    x = buf[o:o + nx]
    xc = buf[o + nx:o + 2 * nx]
    st = buf[o + 2 * nx:o + 2 * nx + 6]
    has_rot = cflag[F_ROT] != 0
    best_cost = np.inf
    best_conv = np.inf
    total_it = 0.0
    for s in range(n_seeds):
        x[:] = seeds[s]
        core_frame(x, core, cpar, cflag, rin, Jin, rout, Jout, xref, F, Jp, Bq, Jq)
        cost, ss, nv = _build(F, Jp, x, bm, w, sens_rot, has_rot, use_bg, use_scale, r, A, g)
        st[0] = cost
        st[1] = lambda0
        st[2] = 2.0
        st[3] = 1.0 if nv <= n else 0.0
        st[4] = 0.0
        st[5] = 0.0
        while st[3] == 0.0 and st[5] < max_iter:
            pred = _propose(x, A, g, st[1], xc, Ms, Ls, delta, rhs)
            cost_c = np.inf
            ss_c = 0.0
            if pred > 0.0:
                core_frame(xc, core, cpar, cflag, rin, Jin, rout, Jout, xref, F, Jp, Bq, Jq)
                cost_c, ss_c, nv_c = _build(F, Jp, xc, bm, w, sens_rot, has_rot, use_bg,
                                            use_scale, r, Ac, gc)
            if _update(st, cost_c, pred, ftol):
                x[:] = xc
                A[:, :] = Ac
                g[:] = gc
                ss = ss_c
        total_it += st[5]
        if st[0] < best_cost:
            best_cost = st[0]
            x_out[:] = x
            st_out[0] = st[0]
            st_out[1] = st[4]
            aux_out[0] = ss
            aux_out[1] = nv
            _invert_spd(A, cov_out)
        if start_accepted(st[0], st[4] == 1.0, nv, n, s, best_conv, sig_cost, acc[0], acc[1], acc[2]):
            break
        if st[4] == 1.0 and st[0] < best_conv:
            best_conv = st[0]
    st_out[2] = total_it


@_nb
def _solve_one(p, bm, bseed, w, Y, uniform, Q, warm, has_warm, G, Rinv, centers, n_grid, core, cpar,
               cflag, rin, Jin, rout, Jout, xref, moment, use_bg, use_scale, max_iter, lambda0, ftol,
               acc, x_out, st_out, cov_out, aux_out):
    nx = x_out.shape[1]
    bs = bseed[p]
    seeds = np.empty((n_grid + 1, nx))
    k0 = 0
    if has_warm:
        seeds[0] = warm[p]
        nrm = np.sqrt(seeds[0, 3] ** 2 + seeds[0, 4] ** 2 + seeds[0, 5] ** 2)
        seeds[0, 3:6] /= nrm
        k0 = 1
    got = 0
    if n_grid > 0:
        if Y.shape[0] == 0:  # projections not precomputed: this frame's row of B·Q here
            uni = True
            for m in range(bs.shape[0]):
                if not w[p, m] > 0.0:
                    uni = False
                    break
            y = np.zeros(Q.shape[1])
            if uni:
                for m in range(bs.shape[0]):
                    b = bs[m]
                    for j in range(Q.shape[1]):
                        y[j] += b * Q[m, j]
        else:
            uni = uniform[p]
            y = Y[p]
        got = frame_seeds(y, uni, bs, w[p], G, Rinv, centers, moment, use_bg,
                          use_scale, seeds[k0:k0 + n_grid])
    if got == 0 and k0 == 0:
        fill_missing(seeds[:1], 0, centers)
        got = 1
    sig = 0.0  # the cost of the model's reading with no magnet: the frame's field energy
    for m in range(bs.shape[0]):
        t = w[p, m] * bs[m]
        sig += 0.5 * t * t
    ri = np.int64(p) if cflag[F_RIN] != 0 else np.int64(0)
    ro = np.int64(p) if cflag[F_ROUT] != 0 else np.int64(0)
    xr = np.int64(p) if cflag[F_RIN] != 0 or cflag[F_ROUT] != 0 else np.int64(0)
    _lm_frame(bm[p], w[p], seeds, k0 + got, core, cpar, cflag, rin[ri], Jin[ri], rout[ro], Jout[ro],
              xref[xr], use_bg, use_scale, max_iter, lambda0, ftol, acc, sig, x_out[p], st_out[p],
              cov_out[p], aux_out[p])


@nb.njit(cache=True, parallel=True, nogil=True)
def solve_core_par(bm, bseed, w, Y, uniform, Q, warm, has_warm, G, Rinv, centers, n_grid, core, cpar,
                   cflag, rin, Jin, rout, Jout, xref, moment, use_bg, use_scale, max_iter, lambda0,
                   ftol, acc, x_out, st_out, cov_out, aux_out):
    for p in nb.prange(bm.shape[0]):
        _solve_one(p, bm, bseed, w, Y, uniform, Q, warm, has_warm, G, Rinv, centers, n_grid, core,
                   cpar, cflag, rin, Jin, rout, Jout, xref, moment, use_bg, use_scale, max_iter,
                   lambda0, ftol, acc, x_out, st_out, cov_out, aux_out)


@_nb
def solve_core_seq(bm, bseed, w, Y, uniform, Q, warm, has_warm, G, Rinv, centers, n_grid, core, cpar,
                   cflag, rin, Jin, rout, Jout, xref, moment, use_bg, use_scale, max_iter, lambda0,
                   ftol, acc, x_out, st_out, cov_out, aux_out):
    for p in range(bm.shape[0]):
        _solve_one(p, bm, bseed, w, Y, uniform, Q, warm, has_warm, G, Rinv, centers, n_grid, core,
                   cpar, cflag, rin, Jin, rout, Jout, xref, moment, use_bg, use_scale, max_iter,
                   lambda0, ftol, acc, x_out, st_out, cov_out, aux_out)


# --------------------------------------------------------------------------------------
# batched step kernels for the generic driver


@nb.njit(cache=True, parallel=True, nogil=True)
def build_batch(F, Jp, X, bm, w, rot, has_rot, use_bg, use_scale, A, g, cost, ss, nv):
    for p in nb.prange(X.shape[0]):
        r = np.empty(A.shape[1])
        c, s, v = _build(F[p], Jp[p], X[p], bm[p], w[p], rot, has_rot, use_bg, use_scale, r,
                         A[p], g[p])
        cost[p] = c
        ss[p] = s
        nv[p] = v


@nb.njit(cache=True, parallel=True, nogil=True)
def propose_batch(X, A, g, lam, Xc, pred):
    n = A.shape[1]
    for p in nb.prange(X.shape[0]):
        pred[p] = _propose(X[p], A[p], g[p], lam[p], Xc[p], np.empty((n, n)), np.zeros((n, n)),
                           np.empty(n), np.empty(n))


@nb.njit(cache=True, nogil=True)
def update_batch(st, cost_c, pred, ftol, accepted):
    for p in range(st.shape[0]):
        accepted[p] = _update(st[p], cost_c[p], pred[p], ftol)


@_nb
def basis_batch(X, out):
    for p in range(X.shape[0]):
        b = tangent_basis_1(X[p, 3], X[p, 4], X[p, 5])
        for k in range(3):
            out[p, 0, k] = b[k]
            out[p, 1, k] = b[3 + k]


@nb.njit(cache=True, parallel=True, nogil=True)
def invert_batch(A, out):
    for p in nb.prange(A.shape[0]):
        _invert_spd(A[p], out[p])


# --------------------------------------------------------------------------------------
# one frame, whole: what pirnet.lm.solve's general path does for it, in one compiled call


@_nb
def solve_frame(B, inv_sigma, valid, static, warm, has_warm, seedt, n_grid, core, cpar, cflag, opt, acc,
                x_out, st_out, cov_out, aux_out, basis_out):
    """One frame ``B`` (N, 3) of a compiled core without remainder, from the readings to the
    result's arrays: the weights (``inv_sigma`` per reading; 0 where ``valid`` (N, 3) is
    False or the reading not finite), the seeds' readings less the core's ``static`` reading
    (3N; empty: none), seeds and LM (:func:`_solve_one`, the frame's projections scored inline)
    and the axis' tangent basis (``basis_out`` (1, 2, 3)). ``seedt`` = (Q, G, Rinv,
    centers); ``opt`` = [moment, max_iter, λ0, ftol, use_bg, use_scale]. Returns whether
    every reading was finite. The arithmetic is the general path's (the same poses, bit for
    bit: tests/test_lm.py)."""
    N = B.shape[0]
    M = 3 * N
    bm = np.empty((1, M))
    w = np.empty((1, M))
    finite = True
    for i in range(N):
        for a in range(3):
            v = B[i, a]
            m = 3 * i + a
            if np.isfinite(v):
                bm[0, m] = v
                w[0, m] = inv_sigma[m] if valid[i, a] else 0.0
            else:
                finite = False
                bm[0, m] = 0.0
                w[0, m] = 0.0
    bs = bm
    if static.shape[0] > 0:
        bs = np.empty((1, M))
        for m in range(M):
            bs[0, m] = bm[0, m] - static[m]
    Q, G, Rinv, centers = seedt
    rin = np.zeros((1, N, 3))  # no remainder: 1-row placeholders, never read
    Jin = np.zeros((1, N, 3, 6))
    xr = np.zeros((1, 6))
    _solve_one(0, bm, bs, w, np.zeros((0, 1)), np.zeros(0, dtype=np.bool_), Q, warm, has_warm, G, Rinv,
               centers, n_grid, core, cpar, cflag, rin, Jin, rin, Jin, xr, opt[0], opt[4] != 0.0,
               opt[5] != 0.0, np.int64(opt[1]), opt[2], opt[3], acc, x_out, st_out, cov_out, aux_out)
    e = tangent_basis_1(x_out[0, 3], x_out[0, 4], x_out[0, 5])
    for k in range(3):
        basis_out[0, 0, k] = e[k]
        basis_out[0, 1, k] = e[3 + k]
    return finite
