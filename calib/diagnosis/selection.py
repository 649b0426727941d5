"""Which effects: how the catalog's effects overlap, each one alone, and the greedy forward
selection (:func:`select`).

Effects whose Jacobians span (nearly) the same directions on this data (largest canonical
correlation ≥ :data:`CONFOUND_CORR`) are confounded; :data:`SEPARATE` says, for the pairs
known to be, which measurement would tell them apart (:func:`separation_hint`). The
selection: at each step every remaining effect is refitted jointly with those selected and
scored (:func:`calib.diagnosis.significance.score`); the one with the largest held-out χ²
decrease is taken — or, among significant effects confounded with it that do ≥
:data:`PARSIMONY` as well, the one with the fewest parameters. It stops when nothing is
significant, the held-out residual reaches the floor (within :data:`AT_FLOOR`) or after
:data:`MAX_STEPS` steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.diagnosis.data import DiagnosisData
from calib.diagnosis.fit import column_space, max_canonical_correlation
from calib.diagnosis.significance import Score, cv_rms, score
from pirnet.augmented import Physics

CONFOUND_CORR = 0.98
PARSIMONY = 0.9
MAX_STEPS = 8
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
class Selection:
    corr: dict
    confounded: dict
    single: dict
    selected: list
    current: list
    steps: list


def select(d: DiagnosisData, base: Physics, usable: list[str], say, at_floor: bool = True) -> Selection:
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
        steps.append({"physics": current,  # pose errors by where.pose_errors_of_steps, once selection is done

            "step": step + 1, "added": choice.name,
            "chosen_over": [s.name for s in group if s is not choice],
            "t": choice.t, "p": choice.p, "explained_fraction": choice.explained,
            "heldout_rms_before_T": choice.rms_before_T, "heldout_rms_after_T": choice.rms_after_T,
            "candidates": {s.name: {"t": s.t, "p": s.p, "explained_fraction": s.explained,
                                    "heldout_rms_after_T": s.rms_after_T,
                                    "significant": s.significant} for s in scores.values()},
        })

    return Selection(corr, confounded, single, selected, current, steps)
