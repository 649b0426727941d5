"""The diagnosis: where the sim-to-real gap lies, which effect causes it, how far it shrinks.

1. Where: the residual r = B̄ − B_dipole(p_gt) against the measured floor, per sensor and
   axis, against height, lateral distance, axis direction and field magnitude; and the
   dipole-LM pose error over the workspace.
2. Which: every catalog effect (:mod:`pirnet.augmented`) is fitted on training
   configurations and scored on held-out ones (split by configuration, never within a
   burst). Significance is a cross-validated likelihood-ratio test: for each held-out
   configuration c the χ² decrease d_c = χ²_before − χ²_after (under the configuration's
   full covariance: sensor noise and the tracker's error through the gradient) as a
   fraction of its own χ²_before, and a one-sided Wilcoxon signed-rank test over
   configurations (the independent units: readings of one configuration share its pose
   error), p < P_SIGNIFICANT: a few near-field configurations cannot swamp it. Where the file
   does not declare the tracker's error it is estimated in passes (the selection, σ_t from
   its held-out residual, the selection again: docs/diagnosis.md). On held-out data an effect that only fits noise
   does not lower χ², so no penalty for its parameter count is needed; a second condition,
   an explained fraction ≥ 2 % of the excess over the floor, keeps negligible effects out.
   Effects whose Jacobians span (nearly) the same directions on this data (largest
   canonical correlation ≥ 0.98) are reported as confounded.
3. How far: greedy forward selection. At each step every remaining effect is refitted
   jointly with those selected; the one with the largest held-out χ² decrease is taken —
   or, among significant effects confounded with it that do ≥ 90 % as well, the one with the
   fewest parameters. It stops when nothing is significant or the held-out residual reaches
   the floor. The selected physics, refitted on every configuration, goes to physics.json.
4. What is left: the held-out residual's χ² per reading against 1, pooled and per region
   (height bands, bands of distance to the nearest sensor, each sensor; Holm over the
   regions), each against its own floor (:func:`unexplained_regions`); ``unexplained.status``
   says whether anything is significant (:func:`unexplained_status`, docs/diagnosis.md).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calib.data.dataset import Dataset
from calib.data.files import sha256_file
from calib.diagnosis.data import TO_MEASURE_NOISE, DiagnosisData, estimate_tracker_sigma, prepare
from calib.diagnosis.fit import applicable, column_space, fit, max_canonical_correlation, residual
from pirnet.augmented import EFFECTS, REGISTRATION_EFFECTS, Physics
from pirnet.metrics import orientation_error_deg, position_error, summarize

SCHEMA = "pirnet-diagnosis/1"
T_SIGNIFICANT = 3.5  # reported for comparison; significance is the rank test's P_SIGNIFICANT
P_SIGNIFICANT = 1e-4  # one-sided signed-rank p-value (13 effects tested per step: ~0.1 % per step)
TRACKER_PASSES = 4  # selections while the tracker's error is estimated
TRACKER_SETTLED = 0.1  # relative change of the estimate at which it has settled
MIN_EXPLAINED = 0.02
CONFOUND_CORR = 0.98
PARSIMONY = 0.9
MAX_STEPS = 8
UNEXPLAINED_RATIO = 1.2
AT_FLOOR = 1.10  # the floor's own uncertainty (background, pose terms) is a few per cent
#: what is left is also judged region by region: the held-out configurations in halves and in
#: thirds of their heights and of their distances to the nearest sensor, and each sensor's
#: readings; one family, Holm-corrected at P_SIGNIFICANT
REGION_SPLITS = (2, 3)
#: an estimated tracker error above this many times the per-axis scatter of one surveyed
#: marker (the file's repeated sensor surveys) is implausible: a note says so
MARKER_PLAUSIBLE = 3.0
#: ``unexplained.status``: nothing significant; significant, but the residual within
#: UNEXPLAINED_RATIO of the floor (the floor's own uncertainty); significant and above it
UNEXPLAINED_STATUS = ("at_floor", "within_floor_uncertainty", "unexplained")

SEPARATE = {
    frozenset({"moment_scale", "sensor_gain"}):
        "a field of known strength: a calibration coil, a reference magnetometer, or a magnet "
        "whose moment was measured independently (Helmholtz coil)",
    frozenset({"background", "sensor_offset"}):
        "background captures with the array turned (the background turns with the room, the "
        "offsets with the sensors), or a coil-applied known field",
    frozenset({"array_pose", "sensor_position"}):
        "a survey of the sensor positions (CMM, or a tracked probe on the board's fiducials), "
        "or a second collection with the array moved by a known amount",
    frozenset({"array_pose", "sensor_misalignment"}):
        "the array rotated by a known angle between two collections",
    frozenset({"magnet_offset", "array_pose"}):
        "configurations that turn the magnet about its own axis at fixed positions",
    frozenset({"moment_scale", "temperature_drift"}):
        "a collection over a deliberate temperature sweep (the paper's 20–40 °C)",
    frozenset({"sensor_offset", "temperature_drift"}):
        "background captures at several temperatures",
    frozenset({"saturation", "sensor_gain"}):
        "configurations at more heights: compression grows with the field, a gain does not",
}


#: the one word for each effect of the report (``effects[i]["verdict"]``), which the printed
#: table and report.html both show: "selected" by the greedy selection (significant at its
#: step, with the effects selected before it — it may not be significant alone); else
#: "significant" alone but not selected (confounded with, or explained by, the selected
#: effects); else "not significant"; "not applicable" where the data cannot show it
VERDICTS = ("selected", "significant", "not significant", "not applicable")


def verdict(applicable: bool, selected: bool, significant: bool) -> str:
    """The word of :data:`VERDICTS` for an effect."""
    if not applicable:
        return "not applicable"
    if selected:
        return "selected"
    return "significant" if significant else "not significant"


def separation_hint(a: str, b: str) -> str:
    return SEPARATE.get(frozenset({a, b}),
                        "configurations at more varied heights and axis directions, so that their "
                        "signatures differ")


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


def cv_rms(models: list[Physics], d: DiagnosisData) -> float:
    r = _cv(models, d, lambda m, idx: _raw_residual(m, d, idx))
    return float(np.sqrt(np.mean(r[d.w > 0] ** 2)))


def _chi_per_config(models: list[Physics], d: DiagnosisData) -> np.ndarray:
    """Held-out χ² of each configuration: under its full covariance where the floor has a
    tracker term (the pose error, shared by the configuration's readings, then counts in its
    three directions only, not in every reading), else whitened by the floor."""
    if d.pose_G is not None:
        return d.chi2_full(_cv(models, d, lambda m, idx: _raw_residual(m, d, idx)))[0]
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


def holm(p) -> np.ndarray:
    """Holm's step-down adjusted p-values of a family of tests: each one is significant at a
    family-wise level α when its adjusted p is below α."""
    p = np.asarray(p, float)
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (p.size - np.arange(p.size))))
    out = np.empty(p.size)
    out[order] = adj
    return out


def offset_free(d: DiagnosisData, r: np.ndarray) -> tuple[DiagnosisData, np.ndarray]:
    """The data and held-out residual ``r`` (C, N, 3) the test of what is left is taken on:
    the error of a subtracted background mean is one offset per sensor axis shared by every
    configuration it was subtracted from, not noise independent from one configuration to the
    next, so each sensor axis' (inverse-variance weighted) mean over those configurations is
    taken out of ``r`` and that error out of the sensor noise (unchanged where no background
    was subtracted). Otherwise a sensor whose background mean happens to be 3σ off makes all
    its configurations' χ² exceed 1 together."""
    bo = d.background_offsets()
    if bo is None:
        return d, r
    group, s_bg = bo
    used = d.w > 0
    out = r.copy()
    for g in np.unique(group):
        m = group == g
        w2 = np.where(used[m], d.w[m] ** 2, 0.0)
        mean = (w2 * r[m]).sum(axis=0) / np.maximum(w2.sum(axis=0), 1e-300)
        out[m] = np.where(used[m], r[m] - mean, r[m])
    noise = np.sqrt(np.maximum(d.sigma_noise**2 - s_bg**2, 1e-30))
    return dataclasses.replace(d, sigma_noise=noise), out


def left_over(d: DiagnosisData, r: np.ndarray, chi: np.ndarray, k: np.ndarray, configs: np.ndarray,
              sensor: int | None = None) -> dict:
    """The held-out residual ``r`` (C, N, 3) of the configurations ``configs`` (a (C,) mask) —
    of one sensor's readings where ``sensor`` is given — against their own floor: its RMS, the
    floor's and its parts', their ratio, and the test of what is left: each configuration's χ²
    per reading (``chi``, ``k``: of the region's readings under their full covariance, one
    per configuration of ``configs``, of :func:`offset_free`'s residual) against 1, one-sided
    signed-rank."""
    sl = (configs, slice(None)) if sensor is None else (configs, sensor)
    used = d.w[sl] > 0

    def rms(x):
        return float(np.sqrt(np.mean(x[sl][used] ** 2))) if used.any() else 0.0

    rms_T, floor = rms(r), rms(d.sigma)
    keep = k > 0
    return {"n": int(keep.sum()), "rms_T": rms_T, "floor_T": floor,
            "floor_parts_T": {"sensor_noise": rms(d.sigma_noise), "tracker_pose": rms(d.sigma_pose)},
            "ratio": rms_T / floor if floor > 0 else math.inf,
            "chi2_per_reading": float(chi.sum() / max(int(k.sum()), 1)),
            "p": signed_rank_p(chi[keep] / k[keep] - 1.0)}


def _bands(v: np.ndarray) -> list[np.ndarray]:
    """Masks of the halves and thirds (:data:`REGION_SPLITS`) of ``v`` by its quantiles, each
    band once (ties at a quantile can make a third a half), none that is every value."""
    out: list[np.ndarray] = []
    for k in REGION_SPLITS:
        edges = np.unique(np.quantile(v, np.linspace(0, 1, k + 1)))
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (v >= lo) & ((v <= hi) if hi == edges[-1] else (v < hi))
            if 2 <= m.sum() < v.size and not any(np.array_equal(m, o) for o in out):
                out.append(m)
    return out


def unexplained_regions(d: DiagnosisData, r: np.ndarray) -> list[dict]:
    """What is left, region by region (:data:`REGION_SPLITS`): the held-out configurations by
    height band and by band of distance to the nearest sensor, and each sensor's readings;
    each with :func:`left_over`, its Holm-adjusted p over the regions (``p_holm``) and
    whether it is significant: ``p_holm`` < P_SIGNIFICANT and its residual above
    UNEXPLAINED_RATIO × its own floor."""
    d0, r0 = offset_free(d, r)
    chi, k = d0.chi2_full(r0)
    chi_s, k_s = d0.chi2_full(r0, per_sensor=True)
    arr = d.ds.array
    out = []
    for kind, v in (("height", d.pose[:, 2]), ("distance_to_nearest_sensor", d.nearest_sensor_m())):
        for m in _bands(v):
            out.append({"kind": kind, "range_m": [float(v[m].min()), float(v[m].max())], "sensor": None,
                        "sensor_label": None, **left_over(d, r, chi[m], k[m], m)})
    every = np.ones(d.n_configs, dtype=bool)
    for i in range(arr.n):
        out.append({"kind": "sensor", "range_m": None, "sensor": i, "sensor_label": arr.label(i),
                    **left_over(d, r, chi_s[:, i], k_s[:, i], every, i)})
    adj = holm([g["p"] for g in out])
    for g, pa in zip(out, adj):
        g["p_holm"] = float(pa)
        g["significant"] = bool(pa < P_SIGNIFICANT and g["ratio"] > UNEXPLAINED_RATIO)
    return out


def region_order(g: dict) -> tuple[float, float]:
    """The order of regions by significance: the smallest Holm-adjusted p first, then the
    largest ratio to the floor."""
    return g["p_holm"], -g["ratio"]


def unexplained_status(pooled: dict, regions: list[dict]) -> str:
    """:data:`UNEXPLAINED_STATUS` of what is left: "unexplained" where the pooled test or a
    region is significant (p, Holm-adjusted for a region, below P_SIGNIFICANT and the residual
    above UNEXPLAINED_RATIO × its floor); "within_floor_uncertainty" where a p is below
    P_SIGNIFICANT but only the ratio guard clears it; else "at_floor"."""
    if pooled["significant"] or any(g["significant"] for g in regions):
        return "unexplained"
    if pooled["p"] < P_SIGNIFICANT or any(g["p_holm"] < P_SIGNIFICANT for g in regions):
        return "within_floor_uncertainty"
    return "at_floor"


def score(current: list[Physics], selected: list[str], effect: str, d: DiagnosisData) -> Score:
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


@dataclass
class Selection:
    corr: dict
    confounded: dict
    single: dict
    selected: list
    current: list
    steps: list


def _select(d: DiagnosisData, base: Physics, usable: list[str], say, at_floor: bool = True) -> Selection:
    """Confounding, each effect alone, and the greedy forward selection on ``d``'s floor.
    ``at_floor``: stop when the held-out residual is within :data:`AT_FLOOR` of the floor
    (not while the floor's tracker term is being estimated from that residual)."""
    allc = np.arange(d.n_configs)
    bases = [base] * len(d.folds)
    floor = d.floor_rms()
    say("how the effects overlap")
    spaces = {e: column_space(base, e, d, allc) for e in usable}
    corr = {(a, b): max_canonical_correlation(spaces[a], spaces[b])
            for i, a in enumerate(usable) for b in usable[i + 1:]}

    def c(a, b):
        return corr.get((a, b), corr.get((b, a), 0.0))

    confounded = {e: [o for o in usable if o != e and c(e, o) >= CONFOUND_CORR] for e in usable}

    # each effect alone on top of the dipole
    single: dict[str, Score] = {}
    for e in usable:
        say(f"fitting {e}")
        single[e] = score(bases, [], e, d)

    # greedy forward selection
    selected: list[str] = []
    current = bases
    steps = []
    rms_now = cv_rms(bases, d)
    scores = dict(single)
    for step in range(MAX_STEPS):
        if at_floor and rms_now <= AT_FLOOR * floor:
            break
        if step:
            scores = {}
            for e in usable:
                if e not in selected:
                    say(f"step {step + 1}: fitting {e} with {', '.join(selected)}")
                    scores[e] = score(current, selected, e, d)
        sig = [s for s in scores.values() if s.significant]
        if not sig:
            break
        best = max(sig, key=lambda s: s.mean_dchi)
        group = [s for s in sig if (s is best or c(best.name, s.name) >= CONFOUND_CORR)
                 and s.mean_dchi >= PARSIMONY * best.mean_dchi]
        choice = min(group, key=lambda s: (s.n_params, -s.mean_dchi))
        selected.append(choice.name)
        current = choice.physics
        rms_now = choice.rms_after_T
        steps.append({"physics": current,  # pose errors by pose_errors_of_steps, once selection is done

            "step": step + 1, "added": choice.name,
            "chosen_over": [s.name for s in group if s is not choice],
            "t": choice.t, "p": choice.p, "explained_fraction": choice.explained,
            "heldout_rms_before_T": choice.rms_before_T, "heldout_rms_after_T": choice.rms_after_T,
            "candidates": {s.name: {"t": s.t, "p": s.p, "explained_fraction": s.explained,
                                    "heldout_rms_after_T": s.rms_after_T,
                                    "significant": s.significant} for s in scores.values()},
        })

    return Selection(corr, confounded, single, selected, current, steps)


def pose_errors_of_steps(steps: list[dict], d: DiagnosisData) -> list[dict]:
    """The steps of a selection with their LM pose errors (each step's fold physics)."""
    out = []
    for st in steps:
        st = dict(st)
        pe = pose_errors(st.pop("physics"), d)
        st["pose_error_after_mm"] = _stats(pe["pos_mm"])
        st["orientation_error_after_deg"] = _stats(pe["ori_deg"])
        out.append(st)
    return out


def pose_errors(models: list[Physics] | None, d: DiagnosisData) -> dict:
    """LM over every configuration, each with its fold's physics (None: the plain dipole),
    scored against the ground truth corrected by the fitted registration effects."""
    if models is None:
        est, gt = d.localize(None, np.arange(d.n_configs)), d.pose
    else:
        est = np.empty((d.n_configs, 6))
        gt = np.empty((d.n_configs, 6))
        for m, (_, idx) in zip(models, d.folds):
            est[idx] = d.localize(m, idx)
            gt[idx] = m.magnet_pose(d.pose[idx], d.ctx.take(idx))
    return {"pos_mm": position_error(est, gt) * 1e3, "ori_deg": orientation_error_deg(est, gt), "pose": est}


def _stats(x: np.ndarray) -> dict:
    s = summarize(x)
    return {"mean": s["mean"], "std": s["std"], "median": s["median"], "p95": s["p95"]}


def where(phys: Physics, d: DiagnosisData, idx: np.ndarray | None = None) -> dict:
    """Where the residual of ``phys`` lies: per sensor, axis, height, lateral, axis polar
    angle and field magnitude (RMS over the readings used)."""
    idx = np.arange(d.n_configs) if idx is None else idx
    return where_residual(phys.predict(d.pose[idx], d.ctx.take(idx)) - d.B[idx], d, idx)


def where_residual(r: np.ndarray, d: DiagnosisData, idx: np.ndarray | None = None) -> dict:
    """Where a residual (len(idx), N, 3) lies."""
    idx = np.arange(d.n_configs) if idx is None else idx
    used = d.w[idx] > 0
    r2 = np.where(used, r**2, np.nan)
    per_sensor = np.sqrt(np.nanmean(r2, axis=(0, 2)))
    per_axis = np.sqrt(np.nanmean(r2, axis=(0, 1)))
    per_sa = np.sqrt(np.nanmean(r2, axis=0))
    rc = np.sqrt(np.nanmean(r2, axis=(1, 2)))  # per configuration
    pose = d.pose[idx]
    floor_c = np.sqrt(np.nanmean(np.where(used, d.sigma[idx] ** 2, np.nan), axis=(1, 2)))
    Bmag = np.sqrt(np.nanmean(np.where(used, d.B[idx] ** 2, np.nan), axis=(1, 2)))

    def binned(values, name, unit_scale=1.0, nbins=6):
        v = np.asarray(values, float)
        edges = np.unique(np.quantile(v, np.linspace(0, 1, nbins + 1)))
        if edges.size < 2:
            edges = np.array([v.min(), v.max() + 1e-12])
        out = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (v >= lo) & (v <= hi if hi == edges[-1] else v < hi)
            if m.any():
                out.append({f"{name}_lo": lo * unit_scale, f"{name}_hi": hi * unit_scale,
                            "rms_T": float(np.sqrt(np.mean(rc[m] ** 2))),
                            "floor_T": float(np.sqrt(np.mean(floor_c[m] ** 2))), "n": int(m.sum())})
        return out

    polar = np.degrees(np.arccos(np.clip(pose[:, 5], -1, 1)))
    return {
        "per_sensor_rms_T": per_sensor.tolist(),
        "per_axis_rms_T": per_axis.tolist(),
        "per_sensor_axis_rms_T": per_sa.tolist(),
        "by_height": binned(pose[:, 2], "z_m"),
        "by_lateral": binned(np.linalg.norm(pose[:, :2], axis=1), "lateral_m"),
        "by_axis_polar": binned(polar, "polar_deg"),
        "by_field": binned(Bmag, "field_rms_T"),
        "per_config_rms_T": rc.tolist(),
        "per_config_floor_T": floor_c.tolist(),
    }


@dataclass
class DiagnosisResult:
    report: dict
    physics: Physics  # the selected effects, refitted on every configuration
    data: DiagnosisData
    before: dict  # dipole-LM pose errors over every configuration
    after: dict  # LM on each fold's selected physics, held-out configurations
    gap_where: dict  # where the dipole's residual lies (per-configuration arrays for plots)
    left_where: dict  # where the held-out residual of the selected physics lies


def diagnose(ds: Dataset, *, folds: int = 3, seed: int = 0,
             candidates: tuple[str, ...] = EFFECTS,
             progress: Callable[[str], None] | None = None, tracker_sigma_m: float | None = None,
             tracker_source: str = "option") -> DiagnosisResult:
    """Diagnose ``ds``; ``tracker_sigma_m`` (from ``tracker_source``, "option" or "bench"): the
    tracker's position error per axis, else the file's pose_std, else estimated."""
    d = prepare(ds, folds=folds, seed=seed, tracker_sigma_m=tracker_sigma_m, tracker_source=tracker_source)
    base = Physics(ds.array, ds.magnet, {}, ds.array.full_scale_T, d.ctx.body_R is not None,
                   background_reading=ds.background_mean())
    return diagnose_data(d, base, seed=seed, candidates=candidates, progress=progress)


def diagnose_data(d: DiagnosisData, base: Physics, *, seed: int = 0,
                  candidates: tuple[str, ...] = EFFECTS,
                  progress: Callable[[str], None] | None = None) -> DiagnosisResult:
    """The diagnosis of prepared data ``d`` from the plain model ``base`` (several runs:
    :mod:`calib.diagnosis.runs` gives both)."""
    say = progress or (lambda s: None)
    ds = d.ds
    allc = np.arange(d.n_configs)
    bases = [base] * len(d.folds)
    say("where the gap lies")
    before = pose_errors(None, d)

    usable, skipped = [], {}
    for e in candidates:
        why = applicable(e, d)
        (skipped.__setitem__(e, why) if why else usable.append(e))
    estimates: list[float] = []
    if d.tracker_source == "estimated":
        # the first pass without a tracker term; then σ_t from the held-out residual of the
        # selected physics, and the selection again with it, until σ_t settles
        for _ in range(TRACKER_PASSES):
            sel = _select(d, base, usable, say, at_floor=False)
            s_t = estimate_tracker_sigma(_cv(sel.current, d, lambda m, idx, d=d: _raw_residual(m, d, idx)), d)
            estimates.append(s_t)
            if d.tracker_sigma_m is not None and abs(s_t - d.tracker_sigma_m) <= TRACKER_SETTLED * d.tracker_sigma_m:
                break
            say(f"tracker error estimated: {s_t * 1e3:.3f} mm")
            d = d.with_tracker_sigma(s_t)
        else:
            sel = _select(d, base, usable, say, at_floor=False)
        d.notes.append(f"no pose_std: the tracker's position error is estimated from the data, "
                       f"{d.tracker_sigma_m * 1e3:.3g} mm per axis (passes: "
                       f"{', '.join(f'{x * 1e3:.3g}' for x in estimates)} mm)")
        if d.marker_sigma_m is not None and d.tracker_sigma_m > MARKER_PLAUSIBLE * d.marker_sigma_m:
            d.notes.append(f"the estimated tracker error, {d.tracker_sigma_m * 1e3:.3g} mm per axis, is "
                           f"{d.tracker_sigma_m / d.marker_sigma_m:.2g}× the scatter of one surveyed marker "
                           f"({d.marker_sigma_m * 1e3:.3g} mm per axis, from the file's repeated sensor surveys), "
                           "which bounds a rigid body's error: it has likely absorbed something else (an "
                           "unmodelled effect near the sensors, or sensor noise above the assumed)")
    else:
        sel = _select(d, base, usable, say)
    corr, confounded, single, selected, current = (
        sel.corr, sel.confounded, sel.single, sel.selected, sel.current)
    steps = pose_errors_of_steps(sel.steps, d)
    floor = d.floor_rms()
    gap_where = where(base, d)

    say("refitting the selected effects on every configuration")
    final = fit(base, selected, d, allc).physics if selected else base
    after = pose_errors(current if selected else None, d)
    rms_before = cv_rms(bases, d)
    rms_after = cv_rms(current, d)
    # what is left: is it still above the floor? Each configuration's χ² under its full
    # covariance (the pose error shared by its readings) per reading, against 1: a one-sided
    # signed-rank test over configurations, and more than UNEXPLAINED_RATIO × the floor
    r_raw = _cv(current, d, lambda m, idx: _raw_residual(m, d, idx))
    d0, r0 = offset_free(d, r_raw)
    chi_full, k_used = d0.chi2_full(r0)
    per_c = chi_full / np.maximum(k_used, 1)
    n = per_c.size
    t_left = float((per_c.mean() - 1.0) / (per_c.std(ddof=1) / math.sqrt(n))) if n > 1 and per_c.std() > 0 else 0.0
    pooled = left_over(d, r_raw, chi_full, k_used, np.ones(d.n_configs, dtype=bool))
    pooled["significant"] = bool(pooled["p"] < P_SIGNIFICANT and pooled["ratio"] > UNEXPLAINED_RATIO)
    p_left, ratio = pooled["p"], pooled["ratio"]
    regions = unexplained_regions(d, r_raw)
    status = unexplained_status(pooled, regions)
    left_sig = status == "unexplained"
    flagged = sorted((g for g in regions if g["significant"]), key=region_order)
    if flagged and not d.noise_measured:
        # one reading per configuration: a noise σ' per reading instead of the assumed one adds
        # σ'² − σ² to every reading's variance; the region's excess says how large σ' would be
        g = flagged[0]
        implied = math.sqrt(g["floor_parts_T"]["sensor_noise"] ** 2 + max(g["rms_T"] ** 2 - g["floor_T"] ** 2, 0.0))
        d.notes.append(f"the noise is assumed ({d.noise_source.sigma_T * 1e6:.3g} µT per reading, "
                       f"{d.noise_source.about}): a sensor noise of {implied * 1e6:.3g} µT per reading would "
                       f"account for what is left in the most significant region; {TO_MEASURE_NOISE}")
    left_where = where_residual(r_raw, d)
    part_noise, part_pose = pooled["floor_parts_T"]["sensor_noise"], pooled["floor_parts_T"]["tracker_pose"]
    worst = np.argsort(left_where["per_sensor_rms_T"])[::-1][:3]
    at_step = {st["added"]: st["p"] for st in sel.steps}
    labels = ds.array.sensor_names

    effects_out = []
    for e in candidates:
        if e in skipped:
            effects_out.append({"name": e, "applicable": False, "why_not": skipped[e],
                                "verdict": verdict(False, False, False), "selected": False,
                                "selected_at_step": None, "p_at_selection": None, "significant": False,
                                "explained_fraction": 0.0,
                                "heldout_rms_before_T": rms_before, "heldout_rms_after_T": rms_before,
                                "params": None, "confounded_with": []})
            continue
        s = single[e]
        one = fit(base, [e], d, allc).physics.params[e]
        effects_out.append({
            "name": e, "applicable": True, "verdict": verdict(True, e in selected, s.significant),
            "selected_at_step": selected.index(e) + 1 if e in selected else None,
            "p_at_selection": at_step.get(e),
            "significant": s.significant, "t": s.t, "p": s.p,
            "n_params": s.n_params, "explained_fraction": s.explained,
            "heldout_rms_before_T": s.rms_before_T, "heldout_rms_after_T": s.rms_after_T,
            "params": _params_summary(e, one),
            "confounded_with": confounded[e],
            "separate_by": {o: separation_hint(e, o) for o in confounded[e]},
            "consistent_with_background_noise": s.background_consistent,
            "selected": e in selected,
        })
    report = {
        "schema": SCHEMA,
        "dataset": ds.path,
        "dataset_sha256": sha256_file(ds.path) if ds.path and os.path.isfile(ds.path) else None,
        "n_configs": d.n_configs, "folds": len(d.folds), "n_heldout": d.n_configs,
        "sensor_labels": labels,
        "noise_floor_T": floor,
        "noise_measured": d.noise_measured,
        "noise_source": d.noise_source.to_json(),
        "floor_parts_T": {"sensor_noise": part_noise, "tracker_pose": part_pose},
        "tracker_sigma_m": {
            "value": d.tracker_sigma_m, "source": d.tracker_source,
            "estimates": estimates,
            # the per-axis scatter of one surveyed marker (the file's repeated sensor surveys): an
            # upper bound on a rigid body's error, not a measurement of it
            "survey_marker_sigma_m": d.marker_sigma_m,
            "plausible_against_survey": (None if d.marker_sigma_m is None or d.tracker_source != "estimated"
                                         else bool(d.tracker_sigma_m <= MARKER_PLAUSIBLE * d.marker_sigma_m)),
            "about": {"file": "the file's /configs/pose_std, per configuration (value: null)",
                      "option": "calib diagnose --tracker-sigma-mm", "bench": "the bench file's [tracker] sigma_m",
                      "estimated": "maximum likelihood from the held-out residual after the selected "
                                   "effects (docs/diagnosis.md)"}[d.tracker_source],
        },
        "selected": selected,
        "steps": steps,
        "effects": effects_out,
        "not_applicable": skipped,
        "final": {
            "heldout_rms_before_T": rms_before, "heldout_rms_after_T": rms_after,
            "pose_error_before_mm": _stats(before["pos_mm"]), "pose_error_after_mm": _stats(after["pos_mm"]),
            "orientation_error_before_deg": _stats(before["ori_deg"]),
            "orientation_error_after_deg": _stats(after["ori_deg"]),
            "registration_corrected": [e for e in selected if e in REGISTRATION_EFFECTS],
        },
        "unexplained": {
            "significant": left_sig, "status": status, "pooled_significant": pooled["significant"],
            "ratio_to_floor": ratio, "t": t_left, "p": p_left,
            "chi2_per_reading": pooled["chi2_per_reading"],
            "regions": regions,
            "region_test": {"family": len(regions), "correction": "holm", "level": P_SIGNIFICANT,
                            "ratio_above": UNEXPLAINED_RATIO},
            # the held-out residual's mean square, split into what the floor explains (the
            # sensor noise, the tracker) and the excess over it
            "attributed_T": {"sensor_noise": part_noise, "tracker_pose": part_pose,
                             "excess": float(math.sqrt(max(rms_after**2 - floor**2, 0.0)))},
            "where": {"worst_sensors": [int(i) for i in worst],
                      "worst_sensor_labels": [labels[int(i)] for i in worst],
                      "per_sensor_rms_T": left_where["per_sensor_rms_T"],
                      "per_axis_rms_T": left_where["per_axis_rms_T"],
                      "by_height": left_where["by_height"],
                      "by_field": left_where["by_field"]},
        },
        "where": {k: v for k, v in gap_where.items() if not k.startswith("per_config")},
        "confounding": {f"{a}~{b}": v for (a, b), v in corr.items() if v >= 0.5},
        "notes": d.notes,
        "method": {"significance": f"{len(d.folds)}-fold cross-validated likelihood ratio: each held-out "
                                   "configuration's χ² decrease (under its full covariance: sensor noise and the tracker's "
                                   "error through the field gradient) as a fraction of its own χ² before, "
                                   "one-sided Wilcoxon signed-rank test over configurations, "
                                   f"p < {P_SIGNIFICANT:g}, and explained fraction ≥ {MIN_EXPLAINED}",
                   "unexplained": "each held-out configuration's χ² under its full covariance (sensor noise "
                                  "and the tracker's error through the field gradient) per reading, "
                                  f"one-sided signed-rank test of > 1 at p < {P_SIGNIFICANT:g}, and a held-out "
                                  f"residual above {UNEXPLAINED_RATIO}× the floor; pooled, and per region (halves "
                                  "and thirds of the heights and of the distances to the nearest sensor, each "
                                  "sensor: its readings under their own covariance) against the region's own "
                                  f"floor, Holm-corrected over the {len(regions)} regions",
                   "p_significant": P_SIGNIFICANT,
                   "confounded_if_canonical_correlation_at_least": CONFOUND_CORR,
                   "folds": len(d.folds), "seed": seed},
    }
    return DiagnosisResult(report, final, d, before, after, gap_where, left_where)


def _params_summary(effect: str, x: np.ndarray) -> dict | list:
    x = np.asarray(x, float)
    if effect in ("sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position"):
        v = x.reshape(-1, 3)
        return {"rms": float(np.sqrt(np.mean(v**2))), "max_abs": float(np.abs(v).max()),
                "values": v.tolist()}
    return x.tolist()
