"""Cold-start seeds for the LM solver, in closed form.

At a fixed magnet position the field is linear in the moment vector m (and in a uniform
background b), B = G(s)·[m; b]. So for every position s_k of a coarse grid the best m (and
b) is a linear least-squares solve, and its residual says how well s_k explains the frame.
The best few grid positions, with their fitted moment directions, are the LM's starts. The
columns of G are the one dipole forward model evaluated with unit moments.

Unweighted, the residual is ‖B‖² − ‖Q_kᵀB‖² (Q_k an orthonormal basis of G_k's columns),
so scoring a whole batch is one matrix product Y = B·Q; frames with every reading valid are
scored so (σ differences between sensors barely move a seed). Frames with masked readings
take a compiled weighted solve per grid position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .dipole import dipole_field
from .geometry import SensorArray

_nb = nb.njit(cache=True, nogil=True)


@dataclass(frozen=True)
class SeedGrid:
    array: SensorArray
    moment: float
    centers: np.ndarray  # (K, 3)
    G: np.ndarray  # (K, M, q) field per unit coefficient, sensor axes
    Q: np.ndarray  # (M, K*q) orthonormal bases, concatenated
    Rinv: np.ndarray  # (K, q, q) with G_k = Q_k R_k
    with_background: bool

    @classmethod
    def around(cls, array: SensorArray, moment: float, centers: np.ndarray,
               with_background: bool = False) -> SeedGrid:
        centers = np.ascontiguousarray(np.asarray(centers, dtype=np.float64).reshape(-1, 3))
        K, N = centers.shape[0], array.n
        cols = []
        for j in range(3):
            e = np.zeros((K, 6))
            e[:, :3] = centers
            e[:, 3 + j] = 1.0
            cols.append(dipole_field(e, array.positions, 1.0, array.rotations).reshape(K, 3 * N))
        if with_background:
            for j in range(3):
                b = np.zeros((N, 3))
                b[:, j] = 1.0
                col = array.to_sensor_axes(b).reshape(3 * N)
                cols.append(np.broadcast_to(col, (K, 3 * N)))
        G = np.ascontiguousarray(np.stack(cols, axis=-1))  # (K, M, q)
        Qs, Rs = np.linalg.qr(G)
        Rinv = np.ascontiguousarray(np.linalg.inv(Rs))
        Q = np.ascontiguousarray(Qs.transpose(1, 0, 2).reshape(3 * N, -1))
        return cls(array, float(moment), centers, G, Q, Rinv, with_background)

    @classmethod
    def default(cls, array: SensorArray, moment: float, with_background: bool = False) -> SeedGrid:
        """5 × 5 lateral × 4 heights over 1.5× the array's extent, heights up to 2.5× its
        half-size. The LM basin is wide: on the paper's workspace even 3 × 3 × 3 converges
        from ≥ 99.99 % of frames; this grid saves iterations (see docs/solver.md)."""
        key = (id(array), float(moment), bool(with_background))
        hit = _CACHE.get(key)
        if hit is not None and hit.array is array:
            return hit
        pos = array.positions
        half = max(float(np.max(np.abs(pos[:, :2]))), 0.05)
        xs = np.linspace(-1.5 * half, 1.5 * half, 5)
        zs = np.linspace(0.25 * half, 2.5 * half, 4)
        gx, gy, gz = np.meshgrid(xs, xs, zs, indexing="ij")
        centers = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
        centers[:, 2] += float(np.mean(pos[:, 2]))
        grid = cls.around(array, moment, centers, with_background)
        if len(_CACHE) > 32:
            _CACHE.clear()
        _CACHE[key] = grid
        return grid

    def kernel_tuple(self) -> tuple:
        """(Q, G, Rinv, centers) as :func:`pirnet.lm_kernels.solve_frame` takes them."""
        return (self.Q, self.G, self.Rinv, self.centers)

    @property
    def q(self) -> int:
        return self.G.shape[2]

    def projections(self, B: np.ndarray, w: np.ndarray):
        """Y = B·Q for the frames whose readings are all valid, and that mask (P,)."""
        uniform = np.all(w > 0, axis=1)
        Y = B @ self.Q if uniform.any() else np.zeros((B.shape[0], self.Q.shape[1]))
        return np.ascontiguousarray(Y), uniform

    def states(self, B: np.ndarray, w: np.ndarray, n: int, use_bg: bool, use_scale: bool):
        """The ``n`` best LM start states (P, n, nx) for frames ``B`` (P, M), weights ``w``.

        A state is position (3), unit axis (3), then background (3) and moment scale (1)
        when estimated.
        """
        P = B.shape[0]
        n = min(n, self.centers.shape[0])
        nx = 6 + 3 * use_bg + use_scale
        out = np.empty((P, n, nx))
        for i in range(0, P, 4096):  # bounded memory for Y
            sl = slice(i, min(P, i + 4096))
            Y, uniform = self.projections(B[sl], w[sl])
            _states_batch(Y, uniform, B[sl], w[sl], self.G, self.Rinv, self.centers, self.moment,
                          use_bg, use_scale, out[sl])
        return out


@_nb
def _insert_top(score, k, best_s, best_k):
    """Keep the len(best_k) highest scores, best first."""
    n = best_k.shape[0]
    if score <= best_s[n - 1]:
        return
    j = n - 1
    while j > 0 and best_s[j - 1] < score:
        best_s[j] = best_s[j - 1]
        best_k[j] = best_k[j - 1]
        j -= 1
    best_s[j] = score
    best_k[j] = k


@_nb
def frame_seeds(Y, uniform, b, w, G, Rinv, centers, moment, use_bg, use_scale, out):
    """Fill ``out`` (n, nx) with the n best start states of one frame; returns how many.

    ``Y`` is this frame's row of B·Q (used when ``uniform``); otherwise a weighted solve
    with weights ``w`` is done at every grid position.
    """
    K, M, q = G.shape
    n = out.shape[0]
    best_s = np.full(n, -np.inf)
    best_k = np.zeros(n, dtype=np.int64)
    coef = np.zeros((n, q))
    A = np.empty((q, q))
    rhs = np.empty(q)
    if uniform:
        for k in range(K):
            s = 0.0
            for i in range(q):
                v = Y[k * q + i]
                s += v * v  # ‖Q_kᵀB‖²: the energy that position k explains
            _insert_top(s, k, best_s, best_k)
        for j in range(n):
            k = best_k[j]
            for i in range(q):
                acc = 0.0
                for ii in range(q):
                    acc += Rinv[k, i, ii] * Y[k * q + ii]
                coef[j, i] = acc
    else:
        cs = np.zeros((K, q))
        for k in range(K):
            A[:, :] = 0.0
            rhs[:] = 0.0
            for m in range(M):
                w2 = w[m] * w[m]
                if w2 == 0.0:
                    continue
                for i in range(q):
                    gi = G[k, m, i] * w2
                    rhs[i] += gi * b[m]
                    for j in range(q):
                        A[i, j] += gi * G[k, m, j]
            ok = True
            for i in range(q):
                if not A[i, i] > 0.0:
                    ok = False
            if not ok or abs(np.linalg.det(A)) < 1e-300:
                continue
            c = np.linalg.solve(A, rhs)
            s = 0.0
            for i in range(q):
                s += rhs[i] * c[i]  # explained weighted energy
                cs[k, i] = c[i]
            _insert_top(s, k, best_s, best_k)
        for j in range(n):
            for i in range(q):
                coef[j, i] = cs[best_k[j], i]
    found = 0
    for j in range(n):
        if best_s[j] == -np.inf:
            break
        k = best_k[j]
        out[j, 0] = centers[k, 0]
        out[j, 1] = centers[k, 1]
        out[j, 2] = centers[k, 2]
        mag = np.sqrt(coef[j, 0] ** 2 + coef[j, 1] ** 2 + coef[j, 2] ** 2)
        if mag > 0.0:
            out[j, 3] = coef[j, 0] / mag
            out[j, 4] = coef[j, 1] / mag
            out[j, 5] = coef[j, 2] / mag
        else:
            out[j, 3] = 0.0
            out[j, 4] = 0.0
            out[j, 5] = 1.0
        col = 6
        if use_bg:
            out[j, 6] = coef[j, 3]
            out[j, 7] = coef[j, 4]
            out[j, 8] = coef[j, 5]
            col = 9
        if use_scale:
            out[j, col] = mag / moment if mag > 0.0 else 1.0
        found += 1
    return found


@nb.njit(cache=True, parallel=True, nogil=True)
def _states_batch(Y, uniform, B, w, G, Rinv, centers, moment, use_bg, use_scale, out):
    for p in nb.prange(B.shape[0]):
        got = frame_seeds(Y[p], uniform[p], B[p], w[p], G, Rinv, centers, moment,
                          use_bg, use_scale, out[p])
        fill_missing(out[p], got, centers)


@_nb
def fill_missing(out, got, centers):
    """Rows of ``out`` past ``got`` repeat the best seed (or a neutral one if none)."""
    if got == 0:
        out[0, :] = 0.0
        out[0, 2] = np.mean(centers[:, 2])
        out[0, 5] = 1.0
        if out.shape[1] in (7, 10):
            out[0, out.shape[1] - 1] = 1.0
        got = 1
    for j in range(got, out.shape[0]):
        out[j, :] = out[0, :]


_CACHE: dict = {}
