"""The diagnosis: where the sim-to-real gap lies, which effect causes it, how far it shrinks.

1. Where: the residual r = B̄ − B_dipole(p_gt) against the measured floor, per sensor and
   axis, against height, lateral distance, axis direction and field magnitude; and the
   dipole-LM pose error over the workspace.
2. Which: every catalog effect (:mod:`pirnet.augmented`) is fitted on training
   configurations and scored on held-out ones (split by configuration, never within a
   burst). Significance is a cross-validated likelihood-ratio test: for each held-out
   configuration c the χ² decrease d_c = χ²_before − χ²_after (whitened by the floor), and a
   one-sided t-test of mean(d) > 0 over configurations (the independent units: readings of
   one configuration share its pose error). On held-out data an effect that only fits noise
   does not lower χ², so no penalty for its parameter count is needed; a second condition,
   an explained fraction ≥ 2 % of the excess over the floor, keeps negligible effects out.
   Effects whose Jacobians span (nearly) the same directions on this data (largest
   canonical correlation ≥ 0.98) are reported as confounded.
3. How far: greedy forward selection. At each step every remaining effect is refitted
   jointly with those selected; the one with the largest held-out χ² decrease is taken —
   or, among significant effects confounded with it that do ≥ 90 % as well, the one with the
   fewest parameters. It stops when nothing is significant or the held-out residual reaches
   the floor. The selected physics, refitted on every configuration, goes to physics.json.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pirnet import lm
from pirnet.augmented import EFFECTS, REGISTRATION_EFFECTS, Physics
from pirnet.forward import DipoleModel
from pirnet.metrics import orientation_error_deg, position_error, summarize

from calib.data.dataset import Dataset
from calib.diagnosis.data import DiagnosisData, prepare
from calib.diagnosis.fit import applicable, column_space, fit, max_canonical_correlation, residual

SCHEMA = "pirnet-diagnosis/1"
T_SIGNIFICANT = 3.5
MIN_EXPLAINED = 0.02
CONFOUND_CORR = 0.98
PARSIMONY = 0.9
MAX_STEPS = 8
UNEXPLAINED_RATIO = 1.2
AT_FLOOR = 1.10  # the floor's own uncertainty (background, pose terms) is a few per cent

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

    @property
    def significant(self) -> bool:
        return (self.t > T_SIGNIFICANT and self.explained >= MIN_EXPLAINED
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


def score(current: list[Physics], selected: list[str], effect: str, d: DiagnosisData) -> Score:
    fits = [fit(cur, selected + [effect], d, train).physics for cur, (train, _) in zip(current, d.folds)]
    dchi = _chi_per_config(current, d) - _chi_per_config(fits, d)
    n = dchi.size
    sd = float(np.std(dchi, ddof=1)) if n > 1 else math.inf
    t = float(np.mean(dchi) / (sd / math.sqrt(n))) if sd > 0 else (math.inf if np.mean(dchi) > 0 else 0.0)
    rb, ra = cv_rms(current, d), cv_rms(fits, d)
    floor = d.floor_rms()
    excess = rb**2 - floor**2
    explained = float((rb**2 - ra**2) / excess) if excess > 0 else 0.0
    k = int(fits[0].params[effect].size)
    return Score(effect, fits, k, rb, ra, float(np.mean(dchi)), t, explained,
                 _background_consistent(effect, fits, d))


def pose_errors(models: list[Physics] | None, d: DiagnosisData) -> dict:
    """LM over every configuration, each with its fold's physics (None: the plain dipole),
    scored against the ground truth corrected by the fitted registration effects."""
    ds = d.ds
    if models is None:
        res = lm.solve(DipoleModel.for_magnet(ds.array, ds.magnet), d.B, valid=d.w > 0)
        est, gt = res.pose, d.pose
    else:
        est = np.empty((d.n_configs, 6))
        gt = np.empty((d.n_configs, 6))
        for m, (_, idx) in zip(models, d.folds):
            res = lm.solve(m.for_localization(), d.B[idx], valid=d.w[idx] > 0)
            est[idx] = res.pose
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
             progress: Callable[[str], None] | None = None) -> DiagnosisResult:
    say = progress or (lambda s: None)
    d = prepare(ds, folds=folds, seed=seed)
    allc = np.arange(d.n_configs)
    base = Physics(ds.array, ds.magnet, {}, ds.array.full_scale_T, d.ctx.body_R is not None,
                   background_reading=ds.background_mean())
    bases = [base] * len(d.folds)
    floor = d.floor_rms()
    say("where the gap lies")
    gap_where = where(base, d)
    before = pose_errors(None, d)

    usable, skipped = [], {}
    for e in candidates:
        why = applicable(e, d)
        (skipped.__setitem__(e, why) if why else usable.append(e))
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
        if rms_now <= AT_FLOOR * floor:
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
        pe = pose_errors(current, d)
        steps.append({
            "step": step + 1, "added": choice.name,
            "chosen_over": [s.name for s in group if s is not choice],
            "t": choice.t, "explained_fraction": choice.explained,
            "heldout_rms_before_T": choice.rms_before_T, "heldout_rms_after_T": choice.rms_after_T,
            "pose_error_after_mm": _stats(pe["pos_mm"]), "orientation_error_after_deg": _stats(pe["ori_deg"]),
            "candidates": {s.name: {"t": s.t, "explained_fraction": s.explained,
                                    "heldout_rms_after_T": s.rms_after_T,
                                    "significant": s.significant} for s in scores.values()},
        })

    say("refitting the selected effects on every configuration")
    final = fit(base, selected, d, allc).physics if selected else base
    after = pose_errors(current if selected else None, d)
    rms_before = cv_rms(bases, d)
    rms_after = cv_rms(current, d)
    # what is left: is it still above the floor? (per-configuration χ² per reading vs 1)
    r = _cv(current, d, lambda m, idx: residual(m, d, idx))
    used = d.w > 0
    per_c = np.sum(r**2, axis=(1, 2)) / np.maximum(used.sum(axis=(1, 2)), 1)
    n = per_c.size
    t_left = float((per_c.mean() - 1.0) / (per_c.std(ddof=1) / math.sqrt(n))) if n > 1 and per_c.std() > 0 else 0.0
    ratio = rms_after / floor if floor > 0 else math.inf
    left_where = where_cv(current, d)
    left_sig = bool(t_left > T_SIGNIFICANT and ratio > UNEXPLAINED_RATIO)
    worst = np.argsort(left_where["per_sensor_rms_T"])[::-1][:3]

    effects_out = []
    for e in candidates:
        if e in skipped:
            effects_out.append({"name": e, "applicable": False, "why_not": skipped[e],
                                "significant": False, "explained_fraction": 0.0,
                                "heldout_rms_before_T": rms_before, "heldout_rms_after_T": rms_before,
                                "params": None, "confounded_with": []})
            continue
        s = single[e]
        one = fit(base, [e], d, allc).physics.params[e]
        effects_out.append({
            "name": e, "applicable": True, "significant": s.significant, "t": s.t,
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
        "n_configs": d.n_configs, "folds": len(d.folds), "n_heldout": d.n_configs,
        "noise_floor_T": floor,
        "noise_measured": d.noise_measured,
        "floor_parts_T": {
            "sensor_noise": float(np.sqrt(np.mean(d.sigma_noise[used] ** 2))),
            "tracker_pose": float(np.sqrt(np.mean(d.sigma_pose[used] ** 2))),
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
            "significant": left_sig, "ratio_to_floor": ratio, "t": t_left,
            "where": {"worst_sensors": [int(i) for i in worst],
                      "per_sensor_rms_T": left_where["per_sensor_rms_T"],
                      "per_axis_rms_T": left_where["per_axis_rms_T"],
                      "by_height": left_where["by_height"],
                      "by_field": left_where["by_field"]},
        },
        "where": {k: v for k, v in gap_where.items() if not k.startswith("per_config")},
        "confounding": {f"{a}~{b}": v for (a, b), v in corr.items() if v >= 0.5},
        "notes": d.notes,
        "method": {"significance": f"{len(d.folds)}-fold cross-validated likelihood ratio: one-sided "
                                   "t-test over held-out configurations of the χ² decrease, "
                                   f"t > {T_SIGNIFICANT}, and explained fraction ≥ {MIN_EXPLAINED}",
                   "confounded_if_canonical_correlation_at_least": CONFOUND_CORR,
                   "folds": len(d.folds), "seed": seed},
    }
    return DiagnosisResult(report, final, d, before, after, gap_where, left_where)


def where_cv(models: list[Physics], d: DiagnosisData) -> dict:
    """:func:`where` of the held-out residuals (each configuration by its fold's model)."""
    r = _cv(models, d, lambda m, idx: _raw_residual(m, d, idx))
    return where_residual(r, d)


def _params_summary(effect: str, x: np.ndarray) -> dict | list:
    x = np.asarray(x, float)
    if effect in ("sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position"):
        v = x.reshape(-1, 3)
        return {"rms": float(np.sqrt(np.mean(v**2))), "max_abs": float(np.abs(v).max()),
                "values": v.tolist()}
    return x.tolist()
