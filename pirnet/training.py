"""Scaling, losses (paper eqs. 3–5) and the training loops of PIRNet and the ResNet baseline.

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

Pseudo-divergence (eq. 5)
-------------------------
``∂ΔBx/∂x + ∂ΔBy/∂y`` on the grid with the array's real pitch (metres), on array-frame
components (sensor-axis readings are rotated first when the array has rotations). Two
finite-difference schemes:

* ``central`` (the paper's, the default): second-order central differences at the
  interior points ((rows − 2) × (cols − 2)); no one-sided edge stencils. Central
  differences are blind to the (π, π) mode: a ΔB that alternates sign from each sensor to
  the next has zero central-difference divergence — the penalty does not damp the very
  sensor-to-sensor jitter it is meant to.
* ``forward``: first-order forward differences at (rows − 1) × (cols − 1) points; sees
  every mode except the discretely divergence-free ones (including the checkerboard).

The penalty in physical units is ``mean((div ΔB)²)`` (T²/m²; doubling the pitch quarters
it). In the loss it is taken on the scaled output ``y`` times a fixed length ``ℓ =
pdiv_length_m`` (4 cm), ``L_p-div = mean((ℓ · div y)²)``, so λ is dimensionless and keeps
its meaning on arrays of another pitch.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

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


# --------------------------------------------------------------------------------------
# losses


def pseudo_divergence(d: torch.Tensor, pitch_m: tuple[float, float], scheme: str = "central") -> torch.Tensor:
    """∂d_x/∂x + ∂d_y/∂y of an array-frame image (..., 3, rows, cols) with row pitch
    ``pitch_m[0]`` (along x) and column pitch ``pitch_m[1]`` (along y).

    ``central``: (..., rows − 2, cols − 2) at the interior points; ``forward``:
    (..., rows − 1, cols − 1)."""
    px, py = float(pitch_m[0]), float(pitch_m[1])
    dx, dy = d[..., 0, :, :], d[..., 1, :, :]
    if scheme == "central":
        ddx = (dx[..., 2:, 1:-1] - dx[..., :-2, 1:-1]) / (2.0 * px)
        ddy = (dy[..., 1:-1, 2:] - dy[..., 1:-1, :-2]) / (2.0 * py)
    elif scheme == "forward":
        ddx = (dx[..., 1:, :-1] - dx[..., :-1, :-1]) / px
        ddy = (dy[..., :-1, 1:] - dy[..., :-1, :-1]) / py
    else:
        raise ValueError(f"unknown finite-difference scheme {scheme!r} (central, forward)")
    return ddx + ddy


def pdiv_penalty(d: torch.Tensor, pitch_m: tuple[float, float], scheme: str = "central") -> torch.Tensor:
    """Mean squared in-plane pseudo-divergence (eq. 5) in the units of d² / m²."""
    return pseudo_divergence(d, pitch_m, scheme).pow(2).mean()


def to_array_frame_img(y: torch.Tensor, rotations: torch.Tensor | None,
                       grid_shape: tuple[int, int]) -> torch.Tensor:
    """Sensor-axis image (..., 3, r, c) → array-frame image (R_i y_i per sensor)."""
    if rotations is None:
        return y
    v = grid_flat(y)
    return grid_image(torch.einsum("nij,...nj->...ni", rotations.to(y.dtype), v), grid_shape)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    err = (pred - target) ** 2
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def resnet_loss(y: torch.Tensor, pose: torch.Tensor, scaling: Scaling) -> torch.Tensor:
    """Position MSE in scaled workspace units (÷ half-size) + (1 − cos) of the axis."""
    c = pose.new_tensor(scaling.pos_center_m)
    h = pose.new_tensor(scaling.pos_half_range_m)
    pos_t = (pose[..., :3] - c) / h
    lp = ((y[..., :3] - pos_t) ** 2).sum(-1)
    u = y[..., 3:6] / y[..., 3:6].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    la = 1.0 - (u * pose[..., 3:6]).sum(-1)
    return (lp + la).mean()


# --------------------------------------------------------------------------------------
# data held as network tensors


@dataclass
class FieldSet:
    """PIRNet training rows: inputs, targets, mask, and each row's configuration id."""

    b: torch.Tensor  # (M, 3, r, c) scaled B_sim
    pose: torch.Tensor  # (M, 6) scaled pose
    s: torch.Tensor  # (M,) field scale, T
    target: torch.Tensor  # (M, 3, r, c) scaled ΔB target
    mask: torch.Tensor | None  # (M, 3, r, c) bool (readings that count) or float weights
    group: np.ndarray  # (M,) configuration index (for reporting)

    def __len__(self) -> int:
        return int(self.b.shape[0])


def field_set(scaling: Scaling, pose: np.ndarray, B_sim: np.ndarray, B_real: np.ndarray,
              valid: np.ndarray | None = None, group: np.ndarray | None = None,
              dtype=torch.float32, kernel: np.ndarray | None = None,
              descriptor: np.ndarray | None = None) -> FieldSet:
    """Rows from poses (M, 6), dipole fields (M, N, 3) and measured fields (M, N, 3), T.

    ``valid``: (M, N) or (M, N, 3) bool mask of the readings that count, or float weights
    (M, N, 3) — e.g. how many readings a burst mean averages. ``kernel`` (M, 3, N, 3) for
    a network with kernel channels; ``descriptor`` (M, n) per-row magnet descriptors for a
    shared prior (a bound scaling supplies its own)."""
    with torch.no_grad():
        Bs = torch.as_tensor(np.asarray(B_sim), dtype=torch.float64)
        p = torch.as_tensor(np.asarray(pose), dtype=torch.float64)
        K = None if kernel is None else torch.as_tensor(np.asarray(kernel), dtype=torch.float64)
        D = None if descriptor is None else torch.as_tensor(np.asarray(descriptor), dtype=torch.float64)
        b, pin, s = scaling.pirnet_in(Bs, p, K, D)
        dB = torch.as_tensor(np.nan_to_num(np.asarray(B_real, dtype=np.float64) - np.asarray(B_sim)))
        t = scaling.delta_target(dB, s)
        m = None
        if valid is not None:
            v = np.asarray(valid)
            if v.ndim == 2:
                v = v[..., None]
            v = np.array(np.broadcast_to(v, B_sim.shape))  # a writable copy
            if v.dtype == bool:
                m = None if v.all() else grid_image(torch.as_tensor(v), scaling.grid_shape)
            else:
                m = grid_image(torch.as_tensor(v, dtype=dtype), scaling.grid_shape)
    g = np.arange(len(p)) if group is None else np.asarray(group)
    return FieldSet(b.to(dtype), pin.to(dtype), s.to(dtype), t.to(dtype), m, g)


@dataclass
class PoseSet:
    """ResNet training rows: scaled inputs and the true poses."""

    x: torch.Tensor  # (M, 3, r, c)
    pose: torch.Tensor  # (M, 6)

    def __len__(self) -> int:
        return int(self.x.shape[0])


def pose_set(scaling: Scaling, B: np.ndarray, pose: np.ndarray, valid=None, dtype=torch.float32) -> PoseSet:
    Bt = torch.as_tensor(np.nan_to_num(np.asarray(B, dtype=np.float64)))
    if valid is not None:  # a masked reading reads as zero field
        v = np.asarray(valid, bool)
        v = v[..., None] if v.ndim == 2 else v
        Bt = Bt * torch.as_tensor(np.broadcast_to(v, Bt.shape).copy())
    return PoseSet(scaling.resnet_in(Bt).to(dtype), torch.as_tensor(np.asarray(pose), dtype=dtype))


# --------------------------------------------------------------------------------------
# training loop


@dataclass
class TrainConfig:
    epochs: int = 30
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.0
    lambda_pdiv: float = 0.1
    pdiv_scheme: str = "central"
    patience: int = 8  # epochs without a better validation loss before stopping
    min_delta: float = 1e-4  # relative improvement that counts as better
    max_time_s: float | None = None  # wall-clock budget (the epoch under way finishes)
    seed: int = 0
    cosine: bool = True  # cosine learning-rate decay over ``epochs``
    threads: int | None = None  # torch threads (None: leave torch's setting)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainLog:
    epochs: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    train_data: list[float] = field(default_factory=list)
    train_pdiv: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = 0  # 0: no epoch beat the starting weights on validation
    best_val: float = float("nan")
    start_val: float = float("nan")  # validation loss of the starting weights
    stopped: str = ""
    seconds: float = 0.0
    samples_seen: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


ProgressFn = Callable[[int, int, dict], None]


def _batches(n: int, bs: int, gen: torch.Generator):
    perm = torch.randperm(n, generator=gen)
    for i in range(0, n, bs):
        yield perm[i:i + bs]


def _fit(net, step_loss, val_loss, n_train: int, cfg: TrainConfig, progress: ProgressFn | None,
         log: TrainLog) -> TrainLog:
    """Adam over shuffled minibatches, early stopping on ``val_loss()`` (restores the best
    weights, the starting ones included). ``step_loss(idx)`` returns (loss, parts dict) for
    a batch of row indices."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    # weights that pretraining on noise drove towards zero become denormal floats, which
    # the CPU handles ~100× slower: flush them (no effect on the results at this scale)
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1), eta_min=cfg.lr * 0.05)
             if cfg.cosine else None)
    t0 = time.perf_counter()
    best, best_state, bad = math.inf, None, 0
    log.stopped = "epochs"
    if val_loss is not None:
        # the starting weights are a candidate: a fine-tuning that cannot improve on them
        # on the validation configurations returns them (best epoch 0)
        net.eval()
        with torch.no_grad():
            best = log.start_val = float(val_loss())
        best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
        log.best_epoch = 0
    for ep in range(1, cfg.epochs + 1):
        net.train()
        tot = {"loss": 0.0, "data": 0.0, "pdiv": 0.0}
        nb = 0
        for idx in _batches(n_train, cfg.batch_size, gen):
            loss, parts = step_loss(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot["loss"] += float(loss.detach())
            tot["data"] += parts["data"] if "data" in parts else float(loss.detach())
            tot["pdiv"] += parts.get("pdiv", 0.0)
            nb += 1
            log.samples_seen += len(idx)
        if sched is not None:
            sched.step()
        net.eval()
        with torch.no_grad():
            v = float(val_loss()) if val_loss is not None else tot["loss"] / nb
        log.epochs.append(ep)
        log.train_loss.append(tot["loss"] / nb)
        log.train_data.append(tot["data"] / nb)
        log.train_pdiv.append(tot["pdiv"] / nb)
        log.val_loss.append(v)
        if v < best * (1.0 - cfg.min_delta):
            best, bad, log.best_epoch = v, 0, ep
            best_state = {k: t.detach().clone() for k, t in net.state_dict().items()}
        else:
            bad += 1
        elapsed = time.perf_counter() - t0
        if progress:
            progress(ep, cfg.epochs, {"train": tot["loss"] / nb, "val": v, "best": best,
                                      "elapsed_s": elapsed})
        if bad >= cfg.patience:
            log.stopped = f"early stop: no better validation loss for {cfg.patience} epochs"
            break
        if cfg.max_time_s is not None and elapsed >= cfg.max_time_s:
            log.stopped = f"time budget {cfg.max_time_s:.0f} s"
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    log.best_val = best
    log.seconds = time.perf_counter() - t0
    net.eval()
    return log


def pirnet_loss(net, scaling: Scaling, data: FieldSet, idx, *, lambda_pdiv: float,
                pitch_m: tuple[float, float], rotations: torch.Tensor | None,
                scheme: str = "central"):
    """L = L_data + λ · L_p-div on rows ``idx`` (eq. 3); returns (loss, parts)."""
    y = net(data.b[idx], data.pose[idx])
    ld = masked_mse(y, data.target[idx], None if data.mask is None else data.mask[idx])
    if lambda_pdiv > 0.0:
        ya = to_array_frame_img(y, rotations, scaling.grid_shape)
        lp = pdiv_penalty(ya, pitch_m, scheme) * scaling.pdiv_length_m ** 2
        return ld + lambda_pdiv * lp, {"data": float(ld.detach()), "pdiv": float(lp.detach())}
    return ld, {"data": float(ld.detach()), "pdiv": 0.0}


def fit_pirnet(net, scaling: Scaling, train: FieldSet, val: FieldSet | None, cfg: TrainConfig, *,
               pitch_m: tuple[float, float], rotations=None,
               progress: ProgressFn | None = None) -> TrainLog:
    """Train PIRNet on ``train``; early stopping on the data loss of ``val``."""
    rot = None if rotations is None else torch.as_tensor(rotations, dtype=train.b.dtype)
    log = TrainLog()

    def step(idx):
        return pirnet_loss(net, scaling, train, idx, lambda_pdiv=cfg.lambda_pdiv, pitch_m=pitch_m,
                           rotations=rot, scheme=cfg.pdiv_scheme)

    def vloss():
        assert val is not None  # only called with a validation set
        out, n = 0.0, 0
        for i in range(0, len(val), 4096):
            sl = slice(i, i + 4096)
            y = net(val.b[sl], val.pose[sl])
            m = None if val.mask is None else val.mask[sl]
            out += float(masked_mse(y, val.target[sl], m)) * y.shape[0]
            n += y.shape[0]
        return out / max(n, 1)

    return _fit(net, step, vloss if val is not None and len(val) else None, len(train), cfg,
                progress, log)


def fit_resnet(net, scaling: Scaling, train: PoseSet, val: PoseSet | None, cfg: TrainConfig, *,
               progress: ProgressFn | None = None) -> TrainLog:
    log = TrainLog()

    def step(idx):
        loss = resnet_loss(net(train.x[idx]), train.pose[idx], scaling)
        return loss, {"data": float(loss.detach())}

    def vloss():
        assert val is not None  # only called with a validation set
        return resnet_loss(net(val.x), val.pose, scaling)

    return _fit(net, step, vloss if val is not None and len(val) else None, len(train), cfg,
                progress, log)


def predict_pose(net, scaling: Scaling, B: np.ndarray, valid=None, batch: int = 4096) -> np.ndarray:
    """ResNet pose estimates (M, 6) from fields (M, N, 3)."""
    dt = next(net.parameters()).dtype
    ps = pose_set(scaling, B, np.zeros((len(B), 6)), valid, dtype=dt)
    out = []
    with torch.no_grad():
        for i in range(0, len(ps), batch):
            out.append(scaling.resnet_pose(net(ps.x[i:i + batch])).double().numpy())
    return np.concatenate(out) if out else np.zeros((0, 6))
