"""diagnosis.json: the document of a diagnosis, schema ``pirnet-diagnosis/1`` (docs/outputs.md),
and the one place its keys are written.

:func:`diagnosis_document` makes it from what the engine found
(:class:`calib.diagnosis.engine.Findings`); a joint diagnosis of several runs adds its per-run
table and survey comparison (:func:`add_runs`), and ``calib diagnose`` the files that shaped it
(:func:`add_provenance`). report.html and the printed table show this document's fields,
never recomputed (:mod:`calib.diagnosis.report`, :mod:`calib.diagnosis.text`).
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

import numpy as np

from calib.data.files import sha256_file
from calib.diagnosis.selection import CONFOUND_CORR, separation_hint
from calib.diagnosis.significance import MIN_EXPLAINED, P_SIGNIFICANT
from calib.diagnosis.verdict import UNEXPLAINED_RATIO
from calib.diagnosis.where import stats
from pirnet.augmented import REGISTRATION_EFFECTS

if TYPE_CHECKING:
    from calib.diagnosis.engine import Findings

SCHEMA = "pirnet-diagnosis/1"

#: the one word for each effect of the report (``effects[i]["verdict"]``), which the printed
#: table and report.html both show: "selected" by the greedy selection (significant at its
#: step, with the effects selected before it — it may not be significant alone); else
#: "significant" alone but not selected (confounded with, or explained by, the selected
#: effects); else "not significant"; "not applicable" where the data cannot show it
VERDICTS = ("selected", "significant", "not significant", "not applicable")

#: ``tracker_sigma_m.about``: where the tracker's error came from, by its source
TRACKER_ABOUT = {"file": "the file's /configs/pose_std, per configuration (value: null)",
                 "option": "calib diagnose --tracker-sigma-mm", "bench": "the bench file's [tracker] sigma_m",
                 "estimated": "maximum likelihood from the held-out residual after the selected "
                              "effects (docs/diagnosis.md)"}


def verdict(applicable: bool, selected: bool, significant: bool) -> str:
    """The word of :data:`VERDICTS` for an effect."""
    if not applicable:
        return "not applicable"
    if selected:
        return "selected"
    return "significant" if significant else "not significant"


def _params_summary(effect: str, x: np.ndarray) -> dict | list:
    x = np.asarray(x, float)
    if effect in ("sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position"):
        v = x.reshape(-1, 3)
        return {"rms": float(np.sqrt(np.mean(v**2))), "max_abs": float(np.abs(v).max()),
                "values": v.tolist()}
    return x.tolist()


def _effects(f: Findings) -> list[dict]:
    """``effects``: one row per candidate effect, in the candidates' order."""
    sel = f.selection
    selected, skipped, rms_before = sel.selected, f.not_applicable, f.rms_before_T
    at_step = {st["added"]: st["p"] for st in sel.steps}
    out = []
    for e in f.candidates:
        if e in skipped:
            out.append({"name": e, "applicable": False, "why_not": skipped[e],
                        "verdict": verdict(False, False, False), "selected": False,
                        "selected_at_step": None, "p_at_selection": None, "significant": False,
                        "explained_fraction": 0.0,
                        "heldout_rms_before_T": rms_before, "heldout_rms_after_T": rms_before,
                        "params": None, "confounded_with": []})
            continue
        s = sel.single[e]
        out.append({
            "name": e, "applicable": True, "verdict": verdict(True, e in selected, s.significant),
            "selected_at_step": selected.index(e) + 1 if e in selected else None,
            "p_at_selection": at_step.get(e),
            "significant": s.significant, "t": s.t, "p": s.p,
            "n_params": s.n_params, "explained_fraction": s.explained,
            "heldout_rms_before_T": s.rms_before_T, "heldout_rms_after_T": s.rms_after_T,
            "params": _params_summary(e, f.alone[e]),
            "confounded_with": sel.confounded[e],
            "separate_by": {o: separation_hint(e, o) for o in sel.confounded[e]},
            "consistent_with_background_noise": s.background_consistent,
            "selected": e in selected,
        })
    return out


def diagnosis_document(f: Findings) -> dict:
    """diagnosis.json's document of one diagnosis (the result's ``report``)."""
    d, left = f.data, f.left
    ds = d.ds
    selected = f.selection.selected
    floor, rms_before, rms_after = f.floor_T, f.rms_before_T, f.rms_after_T
    pooled, regions, lw = left.pooled, left.regions, f.left_where
    part_noise, part_pose = pooled["floor_parts_T"]["sensor_noise"], pooled["floor_parts_T"]["tracker_pose"]
    labels = ds.array.sensor_names
    worst = f.worst_sensors
    return {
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
            "estimates": f.tracker_estimates,
            # the per-axis scatter of one surveyed marker (the file's repeated sensor surveys): an
            # upper bound on a rigid body's error, not a measurement of it
            "survey_marker_sigma_m": d.marker_sigma_m,
            "plausible_against_survey": f.tracker_plausible,
            "about": TRACKER_ABOUT[d.tracker_source],
        },
        "selected": selected,
        "steps": f.steps,
        "effects": _effects(f),
        "not_applicable": f.not_applicable,
        "final": {
            "heldout_rms_before_T": rms_before, "heldout_rms_after_T": rms_after,
            "pose_error_before_mm": stats(f.before["pos_mm"]), "pose_error_after_mm": stats(f.after["pos_mm"]),
            "orientation_error_before_deg": stats(f.before["ori_deg"]),
            "orientation_error_after_deg": stats(f.after["ori_deg"]),
            "registration_corrected": [e for e in selected if e in REGISTRATION_EFFECTS],
        },
        "unexplained": {
            "significant": left.significant, "status": left.status, "pooled_significant": pooled["significant"],
            "ratio_to_floor": pooled["ratio"], "t": left.t, "p": pooled["p"],
            "chi2_per_reading": pooled["chi2_per_reading"],
            "regions": regions,
            "region_test": {"family": len(regions), "correction": "holm", "level": P_SIGNIFICANT,
                            "ratio_above": UNEXPLAINED_RATIO},
            # the held-out residual's mean square, split into what the floor explains (the
            # sensor noise, the tracker) and the excess over it
            "attributed_T": {"sensor_noise": part_noise, "tracker_pose": part_pose,
                             "excess": float(math.sqrt(max(rms_after**2 - floor**2, 0.0)))},
            "where": {"worst_sensors": worst,
                      "worst_sensor_labels": [labels[i] for i in worst],
                      "per_sensor_rms_T": lw["per_sensor_rms_T"],
                      "per_axis_rms_T": lw["per_axis_rms_T"],
                      "by_height": lw["by_height"],
                      "by_field": lw["by_field"]},
        },
        "where": {k: v for k, v in f.gap_where.items() if not k.startswith("per_config")},
        "confounding": {f"{a}~{b}": v for (a, b), v in f.selection.corr.items() if v >= 0.5},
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
                   "folds": len(d.folds), "seed": f.seed},
    }


def add_runs(rep: dict, names: list[str], runs: list[dict], surveys: list[dict], frames: dict) -> None:
    """A joint diagnosis' keys, into its document ``rep``: the runs' files (``names``) and their
    hashes, the per-run table ``runs`` (:func:`calib.diagnosis.runs.per_run_table`), each run's
    survey against run 1's and what its numbers mean (:func:`calib.diagnosis.runs.survey_comparison`),
    and how it was validated."""
    rep["dataset"] = names
    rep["dataset_sha256"] = [sha256_file(n) if os.path.isfile(n) else None for n in names]
    rep["n_runs"] = len(names)
    rep["runs"] = runs
    rep["survey_vs_run_1"], rep["survey_frames"] = surveys, frames
    rep["method"]["folds"] = f"leave one run out ({len(names)} runs)"
    rep["method"]["runs"] = ("joint fit, one set of parameters for every run; each run on its own surveyed "
                             "array; geometry effects are corrections to each run's survey")


def add_provenance(rep: dict, **files) -> None:
    """The files that shaped a diagnosis (``subset=``, ``bench=``: a path, or None where not
    given), into its document ``rep``: ``<role>_file`` and ``<role>_sha256`` for each given."""
    for role, path in files.items():
        if path is not None:
            rep[f"{role}_file"], rep[f"{role}_sha256"] = os.fspath(path), sha256_file(path)
