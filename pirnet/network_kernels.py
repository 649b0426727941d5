"""The fused network's layers, compiled: what :meth:`pirnet.inference.FusedPIRNet.rows_last`
calls, a few calls a pass instead of ~60 numpy operations.

Each layer is one call that gathers the 3×3 neighbourhoods of a zero-bordered channels-last
map into one matrix (``im2col``), multiplies it by the kernel on BLAS (numba's ``np.dot``:
scipy's OpenBLAS, on the calling thread), and writes bias, residual and ReLU in the same
sweep into the interior of the next zero-bordered map — so no padding, gathering or masking
is a separate pass over memory. The rules are those of the forward-mode tangents
(:func:`pirnet.pirnet_model.pirnet_jvp`): rows are primal first (the first P), then tangents,
row k's primal being row k mod P; a bias goes on primal rows only; ReLU passes a tangent
where its primal is positive; the gate's sigmoid multiplies a tangent by σ(1 − σ).

Arrays are C-contiguous; an absent bias is an empty vector and an absent residual a map with
no rows.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _finish(y, b, P, res, ro, relu, out, oo):
    """out's interior (offset ``oo``) = act(y + bias on primal rows + res's interior)."""
    R, Co = out.shape[0], out.shape[3]
    r, c = out.shape[1] - 2 * oo, out.shape[2] - 2 * oo
    has_b, has_r = b.shape[0] > 0, res.shape[0] > 0
    n = 0
    for k in range(R):
        q = k % P
        for i in range(r):
            for j in range(c):
                for ch in range(Co):
                    v = y[n, ch]
                    if has_b and k < P:
                        v += b[ch]
                    if has_r:
                        v += res[k, i + ro, j + ro, ch]
                    if relu:  # as v·(primal > 0): a NaN stays NaN, as in torch
                        if k < P:
                            if v < 0:
                                v = 0.0
                        elif not out[q, i + oo, j + oo, ch] > 0:
                            v *= 0.0
                    out[k, i + oo, j + oo, ch] = v
                n += 1


@nb.njit(cache=True, nogil=True)
def conv3(xp, w, b, P, res, ro, relu, out, oo):
    """A 3×3 convolution of the zero-bordered map ``xp`` (R, r + 2, c + 2, C_in) with ``w``
    (9·C_in, C_out; rows by tap row, tap column, channel), finished by :func:`_finish`."""
    R, rp, cp, C = xp.shape
    r, c = rp - 2, cp - 2
    col = np.empty((R * r * c, 9 * C), xp.dtype)
    n = 0
    for k in range(R):
        for i in range(r):
            for j in range(c):
                m = 0
                for di in range(3):
                    for dj in range(3):
                        for ch in range(C):
                            col[n, m] = xp[k, i + di, j + dj, ch]
                            m += 1
                n += 1
    _finish(np.dot(col, w), b, P, res, ro, relu, out, oo)


@nb.njit(cache=True, nogil=True)
def conv1(x, xo, w, b, P, out, oo):
    """A 1×1 convolution of ``x``'s interior (offset ``xo``) with ``w`` (C_in, C_out), bias on
    primal rows, into ``out``'s interior (offset ``oo``); no activation."""
    R, C = x.shape[0], x.shape[3]
    r, c = x.shape[1] - 2 * xo, x.shape[2] - 2 * xo
    col = np.empty((R * r * c, C), x.dtype)
    n = 0
    for k in range(R):
        for i in range(r):
            for j in range(c):
                for ch in range(C):
                    col[n, ch] = x[k, i + xo, j + xo, ch]
                n += 1
    _finish(np.dot(col, w), b, P, out[:0], 0, False, out, oo)


@nb.njit(cache=True, nogil=True)
def gate(f, fo, g, v, P, out):
    """The gated fusion F = σ(g)·f + (1 − σ(g))·v (v constant over the map) on primal rows, and
    its tangent g_t σ(1 − σ)(f − v) + σ f_t + (1 − σ) v_t on the others: ``f`` the CNN features
    (interior at offset ``fo``), ``g`` (R, r, c, C) the gate's pre-activation, ``v`` (R, C) the
    pose branch → ``out`` (R, r, c, C). σ and f − v are the primal rows' (made once)."""
    R, r, c, C = g.shape
    sg = np.empty((P, r, c, C), g.dtype)
    diff = np.empty((P, r, c, C), g.dtype)
    for k in range(P):
        for i in range(r):
            for j in range(c):
                for ch in range(C):
                    s = 1.0 / (1.0 + np.exp(-g[k, i, j, ch]))
                    d = f[k, i + fo, j + fo, ch] - v[k, ch]
                    sg[k, i, j, ch], diff[k, i, j, ch] = s, d
                    out[k, i, j, ch] = v[k, ch] + s * d
    for k in range(P, R):
        q = k % P
        for i in range(r):
            for j in range(c):
                for ch in range(C):
                    s, d = sg[q, i, j, ch], diff[q, i, j, ch]
                    out[k, i, j, ch] = (g[k, i, j, ch] * (s * (1.0 - s)) * d + s * f[k, i + fo, j + fo, ch]
                                        + (1.0 - s) * v[k, ch])


@nb.njit(cache=True, nogil=True)
def dense(v, w, b, P, relu):
    """A linear layer on rows ``v`` (R, n) → (R, m), bias on primal rows, optionally ReLU."""
    R, n = v.shape
    m = w.shape[1]
    out = np.zeros((R, m), v.dtype)
    for k in range(R):
        for a in range(n):
            x = v[k, a]
            if x != 0.0:
                for j in range(m):
                    out[k, j] += x * w[a, j]
        if k < P:
            for j in range(m):
                out[k, j] += b[j]
        if relu:  # as v·(primal > 0), the primal's own sign first
            q = k % P
            for j in range(m):
                if k < P:
                    if out[k, j] < 0:
                        out[k, j] = 0.0
                elif not out[q, j] > 0:
                    out[k, j] *= 0.0
    return out


@nb.njit(cache=True, nogil=True)
def constant_map_conv(v, w, pixel_class, out):
    """A 3×3 convolution of a map constant over the grid (``v`` (R, C) at every pixel, zero
    padding) into ``out`` (R, r, c, C_out): per pixel class (which taps fall inside the map)
    one product, ``w`` (C, n_classes · C_out) the taps inside summed per class, and
    ``pixel_class`` (r·c,) each pixel's class."""
    R, r, c, Co = out.shape
    C, W = w.shape
    y = np.zeros(W, v.dtype)
    for k in range(R):
        y[:] = 0.0
        for a in range(C):
            x = v[k, a]
            if x != 0.0:
                for n in range(W):
                    y[n] += x * w[a, n]
        for p in range(r * c):
            o = pixel_class[p] * Co
            i, j = p // c, p % c
            for ch in range(Co):
                out[k, i, j, ch] = y[o + ch]


@nb.njit(cache=True, nogil=True)
def sensor_linear(y, L, X):
    """y[n, i, j, a] += Σ_b L[i, j, a, b] X[n, i, j, b]: the per-sensor linear term of the
    scaled input's first 3 channels (linear, so the same on primal and tangent rows)."""
    R, r, c, _ = y.shape
    for k in range(R):
        for i in range(r):
            for j in range(c):
                for a in range(3):
                    acc = 0.0
                    for bb in range(3):
                        acc += L[i, j, a, bb] * X[k, i, j, bb]
                    y[k, i, j, a] += acc
