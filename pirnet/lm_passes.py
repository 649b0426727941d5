"""The bookkeeping of :func:`pirnet.lm._compiled`'s passes over a model's remainder: per
frame, whether the next evaluation linearises (value and Jacobian) or takes the value alone,
the Jacobian kept for chord passes, and where the last evaluation was (the passes themselves,
and why their end point is the full model's, are in :func:`pirnet.lm._compiled`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .forward import Remainder


def _pose_dist(a, b):
    """|Δx| in the tangent metric (m and rad together) between poses (…, ≥6)."""
    return np.sqrt(((a[:, :6] - b[:, :6]) ** 2).sum(axis=1))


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
        near_lin = _pose_dist(X, self.x_lin[idx]) <= o.chord_radius
        settling = self.has_prev[idx] & (_pose_dist(X, self.x_prev[idx]) <= o.linearise_below)
        return np.where(self.has_lin[idx], ~near_lin, settling)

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
