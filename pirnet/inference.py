"""PIRNet's forward pass and its forward-mode tangents, made for small batches on a CPU.

The network is tiny (a few 3×3 convolutions over the 5 × 5 sensor grid, a 64-wide MLP), so in
eager torch most of a single frame's cost is per-operator overhead and a GEMM path that is slow
on this hardware (torch's MKL and oneDNN on an AMD core), not arithmetic. :class:`FusedPIRNet`
holds the network's weights once, laid out for matrix products, and evaluates

* the value at P poses (one row per pose), and
* the value with T tangents per pose (the rows PIRNet-in-the-Loop linearises with: 1 + T rows
  per pose, primal first, tangent k of pose i at row P + k·P + i),

in a few compiled calls per pass (:mod:`pirnet.network_kernels`: one per layer, each gathering
the 3×3 neighbourhoods of a zero-bordered channels-last map, multiplying on BLAS and writing
bias, residual and ReLU into the next map in the same sweep), with BLAS held to **one thread**
for the call (the latency path: a frame's solve runs on one core, and OpenBLAS' own threads
would fight the solver and any other process for the machine). ReLU passes a tangent where
its primal is positive; biases go on primal rows only; the gate's sigmoid multiplies a
tangent by σ(1 − σ) — the same rules as :func:`pirnet.pirnet_model.pirnet_jvp`, the eager
reference it is tested against (to 1e-6 relative in float32, to rounding in float64). One
saving the eager form cannot make: the pose branch's features are constant over the map, so
their half of the gate's 3×3 convolution is folded (the taps that fall inside the map, summed
per pixel): one 64 × 64 matrix per kind of pixel — corner, edge, interior, nine on a 5 × 5
grid — instead of a 3×3 convolution.

docs/solver.md says what else was tried (a frozen TorchScript graph, torch's own matrix
products, a numba convolution) and what each measured.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np
import torch

from .dipole import dipole_frame
from .lm_steps import tangent_basis_1
from .network import SENSOR_LINEAR_SCALE, PIRNet
from .network_kernels import constant_map_conv, conv1, conv3, dense, gate, sensor_linear

_BLAS: list[Any] = []  # threadpoolctl's controllers of numpy's BLAS, found once


def _blas_controllers() -> list:
    if not _BLAS:
        from threadpoolctl import ThreadpoolController

        _BLAS.append(ThreadpoolController().select(user_api="blas").lib_controllers)
    return _BLAS[0]


class OneThread:
    """numpy's BLAS on one thread for the duration (a few µs to set and restore)."""

    def __enter__(self):
        self.libs = _blas_controllers()
        self.before = [lib.num_threads for lib in self.libs]
        for lib in self.libs:
            if lib.num_threads != 1:
                lib.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        for lib, n in zip(self.libs, self.before):
            if n != 1:
                lib.set_num_threads(n)
        return False


def _np(t: torch.Tensor, dtype) -> np.ndarray:
    return t.detach().to(torch.float64).cpu().numpy().astype(dtype)


def _conv3_weight(conv: Any, dtype) -> np.ndarray:
    """(C_out, C_in, 3, 3) → (9·C_in, C_out), rows ordered (tap row, tap column, channel)."""
    w = _np(conv.weight, dtype)
    return np.ascontiguousarray(w.transpose(2, 3, 1, 0).reshape(-1, w.shape[0]))


def _conv1_weight(conv: Any, dtype) -> np.ndarray:
    w = _np(conv.weight, dtype)
    return np.ascontiguousarray(w.reshape(w.shape[0], -1).T)


def _bias(m: Any, dtype) -> np.ndarray:
    """The layer's bias, or an empty vector (the kernels' "no bias")."""
    b = getattr(m, "bias", None)
    return np.empty(0, dtype) if b is None else _np(b, dtype)


def _folded_classes(w: np.ndarray, r: int, c: int) -> tuple[np.ndarray, np.ndarray]:
    """A 3×3 convolution's weights (C_out, C, 3, 3) applied to a map constant over (r, c)
    with zero padding: per pixel the sum of the taps inside the map, which is one of a few
    matrices (9 on a grid of at least 3 × 3: corner, edge or interior). Returns those
    matrices side by side (C, n_classes·C_out) and each pixel's class (r·c,)."""
    mats: list[np.ndarray] = []
    cls = np.empty(r * c, dtype=np.int64)
    for i in range(r):
        for j in range(c):
            m = sum((w[:, :, di, dj].T for di in range(3) for dj in range(3)
                     if 0 <= i + di - 1 < r and 0 <= j + dj - 1 < c), np.zeros(w.shape[1::-1]))
            k = next((n for n, a in enumerate(mats) if np.array_equal(a, m)), len(mats))
            if k == len(mats):
                mats.append(m)
            cls[i * c + j] = k
    return np.ascontiguousarray(np.concatenate(mats, axis=1)), cls


class FusedPIRNet:
    """``net``'s weights in ``dtype`` (numpy float32 or float64), for :meth:`value` and
    :meth:`value_and_tangents`. A snapshot: :meth:`current` tells whether ``net``'s parameters
    changed since (torch counts in-place updates), and :class:`pirnet.pirnet_model.PIRNetModel`
    makes a new one when they did."""

    def __init__(self, net: PIRNet, dtype=np.float32) -> None:
        if not isinstance(net, PIRNet):
            raise TypeError(f"FusedPIRNet takes a PIRNet, not {type(net).__name__}")
        self.dtype = dt = np.dtype(dtype)
        self.net, self._params = net, list(net.parameters())
        self._versions = self._param_versions()
        enc = net.cnn
        r, c = self.r, self.c = net.cfg.grid_shape
        self.coords = (np.ascontiguousarray(_np(enc.coords, dt).transpose(1, 2, 0))
                       if enc.coord_channels else None)
        self._no_res = np.empty((0, 1, 1, 1), dt)  # the kernels' "no residual"
        self.stem = (_conv3_weight(enc.stem, dt), _bias(enc.stem, dt))
        self.blocks = []
        for m in enc.blocks:
            short = None if isinstance(m.shortcut, torch.nn.Identity) else (
                _conv1_weight(m.shortcut, dt), _bias(m.shortcut, dt))
            self.blocks.append(((_conv3_weight(m.conv1, dt), _bias(m.conv1, dt)),
                                (_conv3_weight(m.conv2, dt), _bias(m.conv2, dt)), short))
        self.fusion = net.fusion if net.use_physics else "none"
        C = enc.out_channels
        if net.use_physics:
            self.phy = [(np.ascontiguousarray(_np(lin.weight, dt).T), _np(lin.bias, dt))
                        for lin in net.phy if isinstance(lin, torch.nn.Linear)]
        if self.fusion == "gated":
            w = net.gate.weight.detach().to(torch.float64).numpy()
            self.gate_cnn = np.ascontiguousarray(w[:, :C].transpose(2, 3, 1, 0).reshape(-1, w.shape[0]), dtype=dt)
            fold, self.gate_class = _folded_classes(w[:, C:], r, c)
            self.gate_fold = fold.astype(dt)
            # the same per pixel (C, r·c·C) for batches in torch (:meth:`batch`)
            Co = w.shape[0]
            self.gate_phy = np.concatenate([fold[:, k * Co:(k + 1) * Co] for k in self.gate_class], axis=1).astype(dt)
            self.gate_bias = _bias(net.gate, dt)
            # the same fold for batches in torch (:meth:`batch`): the CNN half as a conv
            self.gate_cnn_t = net.gate.weight.detach()[:, :C].contiguous(memory_format=torch.channels_last)
            self.gate_phy_t = torch.from_numpy(self.gate_phy)
        elif self.fusion == "concat":
            w = _conv1_weight(net.mix, dt)  # (2C, C)
            self.mix_cnn, self.mix_phy, self.mix_bias = w[:C].copy(), w[C:].copy(), _bias(net.mix, dt)
        self.head = (_conv1_weight(net.head, dt), _bias(net.head, dt))
        self.sensor_lin = (_np(net.sensor_lin, dt) * dt.type(SENSOR_LINEAR_SCALE)
                           if net.cfg.sensor_linear else None)

    def _param_versions(self) -> tuple:
        return tuple(p._version for p in self._params)

    def current(self, net: torch.nn.Module) -> bool:
        """Whether this snapshot still holds ``net``'s weights (torch bumps a tensor's version
        at each in-place change)."""
        return net is self.net and self._param_versions() == self._versions

    # ------------------------------------------------------------------ the network
    def _rows(self, b: np.ndarray, pin: np.ndarray, P: int) -> np.ndarray:
        """The network on stacked rows: ``b`` (R, C_in, r, c), ``pin`` (R, n), the first P
        primal → (R, 3, r, c)."""
        X = np.ascontiguousarray(b.transpose(0, 2, 3, 1), dtype=self.dtype)
        return self.rows_last(X, pin, P).transpose(0, 3, 1, 2)

    def rows_last(self, X: np.ndarray, pin: np.ndarray, P: int) -> np.ndarray:
        """:meth:`_rows` channels-last: ``X`` (R, r, c, C_in) in this network's dtype →
        (R, r, c, 3); each layer one compiled call (:mod:`pirnet.network_kernels`), its
        matrix product on BLAS on the caller's threads."""
        dt, (r, c) = self.dtype, (self.r, self.c)
        R, C_in = X.shape[0], X.shape[-1]
        no_res = self._no_res
        # the input, zero-bordered, with the coordinate channels on primal rows
        a = np.zeros((R, r + 2, c + 2, C_in + (2 if self.coords is not None else 0)), dt)
        a[:, 1:-1, 1:-1, :C_in] = X
        if self.coords is not None:
            a[:P, 1:-1, 1:-1, C_in:] = self.coords
        w, b = self.stem
        h = np.zeros((R, r + 2, c + 2, w.shape[1]), dt)
        conv3(a, w, b, P, no_res, 0, True, h, 1)
        for (w1, b1), (w2, b2), short in self.blocks:
            if short is None:
                s, so = h, 1
            else:
                s, so = np.empty((R, r, c, short[0].shape[1]), dt), 0
                conv1(h, 1, short[0], short[1], P, s, 0)
            mid = np.zeros((R, r + 2, c + 2, w1.shape[1]), dt)
            conv3(h, w1, b1, P, no_res, 0, True, mid, 1)
            h = np.zeros((R, r + 2, c + 2, w2.shape[1]), dt)
            conv3(mid, w2, b2, P, s, so, True, h, 1)
        if self.fusion == "gated":
            v = self._pose_branch(pin, P)
            g = np.empty((R, r, c, self.gate_cnn.shape[1]), dt)
            constant_map_conv(v, self.gate_fold, self.gate_class, g)
            conv3(h, self.gate_cnn, self.gate_bias, P, g, 0, False, g, 0)
            F = np.empty_like(g)
            gate(h, 1, g, v, P, F)
        elif self.fusion == "none":
            F = np.ascontiguousarray(h[:, 1:-1, 1:-1])
        else:
            F = self._fuse(np.ascontiguousarray(h[:, 1:-1, 1:-1]), self._pose_branch(pin, P), P)
        w, b = self.head
        y = np.empty((R, r, c, w.shape[1]), dt)
        conv1(F, 0, w, b, P, y, 0)
        if self.sensor_lin is not None:  # linear in the input: the same map on every row
            sensor_linear(y, self.sensor_lin, X)
        return y

    def _pose_branch(self, pin: np.ndarray, P: int) -> np.ndarray:
        v = np.ascontiguousarray(pin, dtype=self.dtype)
        for w, bias in self.phy:
            v = dense(v, w, bias, P, True)
        return v

    def _fuse(self, f_cnn: np.ndarray, v: np.ndarray, P: int) -> np.ndarray:
        """The ungated fusions (the gate is :func:`pirnet.network_kernels.gate`)."""
        R, r, c, C = f_cnn.shape
        fp = v.reshape(R, 1, 1, C)
        if self.fusion == "sum":
            return np.ascontiguousarray(f_cnn + fp)
        mixed = np.empty_like(f_cnn)
        conv1(f_cnn, 0, self.mix_cnn, self.mix_bias, P, mixed, 0)
        mixed += (v @ self.mix_phy).reshape(R, 1, 1, C)
        V = mixed.reshape((R // P, P) + mixed.shape[1:])
        V *= V[0] > 0
        return mixed

    def batch(self, x: torch.Tensor, pin: torch.Tensor) -> torch.Tensor:
        """The network on a batch in torch (oneDNN's convolutions, made for many rows):
        ``x`` (R, C_in, r, c) channels-last and ``pin`` (R, n) in the network's dtype →
        (R, 3, r, c). ``net(x, pin)`` with the gate's pose half folded as in the fused rows:
        a 64-channel convolution and one product instead of a 128-channel convolution over
        the concatenated maps (the concatenation itself cost as much as the convolution) —
        ~1.3× per batch (docs/lut.md)."""
        net = self.net
        if self.fusion != "gated":
            return net(x, pin)
        R, (r, c) = x.shape[0], (self.r, self.c)
        f_cnn = net.cnn(x)
        v = net.phy(pin)
        g = torch.conv2d(f_cnn, self.gate_cnn_t, net.gate.bias, padding=1)
        g = g + (v @ self.gate_phy_t).view(R, r, c, -1).permute(0, 3, 1, 2)
        sigma = torch.sigmoid(g)
        y = net.head(sigma * f_cnn + (1.0 - sigma) * v[..., None, None])
        if net.cfg.sensor_linear:
            y = y + net.sensor_term(x)
        return y

    def value(self, b: np.ndarray, pin: np.ndarray) -> np.ndarray:
        """The scaled output (P, 3, r, c) for the scaled inputs ``b`` (P, C_in, r, c) and
        ``pin`` (P, n): ``net(b, pin)``."""
        with OneThread():
            return self._rows(b, pin, b.shape[0])

    def value_and_tangents(self, b: np.ndarray, bt: np.ndarray, pin: np.ndarray,
                           pint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The output (P, 3, r, c) and its tangents (T·P, 3, r, c) for input tangents ``bt``
        (T·P, C_in, r, c), ``pint`` (T·P, n), tangent k of pose i at row k·P + i — in one
        pass of (1 + T)·P rows (:func:`pirnet.pirnet_model.pirnet_jvp`'s contract)."""
        P = b.shape[0]
        with OneThread():
            y = self._rows(np.concatenate([b, bt]), np.concatenate([pin, pint]), P)
        return y[:P], y[P:]



# --------------------------------------------------------------------------------------
# the network's inputs and ΔB's Jacobian, compiled: the latency path around FusedPIRNet


@nb.njit(cache=True, nogil=True)
def loop_inputs(p, pos, rot, has_rot, moment, s0sq, center, half, desc, kernel, T, X, pin, s_out, ds_out, D):
    """PIRNet's scaled inputs at poses ``p`` (P, 6), and with ``T`` = 5 their tangents along
    (x, y, z, e1, e2) — what :meth:`pirnet.scaling.Scaling.pirnet_in_jvp` gives from
    :func:`pirnet.dipole.dipole_field_and_jacobian` and :func:`pirnet.scaling.kernel_fields`
    (the tests hold them equal), without a torch tensor: the dipole B_sim and the unit-axis
    kernel fields of each pose from the compiled dipole, s = sqrt(mean_i |B_i|² + s0²),
    ds = mean_i(B_i·dB_i)/s, d(B/s) = dB/s − B ds/s² (and K/s alike; K does not depend on
    the axis), the pose input (p − c)/h, u [, descriptor].

    Written into ``X`` (R, N, C_in) — channels-last rows, primal first, tangent t of pose q at
    row P + t·P + q —, ``pin`` (R, 6 + len(desc)), ``s_out`` (P,), ``ds_out`` (T, P) and ``D``
    (P, 6, T): each pose's tangent directions in the ambient pose space."""
    P, N = p.shape[0], pos.shape[0]
    jac = T > 0
    F = np.empty((N, 3))
    J = np.empty((N, 3, 6))
    KF = np.empty((3, N, 3))
    KJ = np.empty((3, N, 3, 6))
    dB = np.empty((N, 3))
    e = np.zeros(6)
    nd = desc.shape[0]
    for q in range(P):
        x = p[q]
        dipole_frame(x, pos, rot, has_rot, moment, F, J, jac)
        if kernel:
            for j in range(3):
                e[0], e[1], e[2] = x[0], x[1], x[2]
                e[3] = e[4] = e[5] = 0.0
                e[3 + j] = 1.0
                dipole_frame(e, pos, rot, has_rot, moment, KF[j], KJ[j], jac)
        acc = 0.0
        for i in range(N):
            for a in range(3):
                acc += F[i, a] * F[i, a]
        s = np.sqrt(acc / N + s0sq)
        s_out[q] = s
        inv = 1.0 / s
        for i in range(N):
            for a in range(3):
                X[q, i, a] = F[i, a] * inv
                if kernel:
                    for j in range(3):
                        X[q, i, 3 + 3 * j + a] = KF[j, i, a] * inv
        for k in range(3):
            pin[q, k] = (x[k] - center[k]) / half[k]
            pin[q, 3 + k] = x[3 + k]
        for k in range(nd):
            pin[q, 6 + k] = desc[k]
        if not jac:
            continue
        e10, e11, e12, e20, e21, e22 = tangent_basis_1(x[3], x[4], x[5])
        D[q, :, :] = 0.0
        D[q, 0, 0] = D[q, 1, 1] = D[q, 2, 2] = 1.0
        D[q, 3, 3], D[q, 4, 3], D[q, 5, 3] = e10, e11, e12
        D[q, 3, 4], D[q, 4, 4], D[q, 5, 4] = e20, e21, e22
        for t in range(T):
            row = P + t * P + q
            acc = 0.0
            for i in range(N):
                for a in range(3):
                    v = 0.0
                    for k in range(6):
                        v += J[i, a, k] * D[q, k, t]
                    dB[i, a] = v
                    acc += F[i, a] * v
            ds = acc / N * inv
            ds_out[t, q] = ds
            r = ds * inv
            for i in range(N):
                for a in range(3):
                    X[row, i, a] = dB[i, a] * inv - F[i, a] * inv * r
                    if kernel:
                        for j in range(3):
                            dk = KJ[j, i, a, 0] * D[q, 0, t] + KJ[j, i, a, 1] * D[q, 1, t] + KJ[j, i, a, 2] * D[q, 2, t]
                            X[row, i, 3 + 3 * j + a] = dk * inv - KF[j, i, a] * inv * r
            for k in range(3):
                pin[row, k] = D[q, k, t] / half[k]
                pin[row, 3 + k] = D[q, 3 + k, t]
            for k in range(nd):
                pin[row, 6 + k] = 0.0


@nb.njit(cache=True, nogil=True)
def loop_outputs(Y, s, ds, D, kappa, dB, J):
    """ΔB = κ s y (P, N, 3) and, with tangent rows, its Jacobian in the ambient pose
    (P, N, 3, 6): dΔB_t = κ (ds_t y + s y_t) along each direction t, then J = Σ_t dΔB_t D_tᵀ
    (:meth:`pirnet.scaling.Scaling.delta_out_jvp`, then back from the tangent directions).
    ``Y`` (R, N, 3): the network's rows as :func:`loop_inputs` stacked them."""
    P, N = dB.shape[0], dB.shape[1]
    T = ds.shape[0]
    for q in range(P):
        ks = kappa * s[q]
        for i in range(N):
            for a in range(3):
                y = Y[q, i, a]
                dB[q, i, a] = ks * y
                if T == 0:
                    continue
                for k in range(6):
                    J[q, i, a, k] = 0.0
                for t in range(T):
                    d = kappa * ds[t, q] * y + ks * Y[P + t * P + q, i, a]
                    for k in range(6):
                        J[q, i, a, k] += d * D[q, k, t]
