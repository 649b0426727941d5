"""`calib register from-diagnosis`: the registration errors a diagnosis found, applied to
the bench file.

``calib diagnose`` fits, among its effects, three that are registrations (docs/diagnosis.md):

* ``magnet_offset`` — the magnetic centre is ``d`` further in the tracked body than
  ``[tracker.body_to_magnet] offset_m`` puts it: the new offset is ``offset + d`` (with the
  roll unknown only the part along the axis is fitted: ``offset + d·axis``);
* ``magnetization_tilt`` — the magnetic axis in the body frame is ``n = (a, b, 1)/|·|``:
  it replaces ``[tracker.body_to_magnet] axis``;
* ``array_pose`` — the sensors sit at ``E(p)`` in the frame the ground truth was recorded in,
  ``E = (τ, ω)``: the array frame the tracker registration gives is ``E`` off the array's,
  and the new ``[tracker.tracker_to_array]`` is ``E⁻¹ @ tracker_to_array``.

A correction is relative to the registration the data were collected with, so it is applied
only to that registration: the dataset records its bench's registration (root attribute
``registration``, copied into physics.json), and a bench file whose tracker registration or
magnet in the body differs is refused (the robot's registration only aims the arm: it may
have been measured again since). A physics file from older data, without the record, is applied with a warning.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from calib.config.bench import BenchConfig, registration_values
from calib.data.files import sha256_file
from calib.diagnosis.files import read_physics_document
from calib.register import RegistrationError
from calib.register.outcome import Outcome, body_magnet_outcome, tracker_array_outcome
from pirnet.pose import rotvec_to_matrix
from pirnet.rigid import Transform

#: a recorded registration this close to the bench file's is the same (values written to 10
#: significant digits read back within this)
SAME_VALUE = 1e-9
#: the registrations the recorded poses went through (the robot's is not one of them)
LABEL_KEYS = ("tracker_to_array", "magnet_offset_body_m", "magnet_axis_body")


def _vector(doc: dict, key: str, n: int, path: Path) -> np.ndarray:
    try:
        v = np.asarray(doc["params"][key], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise RegistrationError(f"{path}: params.{key}: not numbers") from None
    if v.size not in ((1, 3) if key == "magnet_offset" else (n,)) or not np.all(np.isfinite(v)):
        raise RegistrationError(f"{path}: params.{key}: {v.size} values, not a {key}")
    return v


def _check_same_bench(doc: dict, cfg: BenchConfig, path: Path, bench: str, notes: list[str]) -> None:
    for key, have in (("array_id", cfg.array_id), ("magnet_id", cfg.magnet_id)):
        if doc.get(key) and doc[key] != have:
            raise RegistrationError(f"{path} was diagnosed on {key} {doc[key]!r}, the bench file {bench} has "
                                    f"{have!r}: its corrections belong to another array or magnet; nothing written")
    rec = doc.get("registration")
    if not isinstance(rec, dict):
        notes.append(f"{path} does not record the registration its data were collected with (data from before "
                     f"this check, or imported): make sure it was collected with {bench} as it is now")
        return
    now = registration_values(cfg)
    for key in LABEL_KEYS:  # the robot's registration only aims the arm: it may have changed since
        v = now[key]
        old = np.asarray(rec.get(key, np.nan), dtype=float)
        if old.shape != np.shape(v) or not np.allclose(old, v, rtol=0.0, atol=SAME_VALUE):
            raise RegistrationError(
                f"{path} was diagnosed on data collected with another registration ({key} differs from "
                f"{bench}'s): its corrections apply to that one; collect again with {bench} and diagnose that, "
                "or give --bench the file the data were collected with; nothing written")


def from_diagnosis(cfg: BenchConfig, physics: Path, *, bench: str) -> tuple[list[Outcome], list[str]]:
    """The outcomes (``body_magnet``, ``tracker_array``) of the registration effects of the
    physics file, and notes; RegistrationError when it has none or is not this bench's."""
    doc = read_physics_document(physics, RegistrationError, said=f"physics file {physics}")
    notes: list[str] = []
    _check_same_bench(doc, cfg, physics, bench, notes)
    params = doc["params"]
    reg = cfg.registration
    record = {"physics": str(physics), "physics_sha256": sha256_file(physics),
              "dataset": doc.get("dataset"), "dataset_sha256": doc.get("dataset_sha256"),
              "effects": [e for e in ("magnet_offset", "magnetization_tilt", "array_pose") if e in params]}
    outcomes = []
    if "magnet_offset" in params or "magnetization_tilt" in params:
        offset, axis = reg.magnet_offset_body_m.copy(), reg.magnet_axis_body.copy()
        if "magnet_offset" in params:
            d = _vector(doc, "magnet_offset", 3, physics)
            offset = offset + (d if d.size == 3 else d[0] * reg.magnet_axis_body)
            if d.size == 1:
                notes.append("the data give no body roll: only the offset along the axis was fitted")
        if "magnetization_tilt" in params:
            a, b = _vector(doc, "magnetization_tilt", 2, physics)
            axis = np.array([a, b, 1.0]) / math.sqrt(1.0 + a * a + b * b)
        outcomes.append(body_magnet_outcome(cfg, offset, axis, "diagnosis", dict(record)))
    if "array_pose" in params:
        v = _vector(doc, "array_pose", 6, physics)
        E = Transform(rotvec_to_matrix(v[3:]), v[:3])
        new = E.inverse() @ reg.tracker_to_array
        outcomes.append(tracker_array_outcome(cfg, new, "diagnosis (array_pose)", dict(record)))
    if "sensor_position" in params:
        notes.append("sensor_position (each sensor's own place) stays in the physics file: it corrects the "
                     "array's survey, not a registration")
    if not outcomes:
        raise RegistrationError(f"{physics}: the diagnosis selected none of magnet_offset, magnetization_tilt, "
                                "array_pose: no registration to correct; nothing written")
    notes.append(f"the physics file's {', '.join(record['effects'])} are now in the bench file: diagnose data "
                 "collected with the new file before using a physics file with --physics again")
    return outcomes, notes

