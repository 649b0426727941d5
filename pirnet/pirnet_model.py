"""PIRNet as a forward model (``B_corr = B_sim + ΔB``, paper eq. 7) and its checkpoints.

:class:`PIRNetModel` implements :class:`pirnet.forward.ForwardModel`, so PIRNet-in-the-Loop
is ``lm.solve(PIRNetModel(...), B)`` (the generic LM driver evaluates it batched once per
iteration). The correction is added to a base model: the point dipole B_sim (the paper's),
or the physics a diagnosis fitted. The Jacobian of ΔB with respect to the ambient pose
(x, y, z, ux, uy, uz) comes from torch forward-mode autodiff
(``torch.func.vmap(torch.func.jacfwd(...))``): six tangents per pose, through the dipole
field the network reads (``pirnet.dipole.dipole_field_torch``), the field scaling, both
network branches and the output scaling; the base brings its own. float64 by default.

Checkpoints are a plain dict — ``{"format", "state_dict": {name: tensor}, "meta_json"}`` —
saved with ``torch.save`` to the path given (the ``calib`` commands give a temporary path and
publish it atomically, ``calib.data.files.atomic_path``) and loaded with
``torch.load(weights_only=True)``: no pickled classes, so a checkpoint cannot run code. ``meta_json`` holds the array geometry, the magnet, the scaling, the network config,
the training config and logs, the sha256 of the data used and the software versions.
:func:`check_compatible` refuses (:class:`CheckpointError`, one line) a model used with
another array (sensor positions > 1e-6 m apart, other grid shape or sensor rotations) or
another magnet (shape, dimensions, count or moment).
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .dipole import dipole_field_torch
from .forward import DipoleModel
from .geometry import MagnetSpec, SensorArray
from .network import NetConfig, build, require_grid
from .training import Scaling, kernel_fields

FORMAT = "pirnet-checkpoint/1"
POSITION_TOL_M = 1e-6
ROTATION_TOL = 1e-6
MOMENT_RTOL = 1e-6


class CheckpointError(Exception):
    """A checkpoint that cannot be read, or that does not belong to this array or magnet."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).splitlines()))


# --------------------------------------------------------------------------------------
# geometry <-> JSON


def array_to_dict(a: SensorArray) -> dict:
    return {
        "positions_m": a.positions.tolist(),
        "rotations": None if a.rotations is None else a.rotations.tolist(),
        "grid_shape": None if a.grid_shape is None else list(a.grid_shape),
        "sensor_model": a.sensor_model,
        "full_scale_T": a.full_scale_T,
        "lsb_T": a.lsb_T,
    }


def array_from_dict(d: dict) -> SensorArray:
    return SensorArray(np.asarray(d["positions_m"], float),
                       None if d.get("rotations") is None else np.asarray(d["rotations"], float),
                       None if d.get("grid_shape") is None else tuple(d["grid_shape"]),
                       d.get("sensor_model"), d.get("full_scale_T"), d.get("lsb_T"))


_MAGNET_KEYS = ("shape", "outer_diameter_m", "inner_diameter_m", "length_m", "count", "grade",
                "remanence_T", "moment_Am2")


def magnet_to_dict(m: MagnetSpec) -> dict:
    d = {k: getattr(m, k) for k in _MAGNET_KEYS}
    d["nominal_moment_Am2"] = m.nominal_moment_Am2
    return d


def magnet_from_dict(d: dict) -> MagnetSpec:
    return MagnetSpec(**{k: d[k] for k in _MAGNET_KEYS})


# --------------------------------------------------------------------------------------
# checkpoints


@dataclass
class Checkpoint:
    kind: str  # "pirnet" or "resnet"
    net: torch.nn.Module
    net_config: NetConfig
    scaling: Scaling
    array: SensorArray
    magnet: MagnetSpec
    meta: dict = field(default_factory=dict)  # everything else (training, data, software)
    path: str | None = None

    @property
    def variant(self) -> str:
        return self.net_config.variant


def software_versions() -> dict:
    try:
        from importlib.metadata import version

        ours = version("pirnet-calib")
    except Exception:  # pragma: no cover - not installed
        ours = "unknown"
    return {"pirnet_calib": ours, "torch": torch.__version__, "numpy": np.__version__}


def save_checkpoint(path: str | os.PathLike, net: torch.nn.Module, *, kind: str, net_config: NetConfig,
                    scaling: Scaling, array: SensorArray, magnet: MagnetSpec, meta: dict | None = None) -> str:
    """Write weights + metadata to ``path`` as given (no temporary file, no folder made: a
    caller that must never leave a half-written checkpoint under its name writes to a
    temporary path and publishes it); returns the path."""
    path = os.fspath(path)
    info = dict(meta or {})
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
    except Exception as e:  # UnpicklingError for anything that is not plain tensors/containers
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{p}: not a loadable PIRNet checkpoint (weights-only load refused it: "
                              f"{first})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a {FORMAT} file")
    try:
        meta = json.loads(obj["meta_json"])
        cfg = NetConfig.from_dict(meta["net_config"])
        net = build(cfg, meta["kind"])
        net.load_state_dict(obj["state_dict"])
        ck = Checkpoint(meta["kind"], net.eval(), cfg, Scaling.from_dict(meta["scaling"]),
                        array_from_dict(meta["array"]), magnet_from_dict(meta["magnet"]),
                        {k: v for k, v in meta.items()
                         if k not in ("kind", "net_config", "scaling", "array", "magnet")}, p)
    except CheckpointError:
        raise
    except Exception as e:
        raise CheckpointError(f"{p}: damaged checkpoint ({type(e).__name__}: {e})") from None
    return ck


def check_compatible(ck: Checkpoint, array: SensorArray, magnet: MagnetSpec | None = None,
                     what: str = "this data") -> None:
    """Refuse a model trained for another array or magnet (one-line CheckpointError)."""
    name = ck.path or "checkpoint"
    a, b = ck.array, array
    if a.grid_shape != b.grid_shape:
        raise CheckpointError(f"{name}: trained for a {a.grid_shape} sensor grid, {what} has "
                              f"{b.grid_shape}")
    if a.positions.shape != b.positions.shape:
        raise CheckpointError(f"{name}: trained for {a.n} sensors, {what} has {b.n}")
    dpos = float(np.abs(a.positions - b.positions).max())
    if dpos > POSITION_TOL_M:
        raise CheckpointError(f"{name}: trained for another array: sensor positions differ by up to "
                              f"{dpos * 1e3:.3f} mm from {what}'s (tolerance 1e-6 m)")
    drot = float(np.abs(a.rotation_stack - b.rotation_stack).max())
    if drot > ROTATION_TOL:
        raise CheckpointError(f"{name}: trained for another array: sensor rotations differ from "
                              f"{what}'s (by {drot:.2e})")
    if magnet is None:
        return
    m, n = ck.magnet, magnet
    diffs = []
    if m.shape != n.shape:
        diffs.append(f"shape {m.shape} vs {n.shape}")
    if m.count != n.count:
        diffs.append(f"count {m.count} vs {n.count}")
    if m.shape != "dipole":
        for k in ("outer_diameter_m", "inner_diameter_m", "length_m"):
            x, y = getattr(m, k), getattr(n, k)
            if not math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12):
                diffs.append(f"{k} {x} vs {y}")
    mm, mn = m.nominal_moment_Am2, n.nominal_moment_Am2
    if not math.isclose(mm, mn, rel_tol=MOMENT_RTOL):
        diffs.append(f"moment {mm:.6g} vs {mn:.6g} A·m²")
    if diffs:
        raise CheckpointError(f"{name}: trained for another magnet ({'; '.join(diffs)} in {what})")


# --------------------------------------------------------------------------------------
# the forward model


class PIRNetModel:
    """``B_corr(pose) = B_base(pose) + ΔB(pose)``: the ForwardModel protocol over a PIRNet.

    ``array`` must be the grid the network was built for; ``moment`` is the nominal moment
    (A·m²) of B_sim, the point-dipole field the network reads. ``base`` is the field the
    correction is added to: the point dipole (default, the paper's B_sim) or any other
    ForwardModel of the same array — in practice the physics a diagnosis fitted
    (:class:`pirnet.augmented.Physics`, ``for_localization``), when PIRNet learns only what
    the diagnosis left unexplained. The network input is B_sim in either case.

    The network is copied, frozen, and cast to ``dtype`` (float64 by default; float32 runs
    the network ~10× faster on CPU). B_sim, the scaling and the sum are always float64, so a
    float32 network only rounds ΔB (a few % of the field) to ~1e-7 of itself. The Jacobian is
    the base's plus ΔB's by forward-mode autodiff (ΔB depends on the pose directly and through
    B_sim).
    """

    def __init__(self, array: SensorArray, moment: float, net: torch.nn.Module, scaling: Scaling, *,
                 base: Any = None, dtype: torch.dtype = torch.float64, chunk: int = 1024) -> None:
        gs = require_grid(array)
        if tuple(scaling.grid_shape) != gs:
            raise CheckpointError(f"network built for a {scaling.grid_shape} grid, array is {gs}")
        self.array = array
        self.moment = float(moment)
        self.base = DipoleModel(array, self.moment) if base is None else base
        if self.base.array.n != array.n:
            raise ValueError(f"base model of {self.base.array.n} sensors for an array of {array.n}")
        self.scaling = scaling
        self.dtype = dtype
        self.chunk = int(chunk)
        self.net = copy.deepcopy(net).to(dtype).eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self._pos = torch.as_tensor(array.positions, dtype=torch.float64)
        self._rot = None if array.rotations is None else torch.as_tensor(array.rotations,
                                                                          dtype=torch.float64)
        self._kernel = bool(getattr(getattr(net, "cfg", None), "kernel_channels", False))
        # ΔB's Jacobian and ΔB itself (as the aux output) from one forward-mode pass
        self._jac = torch.func.vmap(torch.func.jacfwd(self._delta_twice, has_aux=True))
        if hasattr(self.base, "static_reading"):
            self.static_reading = self.base.static_reading  # the LM seeds on B minus it

    @classmethod
    def from_checkpoint(cls, path_or_ck: Any, array: SensorArray | None = None,
                        magnet: MagnetSpec | None = None, **kw) -> PIRNetModel:
        """The checkpoint's model; its base is the physics stored with it (``meta["physics"]``,
        written by a fine-tuning on a diagnosis), else the point dipole."""
        ck = path_or_ck if isinstance(path_or_ck, Checkpoint) else load_checkpoint(path_or_ck)
        if ck.kind != "pirnet":
            raise CheckpointError(f"{ck.path}: a {ck.kind} model is not a forward model")
        if array is not None:
            check_compatible(ck, array, magnet)
        arr, mag = array or ck.array, magnet or ck.magnet
        if "base" not in kw:
            kw["base"] = base_physics(ck, arr, mag)
        return cls(arr, mag.nominal_moment_Am2, ck.net, ck.scaling, **kw)

    # ------------------------------------------------------------ torch
    def delta_torch(self, pose: torch.Tensor) -> torch.Tensor:
        """Differentiable ΔB (..., N, 3) of float64 poses (..., 6)."""
        Bs = dipole_field_torch(pose, self._pos, self.moment, self._rot)
        K = kernel_fields(pose, self._pos, self.moment, self._rot) if self._kernel else None
        b, pin, s = self.scaling.pirnet_in(Bs, pose, K)
        y = self.net(b.to(self.dtype), pin.to(self.dtype)).to(torch.float64)
        return self.scaling.delta_out(y, s)

    def _delta_twice(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.delta_torch(pose[None])[0]
        return d, d

    # ------------------------------------------------------------ ForwardModel
    def _poses(self, poses) -> tuple[torch.Tensor, tuple]:
        p = np.asarray(poses, dtype=np.float64)
        lead = p.shape[:-1]
        return torch.as_tensor(p.reshape(-1, 6), dtype=torch.float64), lead

    def delta(self, poses: np.ndarray) -> np.ndarray:
        """ΔB alone (..., N, 3)."""
        p, lead = self._poses(poses)
        n = self.array.n
        out = np.empty((p.shape[0], n, 3))
        with torch.no_grad():
            for i in range(0, p.shape[0], self.chunk):
                out[i:i + self.chunk] = self.delta_torch(p[i:i + self.chunk]).numpy()
        return out.reshape(*lead, n, 3)

    def field(self, poses: np.ndarray) -> np.ndarray:
        p = np.asarray(poses, dtype=np.float64)
        return self.base.field(p) + self.delta(p)

    def field_and_jacobian(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, lead = self._poses(poses)
        n = self.array.n
        B, J = self.base.field_and_jacobian(p.numpy())
        B, J = np.array(B, dtype=np.float64), np.array(J, dtype=np.float64)
        with torch.no_grad():
            for i in range(0, p.shape[0], self.chunk):
                Jd, d = self._jac(p[i:i + self.chunk])
                B[i:i + self.chunk] += d.numpy()
                J[i:i + self.chunk] += Jd.numpy()
        return B.reshape(*lead, n, 3), J.reshape(*lead, n, 3, 6)


def base_physics(ck: Checkpoint, array: SensorArray, magnet: MagnetSpec):
    """The diagnosed physics a checkpoint was fine-tuned on (for localization: without its
    registration effects), or None (the point dipole)."""
    d = ck.meta.get("physics")
    if not d:
        return None
    from .augmented import Physics

    try:
        return Physics.from_json(d, array, magnet).for_localization()
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ck.path}: damaged physics in the checkpoint ({e})") from None
