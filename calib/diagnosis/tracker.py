"""The tracker's error where the file does not declare it: estimated in passes of the selection
(:func:`select_estimating_tracker`) and judged against the file's repeated sensor surveys
(:func:`plausible_against_survey`).

The first pass selects without a tracker term; then σ_t is estimated from the held-out
residual of the selected physics (:func:`calib.diagnosis.data.estimate_tracker_sigma`) and the
selection is run again with it, until σ_t settles (within :data:`TRACKER_SETTLED`, at most
:data:`TRACKER_PASSES` passes; docs/diagnosis.md). One surveyed marker's scatter bounds a rigid
body's error: an estimate above :data:`MARKER_PLAUSIBLE` times it is implausible, and a note
says so.
"""

from __future__ import annotations

from calib.diagnosis.data import DiagnosisData, estimate_tracker_sigma
from calib.diagnosis.selection import Selection, select
from calib.diagnosis.significance import cv_residual
from pirnet.augmented import Physics

TRACKER_PASSES = 4  # selections while the tracker's error is estimated
TRACKER_SETTLED = 0.1  # relative change of the estimate at which it has settled
#: an estimated tracker error above this many times the per-axis scatter of one surveyed
#: marker (the file's repeated sensor surveys) is implausible: a note says so
MARKER_PLAUSIBLE = 3.0


def select_estimating_tracker(d: DiagnosisData, base: Physics, usable: list[str],
                              say) -> tuple[Selection, DiagnosisData, list[float]]:
    """The selection (:func:`calib.diagnosis.selection.select`) with the tracker's error
    estimated in passes; returns it, the data with the settled estimate in its floor (the
    notes on it added) and the estimates of the passes."""
    estimates: list[float] = []
    # the first pass without a tracker term; then σ_t from the held-out residual of the
    # selected physics, and the selection again with it, until σ_t settles
    for _ in range(TRACKER_PASSES):
        sel = select(d, base, usable, say, at_floor=False)
        s_t = estimate_tracker_sigma(cv_residual(sel.current, d), d)
        estimates.append(s_t)
        if d.tracker_sigma_m is not None and abs(s_t - d.tracker_sigma_m) <= TRACKER_SETTLED * d.tracker_sigma_m:
            break
        say(f"tracker error estimated: {s_t * 1e3:.3f} mm")
        d = d.with_tracker_sigma(s_t)
    else:
        sel = select(d, base, usable, say, at_floor=False)
    d.notes.append(f"no pose_std: the tracker's position error is estimated from the data, "
                   f"{d.tracker_sigma_m * 1e3:.3g} mm per axis (passes: "
                   f"{', '.join(f'{x * 1e3:.3g}' for x in estimates)} mm)")
    if d.marker_sigma_m is not None and d.tracker_sigma_m > MARKER_PLAUSIBLE * d.marker_sigma_m:
        d.notes.append(f"the estimated tracker error, {d.tracker_sigma_m * 1e3:.3g} mm per axis, is "
                       f"{d.tracker_sigma_m / d.marker_sigma_m:.2g}× the scatter of one surveyed marker "
                       f"({d.marker_sigma_m * 1e3:.3g} mm per axis, from the file's repeated sensor surveys), "
                       "which bounds a rigid body's error: it has likely absorbed something else (an "
                       "unmodelled effect near the sensors, or sensor noise above the assumed)")
    return sel, d, estimates


def plausible_against_survey(d: DiagnosisData) -> bool | None:
    """Is an estimated tracker error within :data:`MARKER_PLAUSIBLE` × the scatter of one
    surveyed marker? None where it was not estimated or the file has no repeated surveys."""
    if d.marker_sigma_m is None or d.tracker_source != "estimated":
        return None
    return bool(d.tracker_sigma_m <= MARKER_PLAUSIBLE * d.marker_sigma_m)
