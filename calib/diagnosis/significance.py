"""Is an effect significant? Its cross-validated likelihood-ratio test (:func:`score`).

An effect is fitted on each fold's training configurations (on top of the effects selected
before it) and scored on the held-out ones: for each held-out configuration c the χ²
decrease d_c = χ²_before − χ²_after (under the configuration's full covariance: sensor noise
and the tracker's error through the gradient) as a fraction of its own χ²_before, and a
one-sided Wilcoxon signed-rank test over configurations (:func:`signed_rank_p`: the
configurations are the independent units, the readings of one share its pose error),
p < :data:`P_SIGNIFICANT`. A second condition, an explained fraction ≥ :data:`MIN_EXPLAINED`
of the excess over the floor, keeps negligible effects out, and offsets no larger than the
error of the subtracted background mean are not significant either (:class:`Score`).
:func:`cv_residual` and :func:`cv_rms` are the held-out residual every test is taken on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib.diagnosis.data import DiagnosisData
from calib.diagnosis.fit import fit, residual
from pirnet.augmented import Physics

T_SIGNIFICANT = 3.5  # reported for comparison; significance is the rank test's P_SIGNIFICANT
P_SIGNIFICANT = 1e-4  # one-sided signed-rank p-value (13 effects tested per step: ~0.1 % per step)
MIN_EXPLAINED = 0.02


@dataclass
class Score:
    name: str
    physics: list[Physics]  # one per fold
    n_params: int
    rms_before_T: float
    rms_after_T: float
    mean_dchi: float
    t: float
    explained: float
    background_consistent: bool = False  # offsets no larger than the background's own noise
    p: float = 1.0  # one-sided signed-rank p-value of the normalised χ² decreases

    @property
    def significant(self) -> bool:
        return (self.p < P_SIGNIFICANT and self.explained >= MIN_EXPLAINED
                and not self.background_consistent)


def _cv(models: list[Physics], d: DiagnosisData, fn) -> np.ndarray:
    """fn(model, held-out idx) per fold, put back in configuration order."""
    out = [None] * d.n_configs
    for m, (_, test) in zip(models, d.folds):
        vals = fn(m, test)
        for i, c in enumerate(test):
            out[c] = vals[i]
    return np.asarray(out)


def _raw_residual(m: Physics, d: DiagnosisData, idx: np.ndarray) -> np.ndarray:
    return m.predict(d.pose[idx], d.ctx.take(idx)) - d.B[idx]


def cv_residual(models: list[Physics], d: DiagnosisData) -> np.ndarray:
    """The held-out residual (C, N, 3) of each fold's physics ``models``, in configuration
    order: every configuration predicted by the physics fitted without it."""
    return _cv(models, d, lambda m, idx: _raw_residual(m, d, idx))


def cv_rms(models: list[Physics], d: DiagnosisData) -> float:
    r = cv_residual(models, d)
    return float(np.sqrt(np.mean(r[d.w > 0] ** 2)))


def _chi_per_config(models: list[Physics], d: DiagnosisData) -> np.ndarray:
    """Held-out χ² of each configuration: under its full covariance where the floor has a
    tracker term (the pose error, shared by the configuration's readings, then counts in its
    three directions only, not in every reading), else whitened by the floor."""
    if d.pose_G is not None:
        return d.chi2_full(cv_residual(models, d))[0]
    return _cv(models, d, lambda m, idx: np.sum(residual(m, d, idx) ** 2, axis=(1, 2)))


def _background_consistent(effect: str, fits: list[Physics], d: DiagnosisData) -> bool:
    """Are fitted offsets (or a fitted background) no larger than the error of the
    subtracted background mean? (a χ² test at 99.9 %)"""
    if effect not in ("sensor_offset", "background") or d.sigma_bg is None:
        return False
    from scipy.stats import chi2

    vals = []
    for f in fits:
        x = f.params[effect]
        if effect == "sensor_offset":
            vals.append(float(np.sum((x.reshape(-1, 3) / d.sigma_bg) ** 2)))
            dof = x.size
        else:
            var = float(np.mean(d.sigma_bg**2)) / d.ds.array.n
            vals.append(float(np.sum(x**2) / var))
            dof = 3
    return float(np.mean(vals)) < chi2.ppf(0.999, dof)


def signed_rank_p(u: np.ndarray) -> float:
    """One-sided Wilcoxon signed-rank p-value of median(u) > 0 (zeros dropped)."""
    from scipy.stats import wilcoxon

    u = np.asarray(u, float)
    u = u[np.isfinite(u) & (u != 0)]
    if u.size < 2:
        return 1.0
    return float(wilcoxon(u, alternative="greater").pvalue)


def score(current: list[Physics], selected: list[str], effect: str, d: DiagnosisData) -> Score:
    """``effect`` fitted on each fold's training configurations with the ``selected`` ones,
    from each fold's ``current`` physics, and scored on the held-out configurations."""
    fits = [fit(cur, selected + [effect], d, train).physics for cur, (train, _) in zip(current, d.folds)]
    chi_before = _chi_per_config(current, d)
    dchi = chi_before - _chi_per_config(fits, d)
    # each configuration's decrease as a fraction of its own χ²: a few near-field
    # configurations with large χ² weigh as much as any other in the rank test
    p = signed_rank_p(dchi / np.maximum(chi_before, 1e-300))
    n = dchi.size
    sd = float(np.std(dchi, ddof=1)) if n > 1 else math.inf
    t = float(np.mean(dchi) / (sd / math.sqrt(n))) if sd > 0 else (math.inf if np.mean(dchi) > 0 else 0.0)
    rb, ra = cv_rms(current, d), cv_rms(fits, d)
    # the excess over the floor; where the floor's tracker term is estimated from this very
    # residual, over the sensor noise alone (the estimated term follows what is unexplained)
    floor = d.noise_floor_rms() if d.tracker_source == "estimated" else d.floor_rms()
    excess = rb**2 - floor**2
    explained = float((rb**2 - ra**2) / excess) if excess > 0 else 0.0
    k = int(fits[0].params[effect].size)
    return Score(effect, fits, k, rb, ra, float(np.mean(dchi)), t, explained,
                 _background_consistent(effect, fits, d), p)
