"""The bookkeeping of :func:`pirnet.lm._compiled`'s passes over a model's remainder: per
frame, whether the next evaluation linearises (value and Jacobian) or takes the value alone,
the Jacobian kept for chord passes, and where the last evaluation was (the passes themselves,
and why their end point is the full model's, are in :func:`pirnet.lm._compiled`)."""

from __future__ import annotations

from collections.abc import Callable

import numba as nb
import numpy as np

from .forward import Remainder


@nb.njit(cache=True, nogil=True)
def _modes(idx, X, x_lin, has_lin, x_prev, has_prev, chord_radius, linearise_below):
    """Per frame of ``idx``: True to linearise — away from the kept linearisation by more than
    ``chord_radius``, or (none kept yet) moved less than ``linearise_below`` since the last
    evaluation; distances in the tangent metric (m and rad together)."""
    out = np.empty(idx.size, dtype=np.bool_)
    for n in range(idx.size):
        q = idx[n]
        ref, tol = (x_lin[q], chord_radius) if has_lin[q] else (x_prev[q], linearise_below)
        d = 0.0
        for k in range(6):
            d += (X[n, k] - ref[k]) ** 2
        near = np.sqrt(d) <= tol
        out[n] = not near if has_lin[q] else (has_prev[q] and near)
    return out


@nb.njit(cache=True, nogil=True)
def commit_pass(idx, xn, stn, cvn, axn, xref, x_out, st_out, cov, aux, pass_tol):
    """A pass's solutions of frames ``idx`` into the outputs (its iterations added to theirs);
    returns which frames moved more than ``pass_tol`` (m or rad, any coordinate) from ``xref``."""
    moved = np.zeros(idx.size, dtype=np.bool_)
    for n in range(idx.size):
        q = idx[n]
        for k in range(6):
            if abs(xn[n, k] - xref[n, k]) > pass_tol:
                moved[n] = True
        stn[n, 2] += st_out[q, 2]
        x_out[q], st_out[q], cov[q], aux[q] = xn[n], stn[n], cvn[n], axn[n]
    return moved


class Passes:
    """The remainder evaluations of :func:`pirnet.lm._compiled`'s passes, per frame: the linearisation
    kept for chord passes and where the last evaluation was."""

    def __init__(self, model, P, N, opts):
        self.model, self.opts, self.N = model, opts, N
        self.value_fn: Callable[[np.ndarray], Remainder | None] | None = (
            getattr(model, "remainder_value", None) if opts.chord_radius > 0.0 else None)
        self.x_lin = np.zeros((P, 6))
        self.has_lin = np.zeros(P, dtype=bool)
        self.J: dict[str, np.ndarray] = {}  # stage → (P, N, 3, 6) the kept Jacobian
        self.x_prev = np.zeros((P, 6))
        self.has_prev = np.zeros(P, dtype=bool)

    def _mode(self, idx, X):
        """True where the frame linearises (value and Jacobian), False: value alone — with
        J̃ = 0 while the passes still move more than ``linearise_below``, with the kept
        Jacobian (a chord) within ``chord_radius`` of where it was taken."""
        o = self.opts
        if self.value_fn is None:
            return np.ones(idx.size, dtype=bool)
        return _modes(idx, X, self.x_lin, self.has_lin, self.x_prev, self.has_prev, o.chord_radius, o.linearise_below)

    def evaluate(self, idx, X) -> Remainder | None:
        """The remainder at poses X (m, 6) of frames ``idx``: linearised, or its value with
        the kept Jacobian (zero before the first linearisation)."""
        full = self._mode(idx, X)
        n_full = int(np.count_nonzero(full))
        self.x_prev[idx], self.has_prev[idx] = X, True
        vf = self.value_fn
        if n_full == idx.size or vf is None:  # every frame linearises (a single frame: one or the other)
            parts = [(None, self.model.remainder(X))]
        elif n_full == 0:
            parts = [(None, vf(X))]
        else:
            parts = [(full, self.model.remainder(X[full])), (~full, vf(X[~full]))]
        parts = [(sel, r) for sel, r in parts if r is not None]
        if not parts:
            return None
        m = idx.size
        out = {}
        for stage in ("field", "reading"):
            got = [(sel, getattr(r, stage), getattr(r, stage + "_jac")) for sel, r in parts]
            if all(v is None for _, v, _ in got):
                continue
            kept = self.J.setdefault(stage, np.zeros((self.x_lin.shape[0], self.N, 3, 6)))
            if len(got) == 1 and got[0][1] is not None:  # one evaluation covers every frame
                R, J = got[0][1], got[0][2]
                if J is None:  # a value pass: the kept Jacobian where there is one, else zero
                    J = np.where(self.has_lin[idx][:, None, None, None], kept[idx], 0.0)
                elif n_full:
                    kept[idx] = J
                out[stage] = (R, J)
                continue
            R, J = np.zeros((m, self.N, 3)), np.zeros((m, self.N, 3, 6))
            fresh = np.zeros(m, dtype=bool)
            for sel, v, j in got:
                if v is not None:
                    R[sel] = v
                if j is not None:
                    J[sel], fresh[sel] = j, True
            stale = ~fresh & self.has_lin[idx]
            J[stale] = kept[idx[stale]]
            kept[idx[full]] = J[full]
            out[stage] = (R, J)
        if n_full:
            self.x_lin[idx[full]], self.has_lin[idx[full]] = X[full], True
        f, r = out.get("field", (None, None)), out.get("reading", (None, None))
        return Remainder(f[0], f[1], r[0], r[1])
