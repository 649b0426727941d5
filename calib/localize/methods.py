"""The localization methods (``--method``): each built from the files the user gave and
checked against the dataset (:func:`build_method`), then solved through one call
(:meth:`Method.solve`)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from calib.data.dataset import Dataset
from calib.data.files import LUT_KIND, require_kind
from calib.errors import CalibError
from calib.lut.table_file import read_table
from calib.messages import one_line
from pirnet import lm
from pirnet.forward import DipoleModel, ForwardModel
from pirnet.workspace import outside_note

METHODS = {"lm": "dipole LM", "physics": "physics LM", "loop": "PIRNet-in-the-Loop",
           "lut": "PIRNet-LUT", "resnet": "data-driven ResNet"}
NEEDS = {"physics": "--physics", "loop": "--model", "lut": "--lut", "resnet": "--resnet"}

class MethodError(CalibError, ValueError):
    """A method asked for without what it needs, or given what does not fit the data."""


@dataclass
class Method:
    """One localization method, its material read and checked against the dataset."""

    name: str
    label: str
    model: ForwardModel | None = None  # what LM solves (lm, physics, loop; lut: the dipole)
    lut: object | None = None  # pirnet.lut.LookupTable
    resnet: object | None = None  # a kind="resnet" Checkpoint
    registration: object | None = None  # Physics whose registration effects correct the GT
    notes: list[str] = field(default_factory=list)
    files: dict = field(default_factory=dict)  # what it was built from: {role: path}
    inverse: bool = False  # lut: the inverse lookup (fixed point p ← p_LM + Δ(p)), not the direct
    workspace: object | None = None  # loop, resnet: where the model was made for (pirnet.workspace)

    def solve(self, B, noise_T, valid, options: lm.LMOptions, x0=None) -> tuple[np.ndarray, lm.LMResult | None, np.ndarray]:
        """Poses (P, 6), the LM result (None for the ResNet) and a per-frame flag of frames
        the method could not treat as it should (the LUT: outside its grid). ``x0``: the
        LM's warm start (P, 6) or (6,) for a single frame — the LM's own pose of the previous
        frame (``LMResult.pose``, before any table correction); tried before the cold starts
        (:func:`pirnet.lm.solve`); the ResNet has no use for it."""
        B = np.asarray(B, dtype=np.float64)
        single = B.ndim == 2
        if self.name == "resnet":
            from pirnet.resnet_pose import predict_pose

            Bb = B[None] if single else B
            vb = None if valid is None else (np.asarray(valid)[None] if single else valid)
            pose = predict_pose(self.resnet.net, self.resnet.scaling, Bb, vb)
            return pose, None, np.zeros(len(pose), dtype=bool)
        res = lm.solve(self.model, B, noise_T=noise_T, valid=valid, x0=x0, options=options)
        pose = res.pose
        flags = np.zeros(len(pose), dtype=bool)
        if self.lut is not None:
            pose, flags = self.lut.correct(pose, inverse=self.inverse)
        return pose, res, np.asarray(flags, dtype=bool)


def build_method(name: str, ds: Dataset, *, physics=None, model=None, lut=None, resnet=None,
                 inverse: bool = False, max_survey_move_m: float | None = None) -> Method:
    """The method ``name`` for dataset ``ds`` from the files the user gave (paths as typed:
    ``physics`` a physics.json, ``model`` a fine-tuned PIRNet checkpoint, ``lut`` a table of
    ``calib lut``, ``resnet`` a checkpoint of ``calib train-resnet``; ``inverse``: the table's
    inverse lookup instead of the paper's direct one). Refuses, in one line
    that names the option, a method without its material or with material it does not use,
    and material of another array or magnet."""
    if name not in METHODS:
        raise MethodError(f"--method {name}: unknown; choose one of {', '.join(METHODS)}")
    given = {"--physics": physics, "--model": model, "--lut": lut, "--resnet": resnet}
    need = NEEDS.get(name)
    if need and given[need] is None:
        raise MethodError(f"--method {name} needs {need}")
    used = {"lm": (), "physics": ("--physics",), "loop": ("--model",), "lut": ("--lut",),
            "resnet": ("--resnet",)}[name]
    extra = [k for k, v in given.items() if v is not None and k not in used]
    if extra:
        hint = " (the physics a model was fine-tuned on comes with the model)" if name in ("loop", "lut") \
            and "--physics" in extra else ""
        raise MethodError(f"--method {name} does not use {', '.join(extra)}{hint}")
    m = Method(name, METHODS[name])
    survey = {"array_id": ds.attrs.get("array_id"), "max_survey_move_m": max_survey_move_m}
    if name == "lm":
        m.model = DipoleModel.for_magnet(ds.array, ds.magnet)
    elif name == "physics":
        from calib.diagnosis.files import physics_for_dataset

        transfer = physics_for_dataset(physics, ds, max_survey_move_m=max_survey_move_m)
        m.registration = transfer.physics
        m.model = transfer.physics.for_localization()
        m.notes.extend(transfer.notes)
        m.label = f"physics LM ({', '.join(transfer.physics.effects) or 'dipole'})"
        m.files["physics"] = os.fspath(physics)
    elif name == "loop":
        import torch

        from calib.learning.checkpoint import load_checkpoint
        from pirnet.pirnet_model import PIRNetModel, check_compatible, checkpoint_physics

        ck = load_checkpoint(model)
        m.notes += check_compatible(ck, ds.array, ds.magnet, what=ds.path or "the dataset", **survey)
        # a float32 network: several times faster, ΔB rounded to ~1e-7
        m.model = PIRNetModel.from_checkpoint(ck, ds.array, ds.magnet, dtype=torch.float32, **survey)
        m.registration = checkpoint_physics(ck, ds.array, ds.magnet)
        m.workspace = ck.workspace
        outside = outside_note(ck.workspace, ds.pose, f"--model {model}", ds.path or "the dataset")
        m.notes += [outside + " (frames estimated outside it are flagged outside_workspace)"] if outside else []
        m.label = "PIRNet-in-the-Loop" + (" on the diagnosed physics" if m.registration is not None else "")
        m.files["model"] = os.fspath(model)
    elif name == "lut":
        m.lut, m.registration, more = _read_table(lut, ds, **survey)
        m.notes += more
        m.model = DipoleModel.for_magnet(ds.array, ds.magnet)
        m.inverse = inverse
        m.label = ("PIRNet-LUT" + (", inverse lookup" if inverse else "")
                   + (" on the diagnosed physics" if m.registration is not None else ""))
        m.files["lut"] = os.fspath(lut)
    else:
        from calib.learning.checkpoint import load_checkpoint
        from pirnet.pirnet_model import CheckpointError, check_compatible

        ck = load_checkpoint(resnet)
        if ck.kind != "resnet":
            raise CheckpointError(f"--resnet {resnet}: a {ck.kind} checkpoint, not a ResNet (calib train-resnet)")
        m.notes += check_compatible(ck, ds.array, ds.magnet, what=ds.path or "the dataset", **survey)
        m.resnet = ck
        m.files["resnet"] = os.fspath(resnet)
    return m


def _read_table(path, ds: Dataset, **survey):
    """The lookup table at ``path`` checked against the dataset's array and magnet (as a
    checkpoint is), the diagnosed physics (with its registration effects) it was built on,
    and the notes of the check."""
    import json
    from types import SimpleNamespace

    from pirnet.pirnet_model import array_from_dict, check_compatible, checkpoint_physics, magnet_from_dict

    require_kind(path, LUT_KIND, "a lookup table of calib lut (HDF5)", f"--lut {path}", MethodError)
    try:
        table = read_table(path)
    except (OSError, ValueError, KeyError) as e:
        why = one_line(e)
        raise MethodError(f"--lut {why}" if why.startswith(f"{path}: ") else f"--lut {path}: {why}") from None
    a = table.attrs
    magnet = json.loads(a["magnet"]) if a.get("magnet") else None
    physics = json.loads(a["registration_physics"]) if a.get("registration_physics") else None
    built_for = SimpleNamespace(path=f"--lut {path}", shared_prior=None, array=array_from_dict(json.loads(a["array"])),
                                magnet=None if magnet is None else magnet_from_dict(magnet),
                                meta={"array_id": a.get("array_id") or None, "physics": physics})
    notes = check_compatible(built_for, ds.array, built_for.magnet and ds.magnet, what=ds.path or "the dataset",
                             **survey)
    if built_for.magnet is None and not math.isclose(float(a["moment_Am2"]), ds.magnet.nominal_moment_Am2,
                                                      rel_tol=1e-6):
        raise MethodError(f"--lut {path}: built for a moment of {float(a['moment_Am2']):.6g} A·m², "
                          f"{ds.path or 'the dataset'} has {ds.magnet.nominal_moment_Am2:.6g}")
    return table, checkpoint_physics(built_for, ds.array, ds.magnet), notes
