"""Scaling between physical fields and poses and network tensors, and the magnet descriptor.

:class:`Scaling` (stored with every model) maps fields and poses to what PIRNet and the
ResNet baseline read and back; :class:`MagnetRange` defines the descriptor a shared prior
reads for a magnet; :func:`kernel_fields` gives the unit-axis dipole fields of the kernel
channels. The losses and training loops are :mod:`pirnet.training`'s.

Scaling (stored with every model, see :class:`Scaling`)
-------------------------------------------------------
The field over the workspace spans ~1 µT (magnet 140 mm away, far sensors) to ~500 µT
(60 mm, the sensor underneath): a factor of several hundred between frames. The residual
the network has to learn is of a *relative* size — gains of a few %, a 5° magnetisation
tilt ≈ 10 % of the field, a moment error of 3 % — so it spans the same range.

* **PIRNet input**: each frame's B_sim is divided by its own scale
  ``s = sqrt(mean_i |B_sim,i|² + s0²)`` (RMS field over the sensors, floored at
  ``s0 = field_floor_T``), so the CNN sees a scale-free field *pattern*; where the magnet is
  (hence how strong the field is) comes in through the pose branch. Pose: position
  ``(p − c) / h`` with the workspace centre and half-size, axis unchanged.
* **PIRNet output**: ``ΔB = κ · s · y`` (``κ = delta_rel``, 1 %): ``y`` is the residual in
  per-cent of the frame's field, O(1) everywhere in the workspace. A gain error g is then
  simply ``y = (g / κ) · b`` — linear in the input — wherever the magnet is.
* **Loss weighting**: ``L_data`` (eq. 4) is the squared error of ``y``, i.e. of
  ``(B_corr − B_real) / (κ s)``: every frame counts by its *relative* misfit. An absolute
  loss in tesla would weight the closest frames ~10⁴× more than the farthest and leave the
  latter uncorrected, although LM needs the same relative accuracy everywhere (the pose
  error of a frame is ≈ its relative model error × its distance). A single noise-level
  scale (ΔB / σ) was the other candidate; it gives targets from ~0.1 to ~80 units with the
  same absolute weighting problem.
* **ResNet input**: signed log, ``sign(B) · log1p(|B| / b0) / log1p(1 mT / b0)``
  (``b0 = resnet_b0_T``, 1 µT): a pose regressor needs the field's magnitude (it encodes the
  distance), and the log keeps the range at O(1).

Magnet descriptor (a shared prior, :class:`MagnetRange`)
--------------------------------------------------------
A PIRNet pretrained over a range of magnets (rings and cylinders of several sizes and
moments) reads, besides the pose, a small descriptor of the magnet: the log moment, the
outer diameter, the inner-to-outer diameter ratio and the length, each mapped linearly to
[−1, 1] over the range (:meth:`MagnetRange.descriptor`). It is appended to the pose branch's
input by :meth:`Scaling.pose_in`: per sample when pretraining (``descriptor=``), or the one
magnet a fine-tuned checkpoint belongs to (``Scaling.magnet_descriptor``, set by
:meth:`Scaling.for_magnet`). The field is already normalised by the moment (through s), so
the descriptor only has to carry what the moment does not: the size (the finite-size part of
the field relative to the dipole grows as (size / distance)²).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from .geometry import MagnetSpec
from .network import grid_flat, grid_image

MT = 1e-3  # 1 mT: the signed-log reference of the ResNet input

DESCRIPTOR_NAMES = ("log_moment", "outer_diameter", "inner_ratio", "length")


def _span(x: float, lo: float, hi: float) -> float:
    """x mapped linearly from [lo, hi] to [−1, 1]."""
    return 2.0 * (x - lo) / (hi - lo) - 1.0


@dataclass(frozen=True)
class MagnetRange:
    """The magnets a shared prior covers, and the descriptor the network reads for one.

    A box in (shape, moment, outer diameter, inner/outer diameter ratio, length): ``length_m``
    is the whole magnet's length along its axis (a stack's ``count`` × element length — a stack
    of equal uniformly polarised elements end to end has the field of one solid of the total
    length). Defaults: the axially magnetised NdFeB rings and cylinders a capsule-tracking
    bench carries, from the paper's capsule (four Ø3 × 1 mm discs, 0.03 A·m²) to Ø15 mm
    magnets, up to 1.5 A·m² (at the corpus' nearest height, 60 mm, that already reads
    ~1.4 mT under the magnet, beyond the QMC5883L's 8 G range; a bigger moment saturates most
    of the array)."""

    shapes: tuple[str, ...] = ("ring", "cylinder", "stack")
    moment_Am2: tuple[float, float] = (0.02, 1.5)
    outer_diameter_m: tuple[float, float] = (0.003, 0.015)
    inner_ratio: tuple[float, float] = (0.0, 0.7)  # inner / outer diameter (0: a cylinder)
    length_m: tuple[float, float] = (0.002, 0.015)

    def __post_init__(self) -> None:
        object.__setattr__(self, "shapes", tuple(str(v) for v in self.shapes))
        for k in ("moment_Am2", "outer_diameter_m", "inner_ratio", "length_m"):
            lo, hi = (float(v) for v in getattr(self, k))
            if not hi > lo:
                raise ValueError(f"MagnetRange.{k} must be (low, high) with high > low, got {(lo, hi)}")
            object.__setattr__(self, k, (lo, hi))
        if self.moment_Am2[0] <= 0:
            raise ValueError("MagnetRange.moment_Am2 must be positive")

    @property
    def n(self) -> int:
        return len(DESCRIPTOR_NAMES)

    @staticmethod
    def geometry(m: MagnetSpec) -> dict:
        """The quantities the range and the descriptor are about (SI)."""
        return {"moment_Am2": m.nominal_moment_Am2, "outer_diameter_m": m.outer_diameter_m,
                "inner_ratio": m.inner_diameter_m / m.outer_diameter_m,
                "length_m": m.length_m * m.count}

    def outside(self, m: MagnetSpec) -> list[str]:
        """Why ``m`` is outside the range (empty: inside)."""
        if m.shape not in self.shapes:
            return [f"shape {m.shape} (covers {', '.join(self.shapes)})"]
        g, why = self.geometry(m), []
        units = {"moment_Am2": (1.0, "A·m²"), "outer_diameter_m": (1e3, "mm"), "inner_ratio": (1.0, ""),
                 "length_m": (1e3, "mm")}
        for k, v in g.items():
            lo, hi = getattr(self, k)
            if not lo * (1 - 1e-9) <= v <= hi * (1 + 1e-9) + 1e-15:
                f, u = units[k]
                why.append(f"{k.removesuffix('_m').removesuffix('_Am2')} {v * f:.4g} {u}".rstrip()
                           + f" not in [{lo * f:.4g}, {hi * f:.4g}]")
        return why

    def descriptor(self, m: MagnetSpec) -> np.ndarray:
        """(4,) the network's magnet input: log moment, outer diameter, inner ratio, length,
        each in [−1, 1] over the range."""
        g = self.geometry(m)
        lm = _span(math.log(g["moment_Am2"]), *(math.log(v) for v in self.moment_Am2))
        return np.array([lm, _span(g["outer_diameter_m"], *self.outer_diameter_m),
                         _span(g["inner_ratio"], *self.inner_ratio), _span(g["length_m"], *self.length_m)])

    def describe(self) -> str:
        return (f"{'/'.join(self.shapes)} magnets of {self.moment_Am2[0]:g}–{self.moment_Am2[1]:g} A·m², "
                f"Ø{self.outer_diameter_m[0] * 1e3:g}–{self.outer_diameter_m[1] * 1e3:g} mm, "
                f"inner/outer {self.inner_ratio[0]:g}–{self.inner_ratio[1]:g}, "
                f"length {self.length_m[0] * 1e3:g}–{self.length_m[1] * 1e3:g} mm")

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> MagnetRange:
        return cls(**{k: tuple(v) for k, v in d.items()})


@dataclass(frozen=True)
class Scaling:
    """Everything needed to go between physical fields/poses and network tensors."""

    grid_shape: tuple[int, int] = (5, 5)
    pos_center_m: tuple[float, float, float] = (0.0, 0.0, 0.10)
    pos_half_range_m: tuple[float, float, float] = (0.08, 0.08, 0.04)
    field_floor_T: float = 1e-6  # s0
    delta_rel: float = 0.01  # κ
    noise_T: float = 2.5e-7  # single-reading σ of the data the model was trained on (info)
    resnet_b0_T: float = 1e-6
    pdiv_length_m: float = 0.04
    #: a network with a magnet descriptor (a shared prior and its fine-tunings): the range
    #: that defines the descriptor; None for a network of one magnet without one
    magnet_range: MagnetRange | None = None
    #: the descriptor of the one magnet the model belongs to (None: a shared prior, which is
    #: given the descriptor per sample, or no descriptor at all)
    magnet_descriptor: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.magnet_descriptor is not None:
            if self.magnet_range is None:
                raise ValueError("a magnet descriptor needs the magnet_range that defines it")
            d = tuple(float(v) for v in self.magnet_descriptor)
            if len(d) != self.magnet_range.n:
                raise ValueError(f"magnet descriptor of {len(d)} values, the range defines {self.magnet_range.n}")
            object.__setattr__(self, "magnet_descriptor", d)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("grid_shape", "pos_center_m", "pos_half_range_m"):
            d[k] = list(d[k])
        d["magnet_range"] = None if self.magnet_range is None else self.magnet_range.to_dict()
        d["magnet_descriptor"] = None if self.magnet_descriptor is None else list(self.magnet_descriptor)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Scaling:
        d = dict(d)
        d["grid_shape"] = tuple(int(v) for v in d["grid_shape"])
        for k in ("pos_center_m", "pos_half_range_m"):
            d[k] = tuple(float(v) for v in d[k])
        if d.get("magnet_range") is not None:
            d["magnet_range"] = MagnetRange.from_dict(d["magnet_range"])
        if d.get("magnet_descriptor") is not None:
            d["magnet_descriptor"] = tuple(float(v) for v in d["magnet_descriptor"])
        return cls(**d)

    # ---------------------------------------------------------------- magnet descriptor
    @property
    def n_descriptor(self) -> int:
        """How many magnet-descriptor inputs the pose branch takes (0: none)."""
        return 0 if self.magnet_range is None else self.magnet_range.n

    @property
    def is_shared_prior(self) -> bool:
        """A descriptor network not bound to one magnet."""
        return self.magnet_range is not None and self.magnet_descriptor is None

    def for_magnet(self, magnet: MagnetSpec) -> Scaling:
        """This scaling bound to ``magnet`` (its descriptor fixed); itself when the network
        has no descriptor. A magnet outside the range is refused (ValueError)."""
        if self.magnet_range is None:
            return self
        why = self.magnet_range.outside(magnet)
        if why:
            raise ValueError(f"magnet outside the range of the prior ({'; '.join(why)})")
        return replace(self, magnet_descriptor=tuple(self.magnet_range.descriptor(magnet)))

    # ---------------------------------------------------------------- PIRNet
    def field_scale(self, B: torch.Tensor) -> torch.Tensor:
        """s (...,) = sqrt(mean_i |B_i|² + s0²) of fields (..., N, 3)."""
        return torch.sqrt((B * B).sum(-1).mean(-1) + self.field_floor_T ** 2)

    def pose_in(self, pose: torch.Tensor, descriptor: torch.Tensor | None = None) -> torch.Tensor:
        """The pose branch's input (..., 6 [+ n_descriptor]): position ``(p − c)/h``, the
        axis, and — for a network with a magnet descriptor — ``descriptor`` (..., n) per
        sample, or else the bound magnet's (:meth:`for_magnet`)."""
        c = torch.as_tensor(self.pos_center_m, dtype=pose.dtype, device=pose.device)
        h = torch.as_tensor(self.pos_half_range_m, dtype=pose.dtype, device=pose.device)
        x = torch.cat([(pose[..., :3] - c) / h, pose[..., 3:6]], dim=-1)
        if self.magnet_range is None:
            if descriptor is not None:
                raise ValueError("a magnet descriptor for a network that takes none")
            return x
        if descriptor is None:
            if self.magnet_descriptor is None:
                raise ValueError("a shared prior needs the magnet it is used for: bind it with "
                                 "Scaling.for_magnet(magnet) (Checkpoint.for_magnet)")
            descriptor = torch.as_tensor(self.magnet_descriptor, dtype=pose.dtype, device=pose.device)
        d = torch.as_tensor(descriptor, dtype=pose.dtype, device=pose.device)
        if d.shape[-1] != self.n_descriptor:
            raise ValueError(f"magnet descriptor of {d.shape[-1]} values, the network takes {self.n_descriptor}")
        return torch.cat([x, d.expand(*x.shape[:-1], d.shape[-1])], dim=-1)

    def pirnet_in(self, B_sim: torch.Tensor, pose: torch.Tensor, kernel: torch.Tensor | None = None,
                  descriptor: torch.Tensor | None = None):
        """(b image (..., 3 [+9], r, c), pose input (..., 6 [+ n_descriptor]), s (...,)) for
        PIRNet; ``kernel`` (..., 3, N, 3): the fields of unit-axis dipoles along x, y, z at
        the magnet's position (:func:`kernel_fields`), appended as 9 more channels when
        given; ``descriptor`` (..., n): per-sample magnet descriptors (:meth:`pose_in`)."""
        s = self.field_scale(B_sim)
        b = grid_image(B_sim / s[..., None, None], self.grid_shape)
        if kernel is not None:
            k = kernel / s[..., None, None, None]
            k = torch.cat([grid_image(k[..., j, :, :], self.grid_shape) for j in range(3)], dim=-3)
            b = torch.cat([b, k], dim=-3)
        return b, self.pose_in(pose, descriptor), s

    def pirnet_in_jvp(self, B_sim: torch.Tensor, dB_sim: torch.Tensor, pose: torch.Tensor, dpose: torch.Tensor,
                      kernel: torch.Tensor | None = None, dkernel: torch.Tensor | None = None,
                      descriptor: torch.Tensor | None = None):
        """:meth:`pirnet_in` and its tangent in closed form: ``((b, pin, s), (db, dpin, ds))``.

        The tangents ``dB_sim``, ``dpose``, ``dkernel`` have their primal's shape, optionally
        with leading axes of directions (e.g. (T, ..., N, 3) for T directions), which the
        outputs' tangents then carry too. With s = sqrt(mean_i |B_i|² + s0²):
        ds = mean_i(B_i·dB_i)/s, d(B/s) = dB/s − B ds/s² (and K/s alike); the pose input is
        affine in the pose (the descriptor a constant), so dpin is its linear part applied
        to ``dpose``. ``kernel`` and ``dkernel`` go together."""
        if (kernel is None) != (dkernel is None):
            raise ValueError("the kernel fields and their tangent go together")
        b, pin, s = self.pirnet_in(B_sim, pose, kernel, descriptor)
        ds = (B_sim * dB_sim).sum(-1).mean(-1) / s
        r = (ds / s)[..., None, None]
        si = s[..., None, None]
        db = grid_image(dB_sim / si - B_sim / si * r, self.grid_shape)
        if kernel is not None:
            dk = dkernel / si[..., None] - kernel / si[..., None] * r[..., None]
            dk = torch.cat([grid_image(dk[..., j, :, :], self.grid_shape) for j in range(3)], dim=-3)
            db = torch.cat([db, dk], dim=-3)
        h = torch.as_tensor(self.pos_half_range_m, dtype=dpose.dtype, device=dpose.device)
        dpin = torch.cat([dpose[..., :3] / h, dpose[..., 3:6]], dim=-1)
        if self.n_descriptor:
            dpin = torch.cat([dpin, dpin.new_zeros(*dpin.shape[:-1], self.n_descriptor)], dim=-1)
        return (b, pin, s), (db, dpin, ds)

    def delta_out(self, y: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Network output image (..., 3, r, c) → ΔB (..., N, 3) tesla."""
        return grid_flat(y) * (self.delta_rel * s)[..., None, None]

    def delta_out_jvp(self, y: torch.Tensor, dy: torch.Tensor, s: torch.Tensor, ds: torch.Tensor):
        """:meth:`delta_out` and its tangent: ``(ΔB, dΔB)``, dΔB = κ (ds y + s dy) (ΔB = κ s y
        is bilinear); ``dy`` (…, 3, r, c) and ``ds`` (…) may carry leading axes of
        directions, as in :meth:`pirnet_in_jvp`."""
        k = self.delta_rel
        fy = grid_flat(y)
        return (fy * (k * s)[..., None, None],
                grid_flat(dy) * (k * s)[..., None, None] + fy * (k * ds)[..., None, None])

    def delta_target(self, dB: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Physical residual (..., N, 3) → the network's target image (..., 3, r, c)."""
        return grid_image(dB / (self.delta_rel * s)[..., None, None], self.grid_shape)

    # ---------------------------------------------------------------- ResNet
    def resnet_in(self, B: torch.Tensor) -> torch.Tensor:
        b0 = self.resnet_b0_T
        x = torch.sign(B) * torch.log1p(B.abs() / b0) / math.log1p(MT / b0)
        return grid_image(x, self.grid_shape)

    def resnet_pose(self, y: torch.Tensor) -> torch.Tensor:
        """Network output (..., 6) → pose (..., 6): position in metres, unit axis."""
        c = y.new_tensor(self.pos_center_m)
        h = y.new_tensor(self.pos_half_range_m)
        u = y[..., 3:6]
        u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return torch.cat([c + h * y[..., :3], u], dim=-1)


def kernel_fields(pose, positions, moment, rotations=None):
    """(..., 3, N, 3): the fields B_sim would have with the axis along x, y and z (so
    ``B_sim = Σ_k u_k G_k``), through :func:`pirnet.dipole.dipole_field_torch` (torch
    poses) or :func:`pirnet.dipole.dipole_field` (numpy). ``moment``: a scalar, or (numpy)
    one per pose (...,)."""
    if isinstance(pose, torch.Tensor):
        from .dipole import dipole_field_torch

        eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
        p = torch.cat([pose[..., None, :3].expand(*pose.shape[:-1], 3, 3),
                       eye.expand(*pose.shape[:-1], 3, 3)], dim=-1)
        return dipole_field_torch(p, positions, moment, rotations)
    from .dipole import dipole_field

    pose = np.asarray(pose, float)
    p = np.concatenate([np.broadcast_to(pose[..., None, :3], (*pose.shape[:-1], 3, 3)),
                        np.broadcast_to(np.eye(3), (*pose.shape[:-1], 3, 3))], axis=-1)
    mom = np.asarray(moment, float)
    return dipole_field(p, positions, mom[..., None] if mom.ndim else mom, rotations)
