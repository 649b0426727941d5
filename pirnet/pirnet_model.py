"""PIRNet as a forward model (``B_corr = B_sim + ΔB``, paper eq. 7) and its checkpoints.

:class:`PIRNetModel` implements :class:`pirnet.forward.ForwardModel`, so PIRNet-in-the-Loop
is ``lm.solve(PIRNetModel(...), B)`` (the compiled passes over its linearised remainder,
:func:`pirnet.lm._compiled`; docs/solver.md). The correction is added to a base model: the point dipole B_sim (the paper's),
or the physics a diagnosis fitted. The Jacobian of ΔB with respect to the ambient pose
(x, y, z, ux, uy, uz) comes from torch forward-mode autodiff
(``torch.func.vmap(torch.func.jacfwd(...))``): six tangents per pose, through the dipole
field the network reads (``pirnet.dipole.dipole_field_torch``), the field scaling, both
network branches and the output scaling; the base brings its own. float64 by default.

A :class:`Checkpoint` is a trained network with what it was made for (the array geometry, the
magnet, the scaling, the network config, the training's record); its file format is
:mod:`calib.learning.checkpoint`'s. :func:`check_compatible` refuses (:class:`CheckpointError`, one line) a model used with
another array (sensor positions > 1e-6 m apart, other grid shape or sensor rotations) or
another magnet (shape, dimensions, count or moment). A *shared prior* (a pretraining over a
range of magnets whose network reads a magnet descriptor, :class:`pirnet.scaling.MagnetRange`;
``meta["shared_prior"]`` says which range) is accepted for any magnet inside its range and
refused for one outside; :meth:`Checkpoint.for_magnet` binds it to one magnet, and a
fine-tuning from it belongs to that magnet alone.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as tF

from .augmented import survey_effects
from .dipole import dipole_field_and_jacobian, dipole_field_torch
from .forward import CompiledCore, DipoleModel, Remainder
from .geometry import MagnetSpec, SensorArray
from .inference import FusedPIRNet, OneThread, loop_inputs, loop_outputs
from .network import NetConfig, PIRNet, ResBlock, require_grid
from .pose import tangent_basis
from .scaling import MagnetRange, Scaling, kernel_fields
from .survey import SurveyMismatch, compare_surveys, survey_change
from .workspace import Workspace

MOMENT_RTOL = 1e-6
#: the fused inference's range (network rows in one call: 1 + 5 per pose when linearising):
#: from ~24 rows its matrices leave the core's cache and eager torch is faster (measured on
#: 2-core AMD EPYC, one thread: docs/solver.md), so a batch takes the eager network
FUSED_MAX_ROWS = 18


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
        "labels": None if a.labels is None else list(a.labels),
    }


def array_from_dict(d: dict) -> SensorArray:
    return SensorArray(np.asarray(d["positions_m"], float),
                       None if d.get("rotations") is None else np.asarray(d["rotations"], float),
                       None if d.get("grid_shape") is None else tuple(d["grid_shape"]),
                       d.get("sensor_model"), d.get("full_scale_T"), d.get("lsb_T"),
                       None if d.get("labels") is None else tuple(d["labels"]))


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

    @property
    def workspace(self) -> Workspace:
        """Where the model was made for (``meta["workspace"]``; a checkpoint that records none:
        the box of its input scaling)."""
        d = self.meta.get("workspace")
        return Workspace.from_dict(d) if d else Workspace.from_scaling(self.scaling)

    @property
    def shared_prior(self) -> MagnetRange | None:
        """The range of magnets this checkpoint is a prior for (None: it belongs to one magnet)."""
        return self.scaling.magnet_range if self.scaling.is_shared_prior else None

    def for_magnet(self, magnet: MagnetSpec) -> Checkpoint:
        """A shared prior bound to ``magnet`` (its scaling carries the magnet's descriptor, its
        magnet is ``magnet``); any other checkpoint unchanged. Refuses a magnet outside the
        prior's range (CheckpointError, one line)."""
        if self.shared_prior is None:
            return self
        check_compatible(self, self.array, magnet)
        return replace(self, scaling=self.scaling.for_magnet(magnet), magnet=magnet)


def check_compatible(ck: Checkpoint, array: SensorArray, magnet: MagnetSpec | None = None,
                     what: str = "this data", *, array_id: str | None = None,
                     max_survey_move_m: float | None = None) -> list[str]:
    """Refuse a model trained for another array or magnet (one-line CheckpointError); return
    the notes to tell the user (a re-survey, what of the stored physics it drops).

    The array: the same grid and sensor count, and a survey that is the model's or a
    re-survey of the same array (:func:`pirnet.survey.compare_surveys`, the rule physics
    files follow too; ``array_id`` the data's, ``max_survey_move_m`` the tolerance): the
    network reads each sensor's dipole field in its own axes at the data's survey, and its
    residual is per sensor in those axes, so it carries to another survey by sensor index.
    A shared prior accepts any magnet inside its range; a model of one magnet (a
    fine-tuning, from a shared prior or not) that magnet only."""
    name = ck.path or "checkpoint"
    a, b = ck.array, array
    if a.grid_shape != b.grid_shape:
        raise CheckpointError(f"{name}: trained for a {a.grid_shape} sensor grid, {what} has "
                              f"{b.grid_shape}")
    if a.positions.shape != b.positions.shape:
        raise CheckpointError(f"{name}: trained for {a.n} sensors, {what} has {b.n}")
    meta = getattr(ck, "meta", None) or {}
    try:
        change, notes = compare_surveys(name, a.positions, a.rotations, b, what=what,
                                        id_old=meta.get("array_id"), id_new=array_id,
                                        max_move_m=max_survey_move_m)
    except SurveyMismatch as e:
        raise CheckpointError(f"{name}: trained for another array ({e.detail})") from None
    if not change.same:
        dropped = survey_effects((meta.get("physics") or {}).get("params") or {})
        notes.insert(0, f"{name}: trained on another survey of this array ({change.describe()}); its base "
                        "uses the survey of " + what
                        + (f", and its physics' {', '.join(dropped)} (of the old survey) are not applied"
                           if dropped else ""))
    if magnet is None:
        return notes
    prior = ck.shared_prior
    if prior is not None:
        why = prior.outside(magnet)
        if why:
            raise CheckpointError(f"{name}: a shared prior for {prior.describe()}; the magnet of {what} is "
                                  f"outside that range ({'; '.join(why)})")
        return notes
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
    return notes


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
    the network ~10× faster on CPU). ``inference``: how its value and tangents are evaluated
    on the latency path (:meth:`delta`, :meth:`delta_and_jacobian`) — ``"fused"`` (the
    default, :class:`pirnet.inference.FusedPIRNet`: its weights laid out for numpy's BLAS on
    one thread, for up to :data:`FUSED_MAX_ROWS` network rows — a frame or two; a batch takes
    the eager network) or ``"eager"`` (torch, :func:`pirnet_jvp`: the reference the benchmarks and
    tests compare with); both give the same numbers to rounding. B_sim, the scaling and the sum are always float64, so a
    float32 network only rounds ΔB (a few % of the field) to ~1e-7 of itself. The Jacobian is
    the base's plus ΔB's by forward-mode autodiff (ΔB depends on the pose directly and through
    B_sim).
    """

    def __init__(self, array: SensorArray, moment: float, net: torch.nn.Module, scaling: Scaling, *,
                 base: Any = None, dtype: torch.dtype = torch.float64, chunk: int = 1024,
                 inference: str = "fused") -> None:
        if inference not in ("fused", "eager"):
            raise ValueError(f"inference must be 'fused' or 'eager', got {inference!r}")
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
        # channels-last weights: oneDNN's convolutions on 5 × 5 maps run ~1.3–1.6× faster in
        # that layout on CPU (measured for 1–7 frames, one thread); values are unchanged
        self.net = copy.deepcopy(net).to(dtype).to(memory_format=torch.channels_last).eval()  # type: ignore[call-overload]  # Module.to takes memory_format (the stub omits it)
        for p in self.net.parameters():
            p.requires_grad_(False)
        self._pos = torch.as_tensor(array.positions, dtype=torch.float64)
        self._rot = None if array.rotations is None else torch.as_tensor(array.rotations,
                                                                          dtype=torch.float64)
        self._kernel = bool(getattr(getattr(net, "cfg", None), "kernel_channels", False))
        self.inference = inference if isinstance(self.net, PIRNet) else "eager"
        self._fused: FusedPIRNet | None = None
        self._core_of: CompiledCore | None = None  # the base's core that self._core was made from
        self._core: CompiledCore | None = None
        # ΔB's Jacobian and ΔB itself (as the aux output) from one forward-mode pass
        self._jac = torch.func.vmap(torch.func.jacfwd(self._delta_twice, has_aux=True))
        if hasattr(self.base, "static_reading"):
            self.static_reading = self.base.static_reading  # the LM seeds on B minus it

    @classmethod
    def from_checkpoint(cls, ck: Checkpoint, array: SensorArray | None = None,
                        magnet: MagnetSpec | None = None, *, array_id: str | None = None,
                        max_survey_move_m: float | None = None, **kw) -> PIRNetModel:
        """The checkpoint's model on ``array`` (its survey; default the checkpoint's own),
        checked by :func:`check_compatible`; its base is the physics stored with it
        (``meta["physics"]``, written by a fine-tuning on a diagnosis), else the point dipole."""
        if ck.kind != "pirnet":
            raise CheckpointError(f"{ck.path}: a {ck.kind} model is not a forward model")
        if array is not None:
            check_compatible(ck, array, magnet, array_id=array_id, max_survey_move_m=max_survey_move_m)
        arr, mag = array or ck.array, magnet or ck.magnet
        ck = ck.for_magnet(mag)  # a shared prior used as it is: bound to this magnet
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
        """ΔB alone (..., N, 3). Under ``inference="fused"`` the network's inputs and its output
        scaling are compiled (:meth:`_compiled_delta`): a frame or two through the fused
        network, a batch through the eager one in chunks of ``chunk`` poses; under
        ``"eager"`` (and for a shared prior not bound to a magnet, which it refuses) the torch
        form :meth:`delta_torch` throughout. The two agree to rounding."""
        p = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 6))
        lead, n = np.shape(poses)[:-1], self.array.n
        out = np.empty((p.shape[0], n, 3))
        compiled = self._compiled_io()
        with torch.inference_mode():
            for i in range(0, p.shape[0], self.chunk):
                q = p[i:i + self.chunk]
                out[i:i + self.chunk] = (self._compiled_delta(q, 0)[0] if compiled
                                         else self.delta_torch(torch.from_numpy(q)).numpy())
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


    # ------------------------------------------------------------ the compiled fast path
    def compiled_core(self) -> CompiledCore | None:
        """The base's compiled core (the dipole, or the diagnosed physics), with a remainder:
        ΔB (and the base's own remainder, if any). None when the base has no compiled core
        (then :func:`pirnet.lm.solve` takes the generic driver)."""
        fn = getattr(self.base, "compiled_core", None)
        core = fn() if fn is not None else None
        if core is None:
            return None
        if core.has_remainder:
            return core
        # the base's core with a remainder, made once per base core: its kernel arguments are
        # cached on it (CompiledCore.kernel_args), so a new copy per frame would rebuild them
        if self._core_of is not core:
            self._core_of, self._core = core, dataclasses.replace(core, has_remainder=True)
        return self._core

    def remainder(self, poses: np.ndarray) -> Remainder:
        """ΔB at ``poses`` (P, 6) with its Jacobian at the reading stage (:meth:`delta_and_jacobian`,
        the axis columns projected on the tangent plane: the only directions LM moves the axis
        in), plus the base's remainder, if it has one, at the field stage."""
        dB, J = self.delta_and_jacobian(poses, axis_tangent=True)
        br = self._base_remainder(poses)
        if br is None:
            return Remainder(reading=dB, reading_jac=J)
        return Remainder(br.field, br.field_jac, dB, J)

    def remainder_value(self, poses: np.ndarray) -> Remainder:
        """:meth:`remainder` without ΔB's Jacobian (``reading_jac`` None): one network row per
        pose, for the chord passes of :func:`pirnet.lm._compiled`, which keep the Jacobian of
        an earlier linearisation. The base's remainder comes whole (value and Jacobian)."""
        dB = self.delta(poses)
        br = self._base_remainder(poses)
        if br is None:
            return Remainder(reading=dB)
        return Remainder(br.field, br.field_jac, dB, None)

    def _base_remainder(self, poses):
        fn = getattr(self.base, "remainder", None)
        return fn(poses) if fn is not None else None

    def _compiled_io(self) -> bool:
        """Whether the network's inputs and output scaling are compiled (:meth:`_compiled_delta`):
        a PIRNet under ``inference="fused"`` with its magnet descriptor bound (a shared prior
        takes the torch path, which says what is missing)."""
        sc = self.scaling
        return self.inference == "fused" and (sc.magnet_range is None or sc.magnet_descriptor is not None)

    def _compiled_delta(self, p: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray | None]:
        """ΔB (P, N, 3) at poses ``p`` (P, 6) and, for T = 5, its Jacobian (P, N, 3, 6) with
        the axis columns on the tangent plane (:meth:`delta_and_jacobian`'s ``axis_tangent``):
        the inputs and the output scaling compiled (:func:`pirnet.inference.loop_inputs`,
        :func:`~pirnet.inference.loop_outputs`); the network fused for up to
        :data:`FUSED_MAX_ROWS` rows (no torch call), else the eager network on the
        channels-last rows as they are (T = 0 only: a batch's linearisation takes
        :func:`pirnet_jvp`)."""
        c = self.__dict__.get("_loop_consts")
        if c is None:
            sc, a = self.scaling, self.array
            c = self._loop_consts = (
                a.positions, np.zeros((1, 3, 3)) if a.rotations is None else a.rotations, a.rotations is not None,
                sc.field_floor_T ** 2, np.array(sc.pos_center_m, float), np.array(sc.pos_half_range_m, float),
                np.array(sc.magnet_descriptor or (), float))
        pos, rot, has_rot, s0sq, center, half, desc = c
        P, N = p.shape[0], self.array.n
        R = (1 + T) * P
        f = self.fused()
        X = np.empty((R, N, 12 if self._kernel else 3))
        pin = np.empty((R, 6 + desc.shape[0]))
        s, ds, D = np.empty(P), np.empty((T, P)), np.empty((P, 6, T))
        loop_inputs(p, pos, rot, has_rot, self.moment, s0sq, center, half, desc, self._kernel, T, X, pin, s, ds, D)
        if R <= FUSED_MAX_ROWS:
            with OneThread():
                Y = f.rows_last(X.reshape(R, f.r, f.c, -1).astype(f.dtype), pin.astype(f.dtype), P)
        else:  # NHWC storage seen as NCHW: the channels-last layout the network's weights have
            assert T == 0, "a batch's tangents take pirnet_jvp"
            x4 = torch.from_numpy(X.reshape(R, f.r, f.c, -1)).permute(0, 3, 1, 2).to(self.dtype)
            with torch.inference_mode():
                y = f.batch(x4, torch.from_numpy(pin).to(self.dtype))
            Y = np.ascontiguousarray(y.permute(0, 2, 3, 1).numpy())
        dB, J = np.empty((P, N, 3)), np.empty((P, N, 3, 6) if T else (0, 0, 0, 6))
        loop_outputs(Y.reshape(R, N, 3), s, ds, D, float(self.scaling.delta_rel), dB, J)
        return dB, (J if T else None)

    def fused(self) -> FusedPIRNet:
        """The network's fused form (:mod:`pirnet.inference`), made on first use and again
        whenever the network's weights changed since."""
        if self._fused is None or not self._fused.current(self.net):
            np_dtype = np.float32 if self.dtype == torch.float32 else np.float64
            self._fused = FusedPIRNet(self.net, np_dtype)
        return self._fused

    def _network_jvp(self, b, bt, pin, pint) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's output and its tangents (float64), :func:`pirnet_jvp`'s contract."""
        if self.inference == "fused" and b.shape[0] + bt.shape[0] <= FUSED_MAX_ROWS:
            y, yt = self.fused().value_and_tangents(b.numpy(), bt.numpy(), pin.numpy(), pint.numpy())
            return torch.from_numpy(y).to(torch.float64), torch.from_numpy(yt).to(torch.float64)
        dt = self.dtype
        y, yt = pirnet_jvp(self.net, b.to(dt), bt.to(dt), pin.to(dt), pint.to(dt))
        return y.to(torch.float64), yt.to(torch.float64)

    def delta_and_jacobian(self, poses: np.ndarray, axis_tangent: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """ΔB (P, N, 3) and its Jacobian (P, N, 3, 6) w.r.t. the ambient pose by forward-mode
        differentiation, exact (no finite differences), in one batched network call of
        (1 + T)·P rows for T tangent directions.

        ``axis_tangent``: the axis columns are J·(I − u uᵀ), the Jacobian along the tangent
        plane of the axis (what LM uses: it moves the axis by e1, e2 and projects the
        Jacobian on them), from T = 5 directions (x, y, z, e1, e2) instead of the 6 ambient
        ones; the component along u itself (a change of |u|, which no pose has) is dropped.

        The network's inputs and their pose tangents come analytically: B_sim and the kernel
        fields from the compiled dipole and its Jacobian (:mod:`pirnet.dipole`); the scaling's
        tangents in closed form (:meth:`Scaling.pirnet_in_jvp`, :meth:`Scaling.delta_out_jvp`),
        so that only the network itself sees tangents. Through the network the
        tangents are propagated by linearity (:func:`pirnet_jvp`): the primal and the tangent
        rows go through each convolution / linear layer as one batch (the bias on the primal
        rows only), a ReLU passes a tangent where its primal is positive, the gate's sigmoid
        multiplies it by σ(1 − σ). This is what ``torch.func.jacfwd`` computes (tests hold the
        two together) at the cost of ~1 network call on 1 + T frames, where the functorch
        transform costs ~15× that on CPU for one frame. Nets other than
        :class:`pirnet.network.PIRNet` take the ``jacfwd`` route (6 ambient directions)."""
        p = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 6))
        P, n = p.shape[0], self.array.n
        if axis_tangent and self._compiled_io() and 6 * P <= FUSED_MAX_ROWS:
            dB, Jf = self._compiled_delta(p, 5)
            assert Jf is not None  # T = 5: the Jacobian comes with the value
            return dB, Jf
        if not isinstance(self.net, PIRNet):
            B, J = np.empty((P, n, 3)), np.empty((P, n, 3, 6))
            with torch.no_grad():
                for i in range(0, P, self.chunk):
                    Jd, d = self._jac(torch.as_tensor(p[i:i + self.chunk]))
                    B[i:i + self.chunk], J[i:i + self.chunk] = d.numpy(), Jd.numpy()
            if axis_tangent:
                u = p[:, 3:6] / np.linalg.norm(p[:, 3:6], axis=1, keepdims=True)
                J[..., 3:] -= np.einsum("pnak,pk,pl->pnal", J[..., 3:], u, u)
            return B, J
        pos, rot = self.array.positions, self.array.rotations
        Bs, Js = dipole_field_and_jacobian(p, pos, self.moment, rot)
        D = None  # (P, 6, T) the tangent directions in the ambient pose space
        if axis_tangent:
            e1, e2 = tangent_basis(p[:, 3:6])
            D = np.zeros((P, 6, 5))
            D[:, [0, 1, 2], [0, 1, 2]] = 1.0
            D[:, 3:, 3], D[:, 3:, 4] = e1, e2
            Js = Js @ D[:, None]
        T = Js.shape[-1]
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
        dirs = lambda J: torch.from_numpy(np.moveaxis(J, -1, 0))  # noqa: E731  (P, ..., T) → (T, P, ...)
        pose = t(p)
        dpose = torch.eye(6, dtype=torch.float64)[:, None, :] if D is None else dirs(D)  # (T, 1|P, 6)
        K = JK = None
        if self._kernel:
            e = np.zeros((P, 3, 6))
            e[:, :, :3] = p[:, None, :3]
            e[:, :, 3:] = np.eye(3)
            K, JK = dipole_field_and_jacobian(e, pos, self.moment, rot)  # (P, 3, N, 3[, 6])
            JK[..., 3:] = 0.0  # the kernel fields do not depend on the axis
            if D is not None:
                JK = np.concatenate([JK[..., :3], np.zeros(JK.shape[:-1] + (T - 3,))], axis=-1)
            K, JK = t(K), dirs(JK)
        with torch.inference_mode():
            # the scaling in closed form (Scaling.pirnet_in_jvp); only the network sees tangents
            (b, pin, s), (bt, pint, st) = self.scaling.pirnet_in_jvp(t(Bs), dirs(Js), pose, dpose, K, JK)
            bt = bt.reshape((T * P,) + bt.shape[2:])  # tangent k of frame i at row k·P + i
            pint = pint.expand(T, P, pint.shape[-1]).reshape(T * P, -1)
            y, yt = self._network_jvp(b, bt, pin, pint)
            d, dd = self.scaling.delta_out_jvp(y, yt.view((T, P) + y.shape[1:]), s, st)
        dB = d.numpy().copy()
        J = np.moveaxis(dd.numpy(), 0, -1)
        if D is not None:  # back to ambient columns: J·D·Dᵀ (D's columns are orthonormal)
            J = J @ np.swapaxes(D, 1, 2)[:, None]
        return dB, np.ascontiguousarray(J)


def pirnet_jvp(net: PIRNet, b: torch.Tensor, bt: torch.Tensor, pin: torch.Tensor, pint: torch.Tensor):
    """PIRNet's output (P, 3, r, c) and its tangents (T·P, 3, r, c) for input tangents ``bt``
    (T·P, C, r, c), ``pint`` (T·P, n) — forward-mode differentiation by linearity, primal and
    tangent rows stacked in one batch (see :meth:`PIRNetModel.delta_and_jacobian`)."""
    P = b.shape[0]

    def lin(m, X):  # a conv / linear layer: the bias on the primal rows only
        if isinstance(m, torch.nn.Conv2d):
            out = tF.conv2d(X, m.weight, None, m.stride, m.padding, m.dilation, m.groups)
            if m.bias is not None:
                out[:P] += m.bias[:, None, None]
            return out
        out = tF.linear(X, m.weight, None)
        if m.bias is not None:
            out[:P] += m.bias
        return out

    def relu(X):
        on = X[:P] > 0
        return (X.view(-1, *on.shape) * on).view(X.shape)

    def seq(mods, X):
        for m in mods:
            if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
                X = lin(m, X)
            elif isinstance(m, torch.nn.ReLU):
                X = relu(X)
            elif isinstance(m, ResBlock):
                sc = X if isinstance(m.shortcut, torch.nn.Identity) else lin(m.shortcut, X)
                X = relu(sc + lin(m.conv2, relu(lin(m.conv1, X))))
            else:
                raise TypeError(f"no tangent rule for {type(m).__name__}")
        return X

    X = torch.cat([b, bt], dim=0)
    enc = net.cnn
    if enc.coord_channels:
        co = torch.zeros((X.shape[0],) + enc.coords.shape, dtype=X.dtype)
        co[:P] = enc.coords.to(X.dtype)
        X = torch.cat([X, co], dim=-3)
    X = X.contiguous(memory_format=torch.channels_last)  # oneDNN's fast layout for these small maps
    f_cnn = seq(enc.blocks, relu(lin(enc.stem, X)))
    if not net.use_physics:
        F = f_cnn
    else:
        v = seq(net.phy, torch.cat([pin, pint], dim=0))
        f_phy = v[..., :, None, None].expand_as(f_cnn)
        both = torch.cat([f_cnn, f_phy], dim=-3).contiguous(memory_format=torch.channels_last)
        if net.fusion == "gated":
            g = lin(net.gate, both)
            sg = torch.sigmoid(g[:P])
            T = X.shape[0] // P - 1
            gt = g[P:].view(T, *sg.shape) * (sg * (1.0 - sg))
            fc, fp = f_cnn.view(T + 1, *sg.shape), f_phy.reshape(T + 1, *sg.shape)
            prim = sg * fc[0] + (1.0 - sg) * fp[0]
            tan = gt * (fc[0] - fp[0]) + sg * fc[1:] + (1.0 - sg) * fp[1:]
            F = torch.cat([prim[None], tan], dim=0).view(f_cnn.shape)
        elif net.fusion == "sum":
            F = f_cnn + f_phy
        else:
            F = relu(lin(net.mix, both))
    y = lin(net.head, F)
    if net.cfg.sensor_linear:  # linear in the input: the same map on primal and tangent rows
        y = y + net.sensor_term(torch.cat([b, bt], dim=0))
    return y[:P], y[P:]


def checkpoint_physics(ck: Checkpoint, array: SensorArray, magnet: MagnetSpec):
    """The diagnosed physics a checkpoint (or a table built from one) was fine-tuned on, as
    diagnosed (with its registration effects), on ``array``'s survey: on another survey of
    the array its survey effects (:func:`pirnet.augmented.survey_effects`) are not applied,
    as for a physics file. None: the point dipole."""
    d = (getattr(ck, "meta", None) or {}).get("physics")
    if not d:
        return None
    from .augmented import Physics

    try:
        params = d["params"]
        if not survey_change(ck.array.positions, ck.array.rotations, array).same:
            gone = set(survey_effects(params))
            d = {**d, "params": {k: v for k, v in params.items() if k not in gone}}
        return Physics.from_json(d, array, magnet)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ck.path}: damaged physics in the checkpoint ({e})") from None


def base_physics(ck: Checkpoint, array: SensorArray, magnet: MagnetSpec):
    """The base a checkpoint corrects on ``array``: its diagnosed physics for localization
    (without the registration effects), or None (the point dipole)."""
    phys = checkpoint_physics(ck, array, magnet)
    return None if phys is None else phys.for_localization()
