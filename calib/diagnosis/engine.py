"""The diagnosis: where the sim-to-real gap lies, which effect causes it, how far it shrinks
(:func:`diagnose`, :func:`diagnose_data`; each step in its own module).

1. Where (:mod:`calib.diagnosis.where`): the residual r = B̄ − B_dipole(p_gt) against the
   measured floor, per sensor and axis, against height, lateral distance, axis direction and
   field magnitude; and the dipole-LM pose error over the workspace.
2. Which (:mod:`calib.diagnosis.significance`): every catalog effect (:mod:`pirnet.augmented`)
   is fitted on training configurations and scored on held-out ones (split by configuration,
   never within a burst). Significance is a cross-validated likelihood-ratio test: for each
   held-out configuration c the χ² decrease d_c = χ²_before − χ²_after (under the
   configuration's full covariance: sensor noise and the tracker's error through the
   gradient) as a fraction of its own χ²_before, and a one-sided Wilcoxon signed-rank test
   over configurations (the independent units: readings of one configuration share its pose
   error), p < P_SIGNIFICANT: a few near-field configurations cannot swamp it. Where the file
   does not declare the tracker's error it is estimated in passes (the selection, σ_t from
   its held-out residual, the selection again: :mod:`calib.diagnosis.tracker`,
   docs/diagnosis.md). On held-out data an effect that only fits noise does not lower χ², so
   no penalty for its parameter count is needed; a second condition, an explained fraction
   ≥ 2 % of the excess over the floor, keeps negligible effects out. Effects whose Jacobians
   span (nearly) the same directions on this data (largest canonical correlation ≥ 0.98) are
   reported as confounded.
3. How far (:mod:`calib.diagnosis.selection`): greedy forward selection. At each step every
   remaining effect is refitted jointly with those selected; the one with the largest
   held-out χ² decrease is taken — or, among significant effects confounded with it that do
   ≥ 90 % as well, the one with the fewest parameters. It stops when nothing is significant
   or the held-out residual reaches the floor. The selected physics, refitted on every
   configuration, goes to physics.json.
4. What is left (:mod:`calib.diagnosis.verdict`): the held-out residual's χ² per reading
   against 1, pooled and per region (height bands, bands of distance to the nearest sensor,
   each sensor; Holm over the regions), each against its own floor; ``unexplained.status``
   says whether anything is significant (docs/diagnosis.md).

The engine computes; what it found (:class:`Findings`) becomes diagnosis.json's document by
:func:`calib.diagnosis.document.diagnosis_document`, the result's ``report``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calib.data.dataset import Dataset
from calib.diagnosis.data import DiagnosisData, prepare
from calib.diagnosis.document import diagnosis_document
from calib.diagnosis.fit import applicable, fit
from calib.diagnosis.selection import Selection, select
from calib.diagnosis.significance import cv_residual, cv_rms
from calib.diagnosis.tracker import plausible_against_survey, select_estimating_tracker
from calib.diagnosis.verdict import LeftOver, noise_note, what_is_left
from calib.diagnosis.where import pose_errors, pose_errors_of_steps, where, where_residual
from pirnet.augmented import EFFECTS, Physics


@dataclass
class DiagnosisResult:
    report: dict
    physics: Physics  # the selected effects, refitted on every configuration
    data: DiagnosisData
    before: dict  # dipole-LM pose errors over every configuration
    after: dict  # LM on each fold's selected physics, held-out configurations
    gap_where: dict  # where the dipole's residual lies (per-configuration arrays for plots)
    left_where: dict  # where the held-out residual of the selected physics lies


@dataclass
class Findings:
    """What one diagnosis found, computed, before it is a document."""

    data: DiagnosisData  # with the tracker's error in its floor where it was estimated
    seed: int
    candidates: tuple[str, ...]
    not_applicable: dict[str, str]  # effect -> why the data cannot show it
    selection: Selection
    alone: dict[str, np.ndarray]  # each applicable effect's parameters, fitted alone on every configuration
    steps: list[dict]  # the selection's steps with their pose errors
    tracker_estimates: list[float]  # σ_t of each pass, where it was estimated
    tracker_plausible: bool | None  # the estimate against the survey's marker scatter
    floor_T: float
    rms_before_T: float  # held out: the point dipole
    rms_after_T: float  # held out: each fold's selected physics
    before: dict  # dipole-LM pose errors over every configuration
    after: dict  # LM on each fold's selected physics, held-out configurations
    left: LeftOver
    gap_where: dict  # where the dipole's residual lies
    left_where: dict  # where the held-out residual of the selected physics lies
    worst_sensors: list[int]  # the three sensors of the largest held-out residual, the worst first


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
        sel, d, estimates = select_estimating_tracker(d, base, usable, say)
    else:
        sel = select(d, base, usable, say)
    selected, current = sel.selected, sel.current
    steps = pose_errors_of_steps(sel.steps, d)
    floor = d.floor_rms()
    gap_where = where(base, d)

    say("refitting the selected effects on every configuration")
    final = fit(base, selected, d, allc).physics if selected else base
    after = pose_errors(current if selected else None, d)
    rms_before = cv_rms(bases, d)
    rms_after = cv_rms(current, d)
    r_raw = cv_residual(current, d)
    left = what_is_left(d, r_raw)
    note = noise_note(d, left)
    if note:
        d.notes.append(note)
    left_where = where_residual(r_raw, d)
    worst = np.argsort(left_where["per_sensor_rms_T"])[::-1][:3]
    alone = {e: fit(base, [e], d, allc).physics.params[e] for e in candidates if e not in skipped}
    found = Findings(d, seed, candidates, skipped, sel, alone, steps, estimates, plausible_against_survey(d),
                     floor, rms_before, rms_after, before, after, left, gap_where, left_where,
                     [int(i) for i in worst])
    return DiagnosisResult(diagnosis_document(found), final, d, before, after, gap_where, left_where)
