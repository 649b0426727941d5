"""The checkpoint file (``pirnet-checkpoint/1``), written and read here only.

A plain dict — ``{"format", "state_dict": {name: tensor}, "meta_json"}`` — saved with
``torch.save`` to the path given (the ``calib`` commands give a temporary path and publish it
atomically, :func:`calib.data.files.atomic_path`) and loaded with
``torch.load(weights_only=True)``: no pickled classes, so a checkpoint cannot run code.
``meta_json`` holds the array geometry, the magnet, the scaling, the network config, the
training config and logs, the sha256 of the data used and the software versions. The record it
reads into is :class:`pirnet.pirnet_model.Checkpoint`.
"""

from __future__ import annotations

import json
import os
import zipfile

import torch

from calib.provenance import software_versions
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import NetConfig, build
from pirnet.pirnet_model import (
    Checkpoint,
    CheckpointError,
    array_from_dict,
    array_to_dict,
    magnet_from_dict,
    magnet_to_dict,
)
from pirnet.scaling import DESCRIPTOR_NAMES, Scaling

FORMAT = "pirnet-checkpoint/1"


def save_checkpoint(path: str | os.PathLike, net: torch.nn.Module, *, kind: str, net_config: NetConfig,
                    scaling: Scaling, array: SensorArray, magnet: MagnetSpec, meta: dict | None = None) -> str:
    """Write weights + metadata to ``path`` as given (no temporary file, no folder made: a
    caller that must never leave a half-written checkpoint under its name writes to a
    temporary path and publishes it); returns the path."""
    path = os.fspath(path)
    if net_config.n_descriptor != (scaling.n_descriptor if kind == "pirnet" else 0):
        raise ValueError(f"network of {net_config.n_descriptor} magnet-descriptor inputs with a scaling "
                         f"that defines {scaling.n_descriptor}")
    info = dict(meta or {})
    r = scaling.magnet_range
    if kind == "pirnet" and r is not None and scaling.is_shared_prior:
        info["shared_prior"] = {"covers": r.describe(), "magnet_range": r.to_dict(),
                                "descriptor": list(DESCRIPTOR_NAMES)}
    else:
        info.pop("shared_prior", None)
    info.update({
        "kind": kind,
        "net_config": net_config.to_dict(),
        "scaling": scaling.to_dict(),
        "array": array_to_dict(array),
        "magnet": magnet_to_dict(magnet),
        "software": info.get("software", software_versions()),
    })
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    obj = {"format": FORMAT, "state_dict": state, "meta_json": json.dumps(info, allow_nan=True)}
    torch.save(obj, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint with ``torch.load(weights_only=True)``; CheckpointError if it is not one."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise CheckpointError(f"{p}: no such checkpoint")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception:  # torch's own message advises weights_only=False: never shown
        raise CheckpointError(f"{p}: {_not_a_checkpoint(p)}") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a {FORMAT} file")
    try:
        meta = json.loads(obj["meta_json"])
        cfg = NetConfig.from_dict(meta["net_config"])
        net = build(cfg, meta["kind"])
        net.load_state_dict(obj["state_dict"])
        scaling = Scaling.from_dict(meta["scaling"])
        if meta["kind"] == "pirnet" and scaling.n_descriptor != cfg.n_descriptor:
            raise ValueError(f"{cfg.n_descriptor} magnet-descriptor inputs, scaling for {scaling.n_descriptor}")
        ck = Checkpoint(meta["kind"], net.eval(), cfg, scaling,
                        array_from_dict(meta["array"]), magnet_from_dict(meta["magnet"]),
                        {k: v for k, v in meta.items()
                         if k not in ("kind", "net_config", "scaling", "array", "magnet")}, p)
    except CheckpointError:
        raise
    except Exception as e:
        raise CheckpointError(f"{p}: damaged checkpoint ({type(e).__name__}: {e})") from None
    return ck


def _not_a_checkpoint(path: str) -> str:
    """What a file that torch's weights-only load refused is, in words for the user."""
    from calib.data.files import path_kind

    kind = path_kind(path)
    if kind == "a folder" or kind.startswith(("an HDF5", "a truncated")):
        return f"{kind}, not a {FORMAT} checkpoint"
    if os.path.getsize(path) == 0:
        return "an empty file, not a checkpoint"
    if not zipfile.is_zipfile(path):
        return f"not a PyTorch checkpoint file (a {FORMAT} checkpoint is written by calib pretrain or finetune)"
    return (f"a PyTorch file that holds more than weights (pickled objects or code, which are never "
            f"loaded here), not a {FORMAT} checkpoint")
