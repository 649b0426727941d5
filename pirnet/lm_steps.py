"""One frame's LM step, compiled (numba): shared by both drivers of :mod:`pirnet.lm_kernels`.

:func:`_build` (whitened residual → normal matrix and gradient; :func:`_build_pose`, the pose
alone, unrolled), :func:`_propose` (a damped step, retracted onto the sphere for the axis,
:func:`_retract`), :func:`_update` (Nielsen's gain-ratio rule), and the small SPD algebra
(:func:`_cholesky`, :func:`_chol_solve`, :func:`_invert_spd`); :func:`tangent_basis_1` is the
axis' tangent basis (:func:`pirnet.pose.tangent_basis`'s convention). SI units throughout.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_nb = nb.njit(cache=True, nogil=True)




@_nb
def tangent_basis_1(u0, u1, u2):
    """(e1, e2) with e1 × e2 = u, as 6 scalars; the same convention as
    :func:`pirnet.pose.tangent_basis` (helper axis = smallest |component| of u)."""
    a0, a1, a2 = abs(u0), abs(u1), abs(u2)
    if a0 <= a1 and a0 <= a2:
        d = u0
        x0, x1, x2 = 1.0 - d * u0, -d * u1, -d * u2
    elif a1 <= a2:
        d = u1
        x0, x1, x2 = -d * u0, 1.0 - d * u1, -d * u2
    else:
        d = u2
        x0, x1, x2 = -d * u0, -d * u1, 1.0 - d * u2
    nrm = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / nrm, x1 / nrm, x2 / nrm
    return x0, x1, x2, u1 * x2 - u2 * x1, u2 * x0 - u0 * x2, u0 * x1 - u1 * x0


@_nb
def _build(F, Jp, x, bm, w, rot, has_rot, use_bg, use_scale, r, A, g):
    """Whitened residual → normal matrix A, gradient g; returns (cost, Σ r², n_valid).

    ``r`` is a scratch row of length n. The pose alone (n = 5, the common case) takes
    :func:`_build_pose`, the same sums unrolled into registers."""
    if not use_bg and not use_scale:
        return _build_pose(F, Jp, x, bm, w, A, g)
    n_s = F.shape[0]
    n = A.shape[0]
    e10, e11, e12, e20, e21, e22 = tangent_basis_1(x[3], x[4], x[5])
    si = 6 + 3 * use_bg
    scale = x[si] if use_scale else 1.0
    cost = 0.0
    ss = 0.0
    nv = 0
    A[:, :] = 0.0
    g[:] = 0.0
    for i in range(n_s):
        for a in range(3):
            wm = w[3 * i + a]
            if wm == 0.0:
                continue
            pred = scale * F[i, a]
            if use_bg:
                if has_rot:
                    pred += rot[i, 0, a] * x[6] + rot[i, 1, a] * x[7] + rot[i, 2, a] * x[8]
                else:
                    pred += x[6 + a]
            res = pred - bm[3 * i + a]
            nv += 1
            ss += res * res
            rw = wm * res
            cost += 0.5 * rw * rw
            ws = wm * scale
            r[0] = ws * Jp[i, a, 0]
            r[1] = ws * Jp[i, a, 1]
            r[2] = ws * Jp[i, a, 2]
            j3, j4, j5 = Jp[i, a, 3], Jp[i, a, 4], Jp[i, a, 5]
            r[3] = ws * (j3 * e10 + j4 * e11 + j5 * e12)
            r[4] = ws * (j3 * e20 + j4 * e21 + j5 * e22)
            if use_bg:
                for b in range(3):
                    if has_rot:
                        r[5 + b] = wm * rot[i, b, a]
                    else:
                        r[5 + b] = wm if a == b else 0.0
            if use_scale:
                r[n - 1] = wm * F[i, a]
            for k in range(n):
                rk = r[k]
                g[k] += rk * rw
                for j in range(k + 1):
                    A[k, j] += rk * r[j]
    for k in range(n):
        for j in range(k + 1, n):
            A[k, j] = A[j, k]
    return cost, ss, nv


@_nb
def _build_pose(F, Jp, x, bm, w, A, g):
    """:func:`_build` for the 5 pose parameters alone (no background, no moment scale): the
    15 sums of the normal matrix and the 5 of the gradient held in locals (registers)
    instead of a row and a matrix in memory — the same arithmetic in the same order."""
    e10, e11, e12, e20, e21, e22 = tangent_basis_1(x[3], x[4], x[5])
    cost = 0.0
    ss = 0.0
    nv = 0
    g0 = g1 = g2 = g3 = g4 = 0.0
    a00 = a10 = a11 = a20 = a21 = a22 = 0.0
    a30 = a31 = a32 = a33 = a40 = a41 = a42 = a43 = a44 = 0.0
    for i in range(F.shape[0]):
        for a in range(3):
            wm = w[3 * i + a]
            if wm == 0.0:
                continue
            res = F[i, a] - bm[3 * i + a]
            nv += 1
            ss += res * res
            rw = wm * res
            cost += 0.5 * rw * rw
            r0 = wm * Jp[i, a, 0]
            r1 = wm * Jp[i, a, 1]
            r2 = wm * Jp[i, a, 2]
            j3, j4, j5 = Jp[i, a, 3], Jp[i, a, 4], Jp[i, a, 5]
            r3 = wm * (j3 * e10 + j4 * e11 + j5 * e12)
            r4 = wm * (j3 * e20 + j4 * e21 + j5 * e22)
            g0 += r0 * rw
            g1 += r1 * rw
            g2 += r2 * rw
            g3 += r3 * rw
            g4 += r4 * rw
            a00 += r0 * r0
            a10 += r1 * r0
            a11 += r1 * r1
            a20 += r2 * r0
            a21 += r2 * r1
            a22 += r2 * r2
            a30 += r3 * r0
            a31 += r3 * r1
            a32 += r3 * r2
            a33 += r3 * r3
            a40 += r4 * r0
            a41 += r4 * r1
            a42 += r4 * r2
            a43 += r4 * r3
            a44 += r4 * r4
    g[0], g[1], g[2], g[3], g[4] = g0, g1, g2, g3, g4
    A[0, 0] = a00
    A[1, 0] = A[0, 1] = a10
    A[1, 1] = a11
    A[2, 0] = A[0, 2] = a20
    A[2, 1] = A[1, 2] = a21
    A[2, 2] = a22
    A[3, 0] = A[0, 3] = a30
    A[3, 1] = A[1, 3] = a31
    A[3, 2] = A[2, 3] = a32
    A[3, 3] = a33
    A[4, 0] = A[0, 4] = a40
    A[4, 1] = A[1, 4] = a41
    A[4, 2] = A[2, 4] = a42
    A[4, 3] = A[3, 4] = a43
    A[4, 4] = a44
    return cost, ss, nv


@_nb
def _retract(x, delta, xc):
    """xc = x ⊕ δ: position and nuisance add, the axis moves in its tangent plane."""
    e10, e11, e12, e20, e21, e22 = tangent_basis_1(x[3], x[4], x[5])
    xc[0] = x[0] + delta[0]
    xc[1] = x[1] + delta[1]
    xc[2] = x[2] + delta[2]
    v0 = x[3] + delta[3] * e10 + delta[4] * e20
    v1 = x[4] + delta[3] * e11 + delta[4] * e21
    v2 = x[5] + delta[3] * e12 + delta[4] * e22
    nrm = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    xc[3] = v0 / nrm
    xc[4] = v1 / nrm
    xc[5] = v2 / nrm
    for k in range(6, x.shape[0]):
        xc[k] = x[k] + delta[k - 1]


@_nb
def _cholesky(M, L):
    """Lower Cholesky factor of SPD ``M`` into ``L``; False if M is not positive definite."""
    n = M.shape[0]
    for k in range(n):
        s = M[k, k]
        for j in range(k):
            s -= L[k, j] * L[k, j]
        if not s > 0.0:
            return False
        L[k, k] = np.sqrt(s)
        for i in range(k + 1, n):
            t = M[i, k]
            for j in range(k):
                t -= L[i, j] * L[k, j]
            L[i, k] = t / L[k, k]
    return True


@_nb
def _chol_solve(L, b, x):
    """Solve L Lᵀ x = b in place of ``x``."""
    n = L.shape[0]
    for k in range(n):
        t = b[k]
        for j in range(k):
            t -= L[k, j] * x[j]
        x[k] = t / L[k, k]
    for k in range(n - 1, -1, -1):
        t = x[k]
        for j in range(k + 1, n):
            t -= L[j, k] * x[j]
        x[k] = t / L[k, k]


@_nb
def _propose(x, A, g, lam, xc, M, L, delta, rhs):
    """Damped step from x into xc; returns the predicted cost reduction (< 0: no step).

    (A + λ·diag(A)) δ = −g  (Marquardt's scaling: the step does not depend on units)."""
    n = A.shape[0]
    for k in range(n):
        for j in range(n):
            M[k, j] = A[k, j]
        d = A[k, k] if A[k, k] > 1e-30 else 1e-30
        M[k, k] = A[k, k] + lam * d
        rhs[k] = -g[k]
    if not _cholesky(M, L):
        return -1.0
    _chol_solve(L, rhs, delta)
    _retract(x, delta, xc)
    pred = 0.0  # −(gᵀδ + ½ δᵀAδ)
    for k in range(n):
        ad = 0.0
        for j in range(n):
            ad += A[k, j] * delta[j]
        pred -= g[k] * delta[k] + 0.5 * delta[k] * ad
    return pred


@_nb
def _update(st, cost_c, pred, ftol):
    """Accept or reject a candidate (Nielsen's damping). ``st`` = [cost, λ, ν, done,
    converged, iterations]. Returns True when the candidate is accepted."""
    st[5] += 1.0
    cost = st[0]
    if pred > 0.0 and cost_c < cost:
        rho = (cost - cost_c) / pred
        st[1] *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        st[2] = 2.0
        if cost - cost_c <= ftol * cost or cost_c < 1e-300:
            st[3] = 1.0
            st[4] = 1.0
        st[0] = cost_c
        return True
    if pred >= 0.0 and pred <= ftol * cost:
        # the local model predicts no further progress: this is the minimum
        st[3] = 1.0
        st[4] = 1.0
    st[1] *= st[2]
    st[2] *= 2.0
    if st[1] > 1e16:
        st[3] = 1.0
    return False


@_nb
def _invert_spd(A, out):
    """Covariance (JᵀWJ)⁻¹ into ``out``; NaN where the normal matrix is singular
    (unobservable). In place, no scratch: the Cholesky factor L in out's lower triangle, L⁻¹
    over it (column by column), then A⁻¹ = L⁻ᵀ L⁻¹ — its upper triangle first (it reads
    only L⁻¹'s lower part), the diagonal, then the mirror."""
    n = A.shape[0]
    if not _cholesky(A, out):
        out[:, :] = np.nan
        return
    for j in range(n):  # L⁻¹, lower triangle: column j needs the original L right of it
        out[j, j] = 1.0 / out[j, j]
        for i in range(j + 1, n):
            t = out[i, j] * out[j, j]
            for k in range(j + 1, i):
                t += out[i, k] * out[k, j]
            out[i, j] = -t / out[i, i]
    for i in range(n):
        for j in range(i + 1, n):
            t = 0.0
            for k in range(j, n):
                t += out[k, i] * out[k, j]
            out[i, j] = t
    for i in range(n):
        t = 0.0
        for k in range(i, n):
            t += out[k, i] * out[k, i]
        out[i, i] = t
    for i in range(n):
        for j in range(i + 1, n):
            out[j, i] = out[i, j]
