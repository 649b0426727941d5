"""What a table is built from (:class:`Source`): a fine-tuned PIRNet checkpoint and/or a
diagnosed physics.json, resolved once, and the spec that rebuilds the same model in another
process (a Ray worker: :func:`model_spec`, :func:`model_from_spec`)."""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.data.files import sha256_file
from calib.learning.checkpoint import load_checkpoint
from calib.lut.grid import LUTError
from pirnet.augmented import Physics
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.pirnet_model import (
    CheckpointError,
    PIRNetModel,
    array_from_dict,
    array_to_dict,
    magnet_from_dict,
    magnet_to_dict,
)


def _torch_bytes(obj) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _physics_spec(p: Physics) -> dict:
    return {"physics": p.for_localization().to_json(), "array": array_to_dict(p.array),
            "magnet": magnet_to_dict(p.magnet)}


def _physics_from_spec(d: dict) -> Physics:
    return Physics.from_json(d["physics"], array_from_dict(d["array"]), magnet_from_dict(d["magnet"]))


def model_spec(model) -> dict:
    """A picklable description of a PIRNetModel or Physics that :func:`model_from_spec`
    rebuilds to the same numbers (its weights, scaling, base, dtype), with a fingerprint."""
    if isinstance(model, Physics):
        spec = {"kind": "physics", **_physics_spec(model)}
        blob = json.dumps(spec, sort_keys=True).encode()
    elif isinstance(model, PIRNetModel):
        net = model.net
        cfg = getattr(net, "cfg", None)
        if cfg is None:
            raise LUTError("this PIRNet model's network carries no configuration; build from its checkpoint")
        state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        base = model.base
        if isinstance(base, DipoleModel):
            base_spec = None
        elif isinstance(base, Physics):
            base_spec = _physics_spec(base)
        else:
            raise LUTError(f"a PIRNet model over a {type(base).__name__} base cannot be sent to workers")
        spec = {"kind": "pirnet", "array": array_to_dict(model.array), "moment": float(model.moment),
                "net_config": cfg.to_dict(), "scaling": model.scaling.to_dict(),
                "dtype": str(model.dtype).replace("torch.", ""), "base": base_spec,
                "state": _torch_bytes(state)}
        blob = json.dumps({k: v for k, v in spec.items() if k != "state"}, sort_keys=True).encode() + spec["state"]
    else:
        raise LUTError(f"cannot build a table of a {type(model).__name__}: give a PIRNet model or a physics")
    spec["fingerprint"] = hashlib.sha256(blob).hexdigest()
    return spec


def model_from_spec(spec: dict):
    if spec["kind"] == "physics":
        return _physics_from_spec(spec)
    import torch

    from pirnet.network import NetConfig, build
    from pirnet.scaling import Scaling

    net = build(NetConfig.from_dict(spec["net_config"]), "pirnet")
    net.load_state_dict(torch.load(io.BytesIO(spec["state"]), map_location="cpu", weights_only=True))
    base = None if spec["base"] is None else _physics_from_spec(spec["base"])
    return PIRNetModel(array_from_dict(spec["array"]), spec["moment"], net.eval(),
                       Scaling.from_dict(spec["scaling"]), base=base, dtype=getattr(torch, spec["dtype"]))


@dataclass
class Source:
    """What a table is built from: the model, its travelling spec, and provenance."""

    model: Any
    spec: dict
    kind: str  # "pirnet" or "physics"
    array: SensorArray
    magnet: MagnetSpec | None
    model_path: str = ""
    model_sha256: str = ""
    physics_path: str = ""
    physics_sha256: str = ""
    notes: list[str] = field(default_factory=list)
    # the diagnosed physics *with* its registration effects (magnet offset, magnetic axis),
    # stored in the table so that a query's poses are scored as the model was fitted
    registration: dict | None = None
    array_id: str = ""  # the array the model was fitted on, when its data named one
    workspace: Any = None  # pirnet.workspace.Workspace of a checkpoint (None: a physics has none)

    @property
    def base_label(self) -> str:
        if self.kind == "physics":
            return "the diagnosed physics"
        return "PIRNet on " + ("the diagnosed physics" if isinstance(self.model.base, Physics) else "the point dipole")


def physics_from_file(path: str | os.PathLike, array: SensorArray | None = None,
                      magnet: MagnetSpec | None = None):
    """A physics.json as the model of a table: for the array and magnet given, or (alone) for
    the sensors and magnet its fingerprint records. Returns the :class:`PhysicsTransfer`."""
    from calib.diagnosis.files import fingerprint_parts, read_physics, read_physics_document

    if array is None or magnet is None:
        array, magnet = fingerprint_parts(read_physics_document(path), path)
    return read_physics(path, array, magnet)


def resolve_source(model=None, physics=None, *, dtype: str = "float32") -> Source:
    """The model of a table from a checkpoint path (or PIRNetModel) and/or a physics.json path
    (or Physics). A checkpoint fine-tuned on a diagnosis carries its physics as its base; a
    ``physics`` given with it must be that one. ``physics`` alone: the diagnosed physics itself.
    A checkpoint is run with a ``dtype`` network (float32: ΔB rounded to ~1e-7 of itself)."""
    import torch

    if isinstance(model, Physics) and physics is None:  # a physics object given as the model
        model, physics = None, model
    if model is None and physics is None:
        raise LUTError("give a model (--model), a physics (--physics) or both")
    if model is None:
        if isinstance(physics, Physics):
            phys = physics.for_localization()
            return Source(phys, model_spec(phys), "physics", phys.array, phys.magnet)
        tr = physics_from_file(physics)
        phys = tr.physics.for_localization()
        return Source(phys, model_spec(phys), "physics", phys.array, phys.magnet, physics_path=str(physics),
                      physics_sha256=sha256_file(physics), notes=list(tr.notes), registration=tr.physics.to_json())
    if isinstance(model, PIRNetModel):
        if physics is not None:
            raise LUTError("a PIRNet model object carries its base already; give physics only with a checkpoint path")
        return Source(model, model_spec(model), "pirnet", model.array, None)
    ck = load_checkpoint(model)
    if ck.kind != "pirnet":
        raise CheckpointError(f"{model}: a {ck.kind} model is not a forward model; the table needs a PIRNet")
    if getattr(ck, "shared_prior", None) is not None:
        raise CheckpointError(f"{model}: a shared prior for a range of magnets; fine-tune it for one magnet "
                              "(calib finetune) and build that checkpoint's table")
    notes: list[str] = []
    kw = {"dtype": getattr(torch, dtype)}
    ph_path = ph_sha = ""
    if physics is not None:
        stored = ck.meta.get("physics")
        if not stored:
            raise LUTError(f"{model} was fine-tuned on the point dipole (it stores no physics); --physics {physics} "
                           "would add its correction to another base: leave --physics out")
        tr = physics_from_file(physics, ck.array, ck.magnet)
        given = tr.physics.for_localization()
        ref = Physics.from_json(stored, ck.array, ck.magnet).for_localization()
        same = set(given.params) == set(ref.params) and all(
            np.allclose(given.params[k], ref.params[k], rtol=1e-9, atol=0.0) for k in ref.params)
        if not same:
            raise LUTError(f"{physics} is not the physics {model} was fine-tuned on ({', '.join(ref.effects) or 'none'}); "
                           "leave --physics out to use the checkpoint's own")
        notes += tr.notes
        ph_path, ph_sha = str(physics), sha256_file(physics)
    pm = PIRNetModel.from_checkpoint(ck, **kw)
    return Source(pm, model_spec(pm), "pirnet", ck.array, ck.magnet, model_path=str(model),
                  model_sha256=sha256_file(model), physics_path=ph_path, physics_sha256=ph_sha, notes=notes,
                  registration=ck.meta.get("physics") or None, array_id=ck.meta.get("array_id") or "",
                  workspace=ck.workspace)


# --------------------------------------------------------------------------------------
# the table file
