"""The finite magnet's correction as a compiled table: value and analytic Jacobian.

The correction ΔB = B_real − B_dipole of an axially symmetric, axially magnetised magnet
(:mod:`pirnet.finite_magnet`: ring, cylinder, stack, centred on the magnet centre) is, in
the magnet's own frame, a function of the distance R = |d| (d = r − c) and the polar angle
θ = atan2(ρ, z) only (z = d·u, r⊥ = d − z u, ρ = |r⊥|), linear in the moment:

    ΔB = g(R, θ) r⊥ + h(R, θ) u,    g = B_ρ / ρ (smooth on the axis),  h = B_z.

The point dipole is the exact l = 1 term of the multipole expansion, and the magnets are
symmetric about their mid-plane, so the correction starts at l = 3: g = s⁶ G(s, θ),
h = s⁵ H(s, θ) with s = a / R, where G and H are even polynomials in s (and in θ about 0
and π) that tend to the octupole's at s → 0. The table holds G and H on a uniform (s, θ)
grid, s ∈ [0, 1] (R from ``a`` to infinity: no cut-off radius), θ ∈ [0, π], with ghost
nodes from those symmetries (s → −s, θ → −θ, θ → 2π − θ) and one magpylib row beyond s = 1;
the s = 0 row is the even-polynomial extrapolation of the three nearest rows.
Interpolation is Catmull-Rom bicubic (C¹), so the Jacobian w.r.t. the magnet centre c and
the ambient axis u is closed-form through the chain rule (s, θ, r⊥, û = u / |u|).

``a`` (:attr:`FiniteTable.a`) is ``radius_factor`` × the magnet's circumscribed radius:
nearer than that the table is not the magnet (the lookup clamps s to 1; sensors are never
that close — :meth:`FiniteTable.covers` says whether a set of poses stays out).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .dipole import dipole_field
from .finite_magnet import finite_magnet_field, has_finite_model
from .geometry import MagnetSpec

_nb = nb.njit(cache=True, nogil=True)


@dataclass(frozen=True)
class FiniteTable:
    """G, H (n_s + 3, n_θ + 3): node (k, j) at s = (k − 1) h_s, θ = (j − 1) h_θ (padded by
    one ghost node each side); ``a`` m; G in T/m, H in T, at the magnet's nominal moment."""

    G: np.ndarray
    H: np.ndarray
    a: float
    h_s: float
    h_theta: float

    @property
    def params(self) -> np.ndarray:
        """[a, 1/h_s, 1/h_θ] as :func:`finite_frame` takes them."""
        return np.array([self.a, 1.0 / self.h_s, 1.0 / self.h_theta])

    def covers(self, mpose: np.ndarray, pos: np.ndarray) -> bool:
        """Whether every sensor in ``pos`` (N, 3) is at least ``a`` from every magnet centre."""
        c = np.asarray(mpose, dtype=np.float64).reshape(-1, 6)[:, None, :3]
        return bool((np.linalg.norm(pos[None] - c, axis=-1) >= self.a).all())

    def correction(self, mpose: np.ndarray, pos: np.ndarray, jacobian: bool = False):
        """ΔB (P, N, 3) at sensors ``pos`` (N, 3) of magnets at ``mpose`` (P, 6), array
        frame — and its Jacobian (P, N, 3, 6) w.r.t. (c, u) with ``jacobian``."""
        X = np.ascontiguousarray(np.asarray(mpose, dtype=np.float64).reshape(-1, 6))
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        F = np.zeros((X.shape[0], pos.shape[0], 3))
        J = np.zeros((X.shape[0], pos.shape[0], 3, 6))
        _correction_batch(X, pos, self.G, self.H, self.params, F, J)
        return (F, J) if jacobian else F


def circumscribed_radius(magnet: MagnetSpec) -> float:
    """Radius of the smallest sphere about the centre that holds the magnet (m)."""
    return math.hypot(magnet.outer_diameter_m / 2, magnet.count * magnet.length_m / 2)


@functools.lru_cache(maxsize=8)
def finite_table(magnet: MagnetSpec, n_s: int = 64, n_theta: int = 1024,
                 radius_factor: float = 2.0) -> FiniteTable:
    """Tabulate ``magnet``'s correction (one magpylib call over the grid); cached per magnet."""
    if not has_finite_model(magnet):
        raise ValueError(f"no finite-size model for a {magnet.shape!r} magnet")
    a = radius_factor * circumscribed_radius(magnet)
    h_s, h_t = 1.0 / n_s, math.pi / n_theta
    s = np.arange(1, n_s + 2) * h_s  # rows 1 .. n_s + 1 (the last: the ghost beyond s = 1)
    th = np.arange(n_theta + 1) * h_t
    R = a / s[:, None]
    # on the axis B_ρ/ρ is its limit; a point 1e-5 rad off the axis gives it to O(1e-10)
    thc = np.clip(th, 1e-5, math.pi - 1e-5)[None, :]
    rho, z = R * np.sin(thc), R * np.cos(thc)
    pts = np.stack([rho, np.zeros_like(rho), z], axis=-1).reshape(-1, 3)
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    B = (finite_magnet_field(magnet, pose, pts) - dipole_field(pose, pts, magnet.nominal_moment_Am2))
    B = B.reshape(s.size, th.size, 3)
    sv = s[:, None]
    g = B[..., 0] / rho / sv ** 6
    hh = B[..., 2] / sv ** 5
    G = np.empty((n_s + 3, n_theta + 3))
    H = np.empty_like(G)
    for T, v in ((G, g), (H, hh)):
        T[2:, 1:-1] = v
        T[1, 1:-1] = 1.5 * v[0] - 0.6 * v[1] + 0.1 * v[2]  # s = 0: even in s, to O(s⁶)
        T[0, 1:-1] = v[0]  # s = −h: even in s
        T[:, 0] = T[:, 2]  # θ = −h: even about 0
        T[:, -1] = T[:, -3]  # θ = π + h: even about π
    return FiniteTable(np.ascontiguousarray(G), np.ascontiguousarray(H), a, h_s, h_t)


# --------------------------------------------------------------------------------------
# compiled evaluation


@_nb
def _cr_weights(t):
    """Catmull-Rom weights of the 4 nodes about a cell at fraction t, and their t-derivatives."""
    t2 = t * t
    t3 = t2 * t
    return (0.5 * (-t3 + 2.0 * t2 - t), 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
            0.5 * (-3.0 * t3 + 4.0 * t2 + t), 0.5 * (t3 - t2),
            0.5 * (-3.0 * t2 + 4.0 * t - 1.0), 0.5 * (9.0 * t2 - 10.0 * t),
            0.5 * (-9.0 * t2 + 8.0 * t + 1.0), 0.5 * (3.0 * t2 - 2.0 * t))


@_nb
def _lookup(G, H, s, th, inv_hs, inv_ht):
    """(G, ∂G/∂s, ∂G/∂θ, H, ∂H/∂s, ∂H/∂θ) at (s, θ); s clamped to [0, 1]."""
    n_s = G.shape[0] - 3
    n_t = G.shape[1] - 3
    us = min(max(s, 0.0), 1.0) * inv_hs
    i = min(int(us), n_s - 1)
    ut = min(max(th, 0.0), np.pi) * inv_ht
    j = min(int(ut), n_t - 1)
    w0, w1, w2, w3, d0, d1, d2, d3 = _cr_weights(ut - j)
    g = gs = gt = h = hs = ht = 0.0
    ws = _cr_weights(us - i)
    for p in range(4):
        a, b = ws[p], ws[4 + p]
        k = i + p
        g0, g1, g2, g3 = G[k, j], G[k, j + 1], G[k, j + 2], G[k, j + 3]
        h0, h1, h2, h3 = H[k, j], H[k, j + 1], H[k, j + 2], H[k, j + 3]
        vg = w0 * g0 + w1 * g1 + w2 * g2 + w3 * g3
        tg = d0 * g0 + d1 * g1 + d2 * g2 + d3 * g3
        vh = w0 * h0 + w1 * h1 + w2 * h2 + w3 * h3
        th_ = d0 * h0 + d1 * h1 + d2 * h2 + d3 * h3
        g += a * vg
        gs += b * vg
        gt += a * tg
        h += a * vh
        hs += b * vh
        ht += a * th_
    return g, gs * inv_hs, gt * inv_ht, h, hs * inv_hs, ht * inv_ht


@_nb
def finite_frame(x, sens_pos, G, H, tp, scale, F, Jp):
    """F += scale·ΔB(x) (N, 3, array frame), Jp += its Jacobian (N, 3, 6) w.r.t. the ambient
    pose x = (c, u); ``tp`` = :attr:`FiniteTable.params`. The axis enters as û = u / |u|.
    Allocation-free: it runs in the LM's inner loop."""
    a, inv_hs, inv_ht = tp[0], tp[1], tp[2]
    nu = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    u = (x[3] / nu, x[4] / nu, x[5] / nu)
    for i in range(sens_pos.shape[0]):
        d = (sens_pos[i, 0] - x[0], sens_pos[i, 1] - x[1], sens_pos[i, 2] - x[2])
        z = d[0] * u[0] + d[1] * u[1] + d[2] * u[2]
        rp = (d[0] - z * u[0], d[1] - z * u[1], d[2] - z * u[2])
        rho = np.sqrt(rp[0] * rp[0] + rp[1] * rp[1] + rp[2] * rp[2])
        R2 = rho * rho + z * z
        s = a / np.sqrt(R2)
        th = np.arctan2(rho, z)
        Gv, Gs, Gt, Hv, Hs, Ht = _lookup(G, H, s, th, inv_hs, inv_ht)
        s2 = s * s
        s4 = s2 * s2
        s5 = s4 * s
        s6 = s4 * s2
        g = Gv * s6
        h = Hv * s5
        # ∂/∂s of g, h (the table's and the power's), then the chain rule through s, θ
        gS = Gs * s6 + 6.0 * Gv * s5
        hS = Hs * s5 + 5.0 * Hv * s4
        gT = Gt * s6
        hT = Ht * s5
        ir = 1.0 / rho if rho > 0.0 else 0.0  # G_θ, H_θ vanish on the axis
        iR2 = 1.0 / R2
        # per column b: ∂s/∂d_b, ∂θ/∂d_b, ∂θ/∂û_b, hence ∂g/∂d_b, ∂h/∂d_b, ∂g/∂û_b, ∂h/∂û_b
        gd0, gd1, gd2, hd0, hd1, hd2, gu0, gu1, gu2, hu0, hu1, hu2 = _grads(d, u, rp, ir, z, rho, s, iR2,
                                                                             gS, hS, gT, hT)
        gd, hd, gu, hu = (gd0, gd1, gd2), (hd0, hd1, hd2), (gu0, gu1, gu2), (hu0, hu1, hu2)
        # ∂û/∂u = (I − û ûᵀ)/|u|: the axis columns lose (∂ΔB/∂û)·û, per row
        # tu_a = Σ_b ∂ΔB_a/∂û_b û_b (with d·û = z, ∂θ/∂û·û = −ρ z / R²)
        q = -rho * z * iR2
        su = scale / nu
        for a_ in range(3):
            ra, ua = rp[a_], u[a_]
            tu = ra * gT * q + ua * (h - 2.0 * g * z + hT * q)
            F[i, a_] += scale * (g * ra + h * ua)
            for b in range(3):
                dab = 1.0 if a_ == b else 0.0
                # ∂ΔB/∂d (∂/∂c = −∂/∂d) and ∂ΔB/∂û
                Jd = ra * gd[b] + g * (dab - ua * u[b]) + ua * hd[b]
                Ju = ra * gu[b] - g * (z * dab + ua * d[b]) + h * dab + ua * hu[b]
                Jp[i, a_, b] -= scale * Jd
                Jp[i, a_, 3 + b] += su * (Ju - tu * u[b])


@_nb
def _grads(d, u, rp, ir, z, rho, s, iR2, gS, hS, gT, hT):
    """(∂g/∂d, ∂h/∂d, ∂g/∂û, ∂h/∂û), 12 scalars: the chain rule through s and θ."""
    e0, e1, e2 = rp[0] * ir, rp[1] * ir, rp[2] * ir
    ds0, ds1, ds2 = -s * d[0] * iR2, -s * d[1] * iR2, -s * d[2] * iR2  # ∂s/∂d
    td0 = (z * e0 - rho * u[0]) * iR2  # ∂θ/∂d
    td1 = (z * e1 - rho * u[1]) * iR2
    td2 = (z * e2 - rho * u[2]) * iR2
    z2 = z * z
    tu0 = (-z2 * e0 - rho * d[0]) * iR2  # ∂θ/∂û
    tu1 = (-z2 * e1 - rho * d[1]) * iR2
    tu2 = (-z2 * e2 - rho * d[2]) * iR2
    return (gS * ds0 + gT * td0, gS * ds1 + gT * td1, gS * ds2 + gT * td2,
            hS * ds0 + hT * td0, hS * ds1 + hT * td1, hS * ds2 + hT * td2,
            gT * tu0, gT * tu1, gT * tu2, hT * tu0, hT * tu1, hT * tu2)


@nb.njit(cache=True, parallel=True, nogil=True)
def _correction_batch(X, pos, G, H, tp, F, J):
    for p in nb.prange(X.shape[0]):
        finite_frame(X[p], pos, G, H, tp, 1.0, F[p], J[p])
