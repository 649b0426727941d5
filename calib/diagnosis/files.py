"""The diagnosis' files: diagnosis.json, physics.json, report.html (written atomically)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.data.dataset import Dataset
from calib.data.files import json_safe, json_text, read_json_document, sha256_file, write_text
from calib.diagnosis.engine import DiagnosisResult
from calib.diagnosis.report import render
from calib.errors import CalibError
from pirnet.augmented import EFFECT_KINDS, Physics, survey_effects
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.survey import SurveyMismatch, compare_surveys

PHYSICS_SCHEMA = "pirnet-physics/1"


class PhysicsFileError(CalibError):
    """A physics.json that cannot be used (with this dataset); one line."""


def _fingerprint(array: SensorArray, magnet: MagnetSpec) -> dict:
    return {"positions_m": array.positions.tolist(),
            "rotations": None if array.rotations is None else array.rotations.tolist(),
            "grid_shape": list(array.grid_shape) if array.grid_shape else None,
            "magnet": magnet_fingerprint(magnet)}


def magnet_fingerprint(magnet: MagnetSpec) -> dict:
    return {"shape": magnet.shape, "outer_diameter_m": magnet.outer_diameter_m,
            "inner_diameter_m": magnet.inner_diameter_m, "length_m": magnet.length_m,
            "count": magnet.count, "moment_Am2": magnet.nominal_moment_Am2}


def physics_document(res: DiagnosisResult) -> dict:
    doc = physics_file_document(res.physics, res.data.ds)
    if res.report.get("runs"):  # several runs fitted jointly; the survey above is the first run's
        doc["fitted_on"] = f"every configuration of {len(res.report['runs'])} runs"
        doc["fitted_on_runs"] = [r["dataset"] for r in res.report["runs"]]
        doc["fitted_on_runs_sha256"] = [r.get("dataset_sha256") for r in res.report["runs"]]
    return doc


def physics_file_document(phys: Physics, ds: Dataset) -> dict:
    """physics.json of ``phys`` fitted on ``ds``: the effects and what is needed to apply them
    to another run (the hardware's ids, the survey, each effect's kind — "Physics across
    runs" in docs/diagnosis.md)."""
    taken = ds.attrs.get("configs_taken")
    doc = {"schema": PHYSICS_SCHEMA, "dataset": ds.path,
           "fitted_on": "every configuration" if taken is None else f"configurations {list(taken)}",
           "fitted_on_configs": None if taken is None else [int(i) for i in taken],
           **phys.to_json(), "fingerprint": _fingerprint(ds.array, ds.magnet),
           "array_id": identifier(ds.attrs.get("array_id")), "magnet_id": identifier(ds.attrs.get("magnet_id")),
           "n_sensors": ds.array.n, "effect_kinds": {e: EFFECT_KINDS[e] for e in phys.effects},
           "dataset_sha256": sha256_file(ds.path) if ds.path and os.path.isfile(ds.path) else None,
           # the registration the data were recorded with (calib register from-diagnosis checks it)
           "registration": _recorded_registration(ds)}
    reg = {}
    if "magnet_offset" in phys.params:
        d = phys.params["magnet_offset"]
        reg["offset_m"] = d.tolist() if d.size == 3 else None
        if d.size == 1:
            reg["offset_along_axis_m"] = float(d[0])
    if "magnetization_tilt" in phys.params:
        a, b = phys.params["magnetization_tilt"]
        n = np.array([a, b, 1.0]) / math.sqrt(1 + a * a + b * b)
        reg["axis"] = n.tolist()
        reg["tilt_deg"] = math.degrees(math.acos(n[2]))
    if reg:
        doc["tracker_body_to_magnet_correction"] = {
            **reg, "meaning": "the magnet's real centre and magnetic axis in the tracked body's frame, "
                              "found by the diagnosis: offset_m adds to [tracker.body_to_magnet] offset_m, "
                              "axis replaces its axis; calib register from-diagnosis applies both"}
    return json_safe(doc)


def _recorded_registration(ds: Dataset) -> dict | None:
    try:
        v = json.loads(ds.attrs.get("registration") or "null")
    except (TypeError, ValueError):
        return None
    return v if isinstance(v, dict) else None


#: the files ``calib diagnose`` writes into its ``--out`` folder (the figures are in report.html)
OUTPUTS = {"diagnosis": "diagnosis.json", "physics": "physics.json", "report": "report.html"}
OUTPUT_FILES = tuple(OUTPUTS.values())


def write_outputs(res: DiagnosisResult, out: Path, *, overwrite: bool = True) -> dict[str, Path]:
    """Write diagnosis.json, physics.json and report.html into ``out`` (made if missing), each
    atomically; without ``overwrite`` an existing one is never replaced (OutputError)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / name for k, name in OUTPUTS.items()}
    docs = {"diagnosis": json_text(res.report), "physics": json_text(physics_document(res)),
            "report": render(res)}  # everything rendered before the first file is published
    for k, p in paths.items():
        write_text(p, docs[k], overwrite=overwrite)
    return paths


def fitted_on_configs(path: str | Path) -> list[int] | None:
    """The configurations of its run a physics.json was fitted on (None: every one)."""
    try:
        v = json.loads(Path(path).read_text()).get("fitted_on_configs")
    except (OSError, ValueError, AttributeError):
        return None
    return None if v is None else [int(i) for i in v]


def fitted_on_file(path: str | Path, data: str | Path) -> bool:
    """Whether the physics.json at ``path`` was fitted on the dataset file ``data`` (its
    configurations then are not held out from it); True where it cannot be told."""
    try:
        doc = json.loads(Path(path).read_text())
        sha, fitted = doc.get("dataset_sha256"), doc.get("dataset")
        runs = doc.get("fitted_on_runs")
        if runs:  # fitted jointly on several runs: any of them may be ``data``
            return any(not (isinstance(r, str) and os.path.isfile(r) and not os.path.samefile(r, data))
                       for r in runs)
        if sha:
            return sha == sha256_file(data)
        return not (fitted and os.path.isfile(fitted) and not os.path.samefile(fitted, data))
    except (OSError, ValueError, AttributeError):
        return True


@dataclass
class PhysicsTransfer:
    """A physics.json read for one dataset: the physics rebuilt on that dataset's array and
    magnet from the effects that apply to it, and one-line notes on what did not."""

    physics: Physics
    notes: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)  # effects of the file not applied here


def identifier(v) -> str | None:
    """An array_id / magnet_id attribute as a string; None when absent or blank."""
    return None if v is None or str(v).strip() == "" else str(v)


def _names(effects) -> str:
    return ", ".join(effects)


def _magnet_summary(m: dict) -> str:
    moment = m.get("moment_Am2")
    return f"{m.get('shape')}, {moment:.4g} A·m²" if isinstance(moment, (int, float)) else f"{m.get('shape')}"


def same_magnet(m: dict, magnet: MagnetSpec) -> bool:
    """Is ``magnet`` the one of fingerprint ``m`` (shape, count, sizes and moment to 1e-6)?"""
    here = magnet_fingerprint(magnet)
    if m.get("shape") != here["shape"] or m.get("count") != here["count"]:
        return False
    return all(isinstance(m.get(k), (int, float)) and np.isclose(m[k], here[k], rtol=1e-6, atol=0.0)
               for k in ("outer_diameter_m", "inner_diameter_m", "length_m", "moment_Am2"))


def read_physics_document(path: str | Path, error: type[Exception] = PhysicsFileError, said: str = "") -> dict:
    """The JSON document of a physics.json (the one reader of the format: :func:`read_physics`,
    tables and ``calib register from-diagnosis`` take it from here); ``error`` (one line) when
    it is missing, not JSON, of another schema or without its params (naming it as ``said``,
    default its path)."""
    doc = read_json_document(path, PHYSICS_SCHEMA, error, said=said)
    if not isinstance(doc.get("params"), dict):
        raise error(f"{path}: no params: not a physics file of calib diagnose")
    return doc


def fingerprint_parts(doc: dict, path: str | Path) -> tuple[SensorArray, MagnetSpec]:
    """The sensors and magnet a physics document's fingerprint records (for a table built from
    the file alone); :class:`PhysicsFileError` when it does not describe them."""
    fp = doc.get("fingerprint")
    try:
        m = fp["magnet"]
        array = SensorArray(np.asarray(fp["positions_m"], float),
                            None if fp.get("rotations") is None else np.asarray(fp["rotations"], float),
                            None if fp.get("grid_shape") is None else tuple(fp["grid_shape"]),
                            full_scale_T=doc.get("full_scale_T"))
        magnet = MagnetSpec(m["shape"], float(m["outer_diameter_m"]), float(m["inner_diameter_m"]),
                            float(m["length_m"]), int(m["count"]), grade=None, moment_Am2=float(m["moment_Am2"]))
    except (KeyError, TypeError, ValueError) as e:
        raise PhysicsFileError(f"{path}: its fingerprint does not describe the sensors and magnet "
                               f"({type(e).__name__}: {e}); give --model too") from None
    return array, magnet


def read_physics(path: str | Path, array: SensorArray, magnet: MagnetSpec, *, array_id: str | None = None,
                 magnet_id: str | None = None, background_reading: np.ndarray | None = None,
                 max_survey_move_m: float | None = None) -> PhysicsTransfer:
    """physics.json → the augmented model of the run whose ``array`` (its survey), ``magnet``
    and ids are given. The rules ("Physics across runs" in docs/diagnosis.md): another array
    — other sensor count, other array id, or, where a file names no array id, sensors moved
    further than a re-survey moves them — is refused; intrinsic effects carry by sensor index;
    geometry and environment effects are kept on the same survey and dropped, with a note, on
    another; magnet effects are dropped with a note for another magnet (refused when nothing
    else is left). ``background_reading`` (this run's, N×3) replaces the fitted run's. The
    survey rule is :func:`pirnet.survey.compare_surveys` (``max_survey_move_m``: its tolerance),
    the one checkpoints and tables follow too."""
    path = Path(path)
    doc = read_physics_document(path)
    fp = doc.get("fingerprint") if isinstance(doc.get("fingerprint"), dict) else {}
    pos = np.asarray(fp.get("positions_m", []), float)
    n_file = int(doc.get("n_sensors", pos.shape[0] if pos.ndim == 2 else 0))
    if n_file == array.n and pos.shape != array.positions.shape:
        raise PhysicsFileError(f"{path}: records no survey of its {n_file} sensors (fingerprint.positions_m), so "
                               "it cannot be matched to this dataset's array; diagnose this bench's data instead")
    if n_file != array.n:
        raise PhysicsFileError(f"{path}: fitted on another sensor array ({n_file} sensors, this dataset has "
                               f"{array.n}); diagnose this bench's data instead")
    id_file, id_here = identifier(doc.get("array_id")), identifier(array_id)
    params = dict(doc.get("params") or {})
    notes, dropped = [], []
    try:
        change, more = compare_surveys(path.name, pos, fp.get("rotations"), array, what="this dataset",
                                       id_old=id_file, id_new=id_here, max_move_m=max_survey_move_m)
    except SurveyMismatch as e:
        raise PhysicsFileError(f"{path}: fitted on another sensor array ({e.detail}); diagnose this bench's "
                               "data instead") from None
    if not change.same:
        survey = survey_effects(params)
        kept = [e for e in params if EFFECT_KINDS.get(e) == "intrinsic"]
        if survey:
            dropped += survey
            notes.append(f"{path.name}: {_names(survey)} not applied: fitted on another survey of this array "
                         f"({change.describe()}), which this file's own survey replaces"
                         + (f"; {_names(kept)} carried by sensor index" if kept else ""))
        notes += more
    m = fp.get("magnet") if isinstance(fp.get("magnet"), dict) else {}
    mid_file, mid_here = identifier(doc.get("magnet_id")), identifier(magnet_id)
    other_id = bool(mid_file and mid_here and mid_file != mid_here)
    if other_id or not same_magnet(m, magnet):
        mag = [e for e in params if EFFECT_KINDS.get(e) == "magnet"]
        which = (f"magnet {mid_file!r}" if mid_file else "magnet") + f" ({_magnet_summary(m)})"
        this = (f"{mid_here!r}" if mid_here else "another") + f" ({magnet.shape}, {magnet.nominal_moment_Am2:.4g} A·m²)"
        if mag and len(mag) == len([e for e in params if e not in dropped]):
            raise PhysicsFileError(f"{path}: fitted for another magnet: its effects ({_names(mag)}) are of "
                                   f"{which}, this dataset's is {this}; diagnose this magnet's data instead")
        if mag:
            dropped += mag
            notes.append(f"{path.name}: {_names(mag)} not applied: fitted for {which}, this dataset's is {this}")
    doc = {**doc, "params": {k: v for k, v in params.items() if k not in dropped}}
    try:
        phys = Physics.from_json(doc, array, magnet)
    except (ValueError, KeyError) as e:
        raise PhysicsFileError(f"{path}: {e}") from None
    if background_reading is not None and "saturation" in phys.params:
        phys.background_reading = np.asarray(background_reading, dtype=np.float64)
    return PhysicsTransfer(phys, notes, dropped)


def physics_for_dataset(path: str | Path, ds: Dataset, max_survey_move_m: float | None = None) -> PhysicsTransfer:
    """:func:`read_physics` for ``ds``: its array, magnet, ids and background capture."""
    return read_physics(path, ds.array, ds.magnet, array_id=ds.attrs.get("array_id"),
                        magnet_id=ds.attrs.get("magnet_id"), background_reading=ds.background_mean(),
                        max_survey_move_m=max_survey_move_m)


def load_physics(path: str | Path, array: SensorArray, magnet: MagnetSpec, **ids) -> Physics:
    """The physics of :func:`read_physics` alone (its notes dropped: use that, or
    :func:`physics_for_dataset`, to tell the user)."""
    return read_physics(path, array, magnet, **ids).physics


__all__ = ["OUTPUT_FILES", "write_outputs", "load_physics", "read_physics", "physics_for_dataset",
           "physics_file_document", "fitted_on_configs", "fitted_on_file", "PhysicsFileError", "PhysicsTransfer"]
