"""The diagnosis' files: diagnosis.json, physics.json, report.html (written atomically)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from pirnet.augmented import Physics
from pirnet.geometry import MagnetSpec, SensorArray

from calib.data.files import json_safe, write_json, write_text
from calib.diagnosis.engine import DiagnosisResult
from calib.diagnosis.report import render

PHYSICS_SCHEMA = "pirnet-physics/1"


class PhysicsFileError(Exception):
    """A physics.json that cannot be used (with this dataset); one line."""


def _fingerprint(array: SensorArray, magnet: MagnetSpec) -> dict:
    return {"positions_m": array.positions.tolist(),
            "rotations": None if array.rotations is None else array.rotations.tolist(),
            "grid_shape": list(array.grid_shape) if array.grid_shape else None,
            "magnet": {"shape": magnet.shape, "outer_diameter_m": magnet.outer_diameter_m,
                       "inner_diameter_m": magnet.inner_diameter_m, "length_m": magnet.length_m,
                       "count": magnet.count, "moment_Am2": magnet.nominal_moment_Am2}}


def physics_document(res: DiagnosisResult) -> dict:
    phys = res.physics
    ds = res.data.ds
    taken = ds.attrs.get("configs_taken")
    doc = {"schema": PHYSICS_SCHEMA, "dataset": ds.path,
           "fitted_on": "every configuration" if taken is None else f"configurations {list(taken)}",
           "fitted_on_configs": None if taken is None else [int(i) for i in taken],
           **phys.to_json(), "fingerprint": _fingerprint(ds.array, ds.magnet)}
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
            **reg, "meaning": "add to [tracker.body_to_magnet] of the bench config (body frame): the "
                              "magnet's real centre offset and magnetic axis found by the diagnosis"}
    return json_safe(doc)


def write_outputs(res: DiagnosisResult, out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"diagnosis": out / "diagnosis.json", "physics": out / "physics.json",
             "report": out / "report.html"}
    write_json(paths["diagnosis"], res.report)
    write_json(paths["physics"], physics_document(res))
    write_text(paths["report"], render(res))
    return paths


def fitted_on_configs(path: str | Path) -> list[int] | None:
    """The configurations of its run a physics.json was fitted on (None: every one)."""
    try:
        v = json.loads(Path(path).read_text()).get("fitted_on_configs")
    except (OSError, ValueError, AttributeError):
        return None
    return None if v is None else [int(i) for i in v]


def load_physics(path: str | Path, array: SensorArray, magnet: MagnetSpec) -> Physics:
    """physics.json → the augmented model; refuses a file fitted on another array or magnet."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise PhysicsFileError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PhysicsFileError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("schema") != PHYSICS_SCHEMA:
        raise PhysicsFileError(f"{path}: schema is {doc.get('schema') if isinstance(doc, dict) else None!r}, "
                               f"expected {PHYSICS_SCHEMA!r}")
    fp = doc.get("fingerprint", {})
    pos = np.asarray(fp.get("positions_m", []), float)
    if pos.shape != array.positions.shape or np.max(np.abs(pos - array.positions)) > 1e-6:
        raise PhysicsFileError(f"{path}: fitted on another sensor array ({pos.shape[0] if pos.ndim == 2 else '?'} "
                               f"sensors at other positions); diagnose this bench's data instead")
    m = fp.get("magnet", {})
    if m.get("shape") != magnet.shape or not np.isclose(m.get("moment_Am2", -1), magnet.nominal_moment_Am2,
                                                        rtol=1e-6):
        raise PhysicsFileError(f"{path}: fitted for another magnet ({m.get('shape')}, "
                               f"{m.get('moment_Am2')} A·m²); this dataset's is {magnet.shape}, "
                               f"{magnet.nominal_moment_Am2:.4g} A·m²")
    try:
        return Physics.from_json(doc, array, magnet)
    except (ValueError, KeyError) as e:
        raise PhysicsFileError(f"{path}: {e}") from None


__all__ = ["write_outputs", "load_physics", "fitted_on_configs", "PhysicsFileError"]
