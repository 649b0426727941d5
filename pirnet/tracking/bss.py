"""Linear blind source separation of interference from the array's readings (paper §IV-E).

A window of W frames of the N sensors is a (W, 3N) table; scikit-learn's FastICA learns
``X ≈ S Aᵀ + μ``: k sources (W, k) mixed into the 3N channels by A (3N, k). The magnet's
own field is one part of what the sources span, an interferer — a soft-magnetic instrument
passing by, a current — another; nothing in ICA says which is which. The identification
here is by the model: **a component is interference when removing it makes the readings
better explained by the magnet's model** (the dipole, or whatever
:class:`~pirnet.forward.ForwardModel` is given). Greedily, up to ``max_remove`` times, the
component whose removal lowers the model's misfit the most is removed, if it lowers the
misfit by at least ``min_gain`` (relative); the misfit is the LM's cost ½Σ(r/σ)² summed
over ``fit_frames`` frames of the window, each solved warm from the raw readings' pose.

ICA's sources are centred: removing ``A_c s_c(t)`` removes how the interferer *varied*
over the window, not its level. With ``offsets`` the removed components also get a level
``o`` (least squares, the model's poses held), so the removed part is ``A_I (s_I(t) + o)``:
the interference's mean within the window is removed too, as far as it lies along A_I. This
can also absorb a constant model error that happens to lie along A_I; the misfit test
decides, as for the rest.

What to expect (measured in tests/test_tracking.py): an interferer whose time course is
independent of the magnet's motion (an oscillating source) is recovered and removed; the
plant's ``moving_ferromagnetic`` effect (an induced dipole *driven by the magnet's own
field*, moving slowly across the array) is neither independent of the magnet's signal nor a
fixed spatial pattern, and there the separation cannot do much (the numbers are in the
report of calib benchmark tracking and docs/results.md).

:class:`InterferenceSeparator`: ``clean(B_window)`` on a window, or ``push(B)`` frame by
frame (the unmixing is re-learnt every ``refit_every`` frames on the last ``window`` ones,
and applied to each new frame as it comes).
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np

from pirnet import lm
from pirnet.forward import ForwardModel

__all__ = ["SeparatorConfig", "SeparationInfo", "InterferenceSeparator"]


@dataclass(frozen=True)
class SeparatorConfig:
    """Settings of :class:`InterferenceSeparator` (counts of frames and components)."""

    window: int = 100  # frames the unmixing is learnt on
    n_components: int = 4  # ICA components (at most 3N and the window)
    max_remove: int = 2  # interference components removed at most
    min_gain: float = 0.5  # relative drop of the model's misfit a removal must bring
    fit_frames: int = 25  # frames of the window the model is fitted on to score a removal
    refit_every: int = 50  # streaming: frames between two learnings
    offsets: bool = True  # remove the removed components' level too, not only their variation
    check_frames: bool = True  # streaming: a frame keeps the removal only where the model explains it better
    random_state: int = 0
    max_iter: int = 400  # FastICA's iterations
    tol: float = 1e-4  # FastICA's tolerance

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("window", "n_components", "fit_frames", "refit_every", "max_iter") and \
                    not (isinstance(v, int) and v >= 1):
                raise ValueError(f"SeparatorConfig.{f.name} must be a positive integer, got {v!r}")
        if not (isinstance(self.max_remove, int) and self.max_remove >= 0):
            raise ValueError(f"SeparatorConfig.max_remove must be an integer >= 0, got {self.max_remove!r}")
        if not 0.0 <= self.min_gain < 1.0:
            raise ValueError(f"SeparatorConfig.min_gain must be in [0, 1), got {self.min_gain!r}")
        if self.window < 2 * self.n_components:
            raise ValueError(f"SeparatorConfig.window ({self.window}) must be at least twice "
                             f"n_components ({self.n_components})")


@dataclass
class SeparationInfo:
    """What one learning found: the components (``sources`` (W, k), ``mixing`` (3N, k),
    ``mean`` (3N,)), which were removed as interference (``removed``, in order) with their
    levels (``offsets``), the model's misfit before and after each removal (``misfit``:
    [raw, after the 1st, …]) and the removed part of the readings (``interference``
    (W, N, 3), T)."""

    removed: list[int]
    offsets: np.ndarray
    misfit: list[float]
    sources: np.ndarray
    mixing: np.ndarray
    mean: np.ndarray
    interference: np.ndarray
    unmixing: np.ndarray | None = field(repr=False, default=None)  # (k, 3N): s = U (x − μ)
    notes: list[str] = field(default_factory=list)

    @property
    def gain(self) -> float:
        """Relative drop of the misfit over all removals (0: nothing removed)."""
        return 0.0 if not self.removed else 1.0 - self.misfit[-1] / self.misfit[0]


class InterferenceSeparator:
    """Learns the unmixing on a window of frames and removes the interference components
    (module docstring). ``model``: the magnet's forward model the identification fits
    (e.g. :class:`pirnet.forward.DipoleModel`); ``noise_T``: σ per reading (scalar or
    (N, 3); None: :data:`pirnet.lm.NOMINAL_SIGMA_T`); ``options``: the LM's."""

    def __init__(self, config: SeparatorConfig | None = None, model: ForwardModel | None = None, *,
                 noise_T=None, options: lm.LMOptions = lm.LMOptions()) -> None:
        if model is None:
            raise ValueError("InterferenceSeparator needs the magnet's forward model to tell "
                             "interference from the magnet")
        self.config = config or SeparatorConfig()
        self.model = model
        self.noise_T = noise_T
        self.options = options
        self.reset()

    def reset(self) -> None:
        """Forget the window and the learnt unmixing."""
        self._buf: deque = deque(maxlen=self.config.window)
        self._since = 0
        # (U_I (r, 3N), A_I (3N, r), μ (3N,), o (r,))
        self._apply: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.learnings = 0
        self.applied = 0  # streaming frames the removal was applied to
        self.rejected = 0  # streaming frames it was not, as it did not help the model (check_frames)
        self._pose = None
        self.last_info: SeparationInfo | None = None

    # ------------------------------------------------------------------ window
    def clean(self, B_window, valid=None) -> tuple[np.ndarray, SeparationInfo]:
        """The window's readings (W, N, 3) with the interference components removed, and
        what was found. Readings that are invalid (``valid`` (W, N) or (W, N, 3) False, or
        non-finite) are filled with their channel's mean for learning and returned as given."""
        B = np.asarray(B_window, dtype=np.float64)
        if B.ndim != 3 or B.shape[2] != 3:
            raise ValueError(f"B_window must be (W, N, 3), got {B.shape}")
        W, N = B.shape[:2]
        c = self.config
        k = min(c.n_components, 3 * N, W // 2)
        X = B.reshape(W, 3 * N)
        ok = np.isfinite(X)
        if valid is not None:
            v = np.asarray(valid, dtype=bool)
            v = np.broadcast_to(v[..., None] if v.ndim == 2 else v, B.shape)
            ok &= v.reshape(W, 3 * N)
        fill = np.where(ok, X, 0.0).sum(axis=0) / np.maximum(ok.sum(axis=0), 1)
        Xf = np.where(ok, X, fill)
        U, A, mu, S, notes = self._ica(Xf, k)
        w = self._weights(N)
        idx = np.unique(np.linspace(0, W - 1, min(W, c.fit_frames)).astype(int))
        Bf = Xf[idx].reshape(-1, N, 3)
        vf = None if valid is None else np.broadcast_to(
            np.asarray(valid, bool)[..., None] if np.asarray(valid).ndim == 2 else np.asarray(valid, bool),
            B.shape)[idx]
        raw = lm.solve(self.model, Bf, noise_T=self.noise_T, valid=vf, options=self.options)
        x0 = raw.pose
        misfit = [float(raw.cost.sum())]
        removed: list[int] = []
        offsets = np.zeros(0)
        while len(removed) < c.max_remove:
            best = None
            for j in range(k):
                if j in removed:
                    continue
                trial = removed + [j]
                J, o = self._score(Xf[idx], S[idx][:, trial], A[:, trial], w, vf, x0, N)
                if best is None or J < best[0]:
                    best = (J, j, o)
            if best is None or not best[0] <= (1.0 - c.min_gain) * misfit[-1]:
                break
            removed.append(best[1])
            offsets = best[2]
            misfit.append(best[0])
        interference = np.zeros_like(Xf)
        if removed:
            interference = (S[:, removed] + offsets) @ A[:, removed].T
            self._apply = (U[removed], A[:, removed], mu, offsets)
        else:
            self._apply = None
        out = np.where(ok, X - interference, X).reshape(B.shape)
        info = SeparationInfo(removed=removed, offsets=offsets, misfit=misfit, sources=S, mixing=A, mean=mu,
                              interference=interference.reshape(B.shape), unmixing=U, notes=notes)
        self.learnings += 1
        self.last_info = info
        return out, info

    def _weights(self, N: int) -> np.ndarray:
        sig = lm.NOMINAL_SIGMA_T if self.noise_T is None else self.noise_T
        return np.broadcast_to(1.0 / np.asarray(sig, dtype=np.float64), (N, 3)).reshape(3 * N)

    def _ica(self, X: np.ndarray, k: int):
        from sklearn.decomposition import FastICA
        from sklearn.exceptions import ConvergenceWarning

        c = self.config
        ica = FastICA(n_components=k, whiten="unit-variance", random_state=c.random_state, max_iter=c.max_iter,
                      tol=c.tol)
        notes = []
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            S = ica.fit_transform(X)
        if any(issubclass(x.category, ConvergenceWarning) for x in caught):
            notes.append(f"FastICA did not converge in {c.max_iter} iterations")
        return ica.components_, ica.mixing_, ica.mean_, S, notes

    def _score(self, X, S_I, A_I, w, valid, x0, N):
        """The model's misfit of the readings ``X`` (F, 3N) with the components ``A_I``
        removed (with their least-squares level when ``offsets``), poses solved warm."""
        Xc = X - S_I @ A_I.T
        res = lm.solve(self.model, Xc.reshape(-1, N, 3), noise_T=self.noise_T, valid=valid, x0=x0,
                       options=self.options)
        o = np.zeros(A_I.shape[1])
        J = float(res.cost.sum())
        if self.config.offsets:
            pred = np.asarray(self.model.field(res.pose), dtype=np.float64).reshape(len(X), -1)
            wv = np.broadcast_to(w, X.shape)
            if valid is not None:
                wv = wv * np.asarray(valid, float).reshape(len(X), -1)
            r = (Xc - pred) * wv
            # min over o of Σ_t ‖r_t − (w_t ⊙ A) o‖²: one normal equation, poses held
            G = np.einsum("tm,mi,mj->ij", wv * wv, A_I, A_I)
            h = np.einsum("tm,mi->i", r * wv, A_I)
            try:
                o = np.linalg.solve(G, h)
            except np.linalg.LinAlgError:
                o = np.zeros(A_I.shape[1])
            J_o = 0.5 * float(((r - wv * (A_I @ o)) ** 2).sum())
            if J_o < J:
                J = J_o
            else:
                o = np.zeros(A_I.shape[1])
        return J, o

    # ------------------------------------------------------------------ streaming
    def push(self, B, valid=None) -> np.ndarray:
        """One frame (N, 3) in, that frame with the current interference estimate removed
        out. The unmixing is learnt once ``window`` frames are in, then every
        ``refit_every`` frames; until the first learning frames pass unchanged. With
        ``check_frames`` the removal is kept only when it lowers the model's misfit of this
        frame by ``min_gain`` (both solved warm from the previous frame's pose): an unmixing
        learnt on the last window that no longer fits the magnet's new place is not applied
        (counted in ``rejected``)."""
        B = np.asarray(B, dtype=np.float64)
        if B.ndim != 2 or B.shape[1] != 3:
            raise ValueError(f"a frame must be (N, 3), got {B.shape}")
        self._buf.append(B.copy())
        self._since += 1
        c = self.config
        if len(self._buf) == c.window and (self.learnings == 0 or self._since >= c.refit_every):
            self._since = 0
            self.clean(np.stack(self._buf))
        out = self.apply(B)
        if self._apply is None or not c.check_frames:
            return out
        both = lm.solve(self.model, np.stack([B, out]), noise_T=self.noise_T,
                        valid=None if valid is None else np.stack([valid, valid]),
                        x0=None if self._pose is None else np.stack([self._pose, self._pose]), options=self.options)
        keep = bool(both.cost[1] <= (1.0 - c.min_gain) * both.cost[0])
        self._pose = both.pose[1 if keep else 0].copy()
        if keep:
            self.applied += 1
            return out
        self.rejected += 1
        return B.copy()

    def apply(self, B) -> np.ndarray:
        """Frame(s) (..., N, 3) with the learnt interference removed (unchanged before any
        learning, or when the last learning removed nothing)."""
        B = np.asarray(B, dtype=np.float64)
        if self._apply is None:
            return B.copy()
        U_I, A_I, mu, o = self._apply
        x = B.reshape(*B.shape[:-2], -1)
        xf = np.where(np.isfinite(x), x, mu)
        s = (xf - mu) @ U_I.T
        return (x - (s + o) @ A_I.T).reshape(B.shape)

    @property
    def active(self) -> bool:
        """Something is being removed."""
        return self._apply is not None

