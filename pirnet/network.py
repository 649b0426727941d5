"""PIRNet (paper §II-B), its ablation variants, and the data-driven ResNet baseline (§IV-C).

Pure torch modules on *scaled* tensors; the physical scaling (tesla, metres) lives in
:mod:`pirnet.scaling` (:class:`~pirnet.scaling.Scaling`) and the forward model that
wraps a network into ``B_corr = B_sim + ΔB`` is :class:`pirnet.pirnet_model.PIRNetModel`.

Layout: a grid array stores its sensors row-major (``index = i * cols + j``, row index i
along x). Fields (P, N, 3) become image tensors (P, 3, rows, cols) with
:func:`grid_image`, and back with :func:`grid_flat`.

PIRNet::

    B_sim (rows×cols×3, scaled) [+ 2 coordinate channels] ─ residual CNN ─▶ F_cnn (64 ch)
    pose (6, scaled) [+ magnet descriptor] ─ MLP ─▶ 64-vector, broadcast ───▶ F_phy (64 ch)
    σ = sigmoid(conv3×3([F_cnn, F_phy]))      F = σ ⊙ F_cnn + (1 − σ) ⊙ F_phy   (eq. 2)
    ΔB (scaled) = conv1×1(F) → 3 channels

The residual CNN branch is a stem conv followed by standard residual blocks (two 3×3 convs,
ReLU, identity shortcut; a 1×1-conv shortcut where the channel count changes). No
normalisation layers: batch statistics would make the field depend on the other frames of
a batch, which a forward model inside LM must not do, and the nets are small enough to
train without them.

Coordinate channels (a deviation from the paper's figure, on by default): the normalised
grid coordinates (−1…1 along rows and columns) are appended to the CNN input. A plain conv
net is translation-equivariant, so per-sensor effects (gain, misalignment and placement of
one chip — the largest residuals of a real array) could only be learned through the
zero-padding at the borders; with the coordinates each sensor is addressable.

Shared prior (``NetConfig.n_descriptor`` > 0): the pose branch also reads a small magnet
descriptor (:class:`pirnet.scaling.MagnetRange`), so one pretraining serves every magnet of
a range; 0 (the default, every checkpoint before it) is the network of one magnet.

Variants (``variant``): ``full``; ``no-physics`` (no MLP branch, F = F_cnn); ``no-gate``
(F = F_cnn + F_phy, plain sum); ``no-gate-concat`` (F = conv1×1([F_cnn, F_phy])); and
``no-pdiv``, which is the full architecture trained with λ = 0 (a training setting, kept
in the variant name so a checkpoint says what it is).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

VARIANTS = ("full", "no-physics", "no-gate", "no-gate-concat", "no-pdiv")


class GridError(ValueError):
    """The array is not a regular grid, so the convolutional networks cannot take it."""


def require_grid(array) -> tuple[int, int]:
    """(rows, cols) of a grid array; a clear refusal for any other layout."""
    gs = getattr(array, "grid_shape", None)
    if gs is None:
        raise GridError(
            f"PIRNet needs the sensors on a regular grid (SensorArray.grid_shape); this array "
            f"of {array.n} sensors has no grid_shape — give rows/cols in the bench config "
            "or the dataset's /array@grid_shape")
    r, c = int(gs[0]), int(gs[1])
    if r < 3 or c < 3:
        raise GridError(f"PIRNet needs a grid of at least 3 × 3 sensors, got {r} × {c}")
    return r, c


def grid_image(x: torch.Tensor, grid_shape: tuple[int, int]) -> torch.Tensor:
    """(..., N, 3) row-major sensor values → (..., 3, rows, cols)."""
    r, c = grid_shape
    return x.reshape(*x.shape[:-2], r, c, 3).movedim(-1, -3)


def grid_flat(x: torch.Tensor) -> torch.Tensor:
    """(..., 3, rows, cols) → (..., N, 3), row-major."""
    return x.movedim(-3, -1).reshape(*x.shape[:-3], x.shape[-2] * x.shape[-1], 3)


@dataclass(frozen=True)
class NetConfig:
    """Hyper-parameters of the networks (stored in checkpoints)."""

    grid_shape: tuple[int, int] = (5, 5)
    variant: str = "full"
    channels: int = 64  # F_cnn / F_phy / F_fusion width (the paper's 64)
    stem_channels: int = 32
    blocks: int = 2  # residual blocks after the stem: stem→32, 32→64 (1×1 shortcut), 64→64
    mlp_hidden: int = 64
    mlp_layers: int = 3
    coord_channels: bool = True
    kernel_channels: bool = True  # also feed the unit-axis dipole fields G_x, G_y, G_z
    zero_head: bool = True  # ΔB ≡ 0 at initialisation: the untrained model is the dipole
    #: magnet-descriptor inputs of the pose branch (a shared prior, pirnet.scaling.MagnetRange;
    #: 0: a network of one magnet, as every checkpoint before the shared prior)
    n_descriptor: int = 0
    #: a per-sensor linear term: ΔB_i += W_i B_sim,i, one 3 × 3 matrix per sensor in its own
    #: axes (zero at the start): each chip's linear response error — gain, axes, shear — that
    #: the convolutions can form only approximately (False: every checkpoint before it)
    sensor_linear: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        object.__setattr__(self, "grid_shape", (int(self.grid_shape[0]), int(self.grid_shape[1])))
        object.__setattr__(self, "n_descriptor", int(self.n_descriptor))
        if self.n_descriptor < 0:
            raise ValueError(f"n_descriptor must be >= 0, got {self.n_descriptor}")
        if self.n_descriptor and self.variant == "no-physics":
            raise ValueError("the magnet descriptor enters through the pose branch, which the no-physics "
                             "variant does not have")

    @property
    def pose_inputs(self) -> int:
        """Width of the pose branch's input: the scaled pose (6) and the magnet descriptor."""
        return 6 + self.n_descriptor

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid_shape"] = list(self.grid_shape)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = dict(d)
        d["grid_shape"] = tuple(d["grid_shape"])
        return cls(**d)


class ResBlock(nn.Module):
    """Two 3×3 convs with ReLU and a shortcut (1×1 conv where the width changes)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.shortcut(x) + self.conv2(torch.relu(self.conv1(x))))


def _coords(grid_shape: tuple[int, int]) -> torch.Tensor:
    r, c = grid_shape
    gx = torch.linspace(-1.0, 1.0, r)[:, None].expand(r, c)
    gy = torch.linspace(-1.0, 1.0, c)[None, :].expand(r, c)
    return torch.stack([gx, gy])  # (2, r, c)


class Encoder(nn.Module):
    """The residual CNN branch: (P, c_in, r, c) → (P, channels, r, c). Shared by PIRNet and
    the ResNet baseline (same layer count, widths and block structure)."""

    coords: torch.Tensor  # a buffer (register_buffer): nn.Module.__getattr__ types it Tensor | Module

    def __init__(self, cfg: NetConfig, c_in: int = 3) -> None:
        super().__init__()
        self.coord_channels = cfg.coord_channels
        self.register_buffer("coords", _coords(cfg.grid_shape), persistent=False)
        c0 = c_in + (2 if cfg.coord_channels else 0)
        widths = [cfg.stem_channels] + [cfg.channels] * cfg.blocks
        self.stem = nn.Conv2d(c0, widths[0], 3, padding=1)
        self.blocks = nn.Sequential(*[ResBlock(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.out_channels = widths[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.coord_channels:
            co = self.coords.to(x.dtype).expand(*x.shape[:-3], *self.coords.shape)
            x = torch.cat([x, co], dim=-3)
        return self.blocks(torch.relu(self.stem(x)))


def _mlp(n_in: int, hidden: int, n_out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    w = n_in
    for _ in range(layers - 1):
        mods += [nn.Linear(w, hidden), nn.ReLU()]
        w = hidden
    mods += [nn.Linear(w, n_out), nn.ReLU()]
    return nn.Sequential(*mods)


class PIRNet(nn.Module):
    """ΔB (scaled) from B_sim (scaled, (P, 3, r, c)) and the pose (scaled, (P, 6))."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        ch = cfg.channels
        self.cnn = Encoder(cfg, 12 if cfg.kernel_channels else 3)
        self.use_physics = cfg.variant != "no-physics"
        self.fusion = {"no-gate": "sum", "no-gate-concat": "concat", "no-physics": "none"}.get(
            cfg.variant, "gated")
        if self.use_physics:
            self.phy = _mlp(cfg.pose_inputs, cfg.mlp_hidden, ch, cfg.mlp_layers)
        if self.fusion == "gated":
            self.gate = nn.Conv2d(2 * ch, ch, 3, padding=1)
        elif self.fusion == "concat":
            self.mix = nn.Conv2d(2 * ch, ch, 1)
        self.head = nn.Conv2d(ch, 3, 1)
        if cfg.zero_head:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)  # type: ignore[arg-type]  # Conv2d(bias=True): never None
        if cfg.sensor_linear:  # (r, c, 3, 3): sensor (r, c)'s matrix on its scaled B_sim
            self.sensor_lin = nn.Parameter(torch.zeros(*cfg.grid_shape, 3, 3))

    def features(self, b: torch.Tensor, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        """The intermediate maps: ``cnn``, ``phy`` (when used), ``sigma`` (gated) and
        ``fusion`` — for tests and for looking inside. ``pose`` (P, 6 + n_descriptor): the
        scaled pose and, for a shared prior, the magnet descriptor
        (:meth:`pirnet.scaling.Scaling.pose_in`)."""
        if pose.shape[-1] != self.cfg.pose_inputs:
            extra = (f"6 pose values and {self.cfg.n_descriptor} magnet-descriptor values (a shared prior: "
                     "bind it to a magnet, Checkpoint.for_magnet)" if self.cfg.n_descriptor else "6 pose values")
            raise ValueError(f"PIRNet's pose branch takes {extra}, got {pose.shape[-1]}")
        f_cnn = self.cnn(b)
        out = {"cnn": f_cnn}
        if not self.use_physics:
            out["fusion"] = f_cnn
            return out
        v = self.phy(pose)
        f_phy = v[..., :, None, None].expand_as(f_cnn)
        out["phy"] = f_phy
        both = torch.cat([f_cnn, f_phy], dim=-3)
        if self.fusion == "gated":
            sigma = torch.sigmoid(self.gate(both))
            out["sigma"] = sigma
            out["fusion"] = sigma * f_cnn + (1.0 - sigma) * f_phy
        elif self.fusion == "sum":
            out["fusion"] = f_cnn + f_phy
        else:
            out["fusion"] = torch.relu(self.mix(both))
        return out

    def forward(self, b: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        y = self.head(self.features(b, pose)["fusion"])
        if self.cfg.sensor_linear:
            y = y + self.sensor_term(b)
        return y

    def sensor_term(self, b: torch.Tensor) -> torch.Tensor:
        """The per-sensor linear term (..., 3, r, c) of the scaled input (its B_sim channels):
        linear in ``b``, so its tangent is the same map on the tangent."""
        w = SENSOR_LINEAR_SCALE * self.sensor_lin.to(b.dtype)
        return torch.einsum("rcab,...brc->...arc", w, b[..., :3, :, :])


#: the per-sensor term's matrices are ``SENSOR_LINEAR_SCALE × sensor_lin``: a chip's response
#: error of ~1 % is ~1 in the output's units (κ = 1 %), and Adam's steps are of the learning
#: rate whatever a parameter's size, so the factor lets the term reach it in as many steps as
#: the convolutions take to learn theirs
SENSOR_LINEAR_SCALE = 100.0


def with_sensor_linear(net: PIRNet) -> PIRNet:
    """``net`` with the per-sensor linear term (zero: the same function), its weights copied;
    ``net`` itself when it has the term already."""
    if net.cfg.sensor_linear:
        return net
    from dataclasses import replace

    out = PIRNet(replace(net.cfg, sensor_linear=True))
    missing, unexpected = out.load_state_dict(net.state_dict(), strict=False)
    if unexpected or set(missing) != {"sensor_lin"}:  # pragma: no cover - a network of another layout
        raise ValueError(f"cannot add the per-sensor term: missing {missing}, unexpected {unexpected}")
    return out.to(next(net.parameters()).dtype)


class ResNetBaseline(nn.Module):
    """Data-driven baseline (§IV-C): B_meas (scaled, (P, 3, r, c)) → pose, no physics.

    The same encoder as PIRNet's CNN branch (layer count, widths, residual blocks, coordinate
    channels), then a flatten + two-layer head to 6 numbers: the scaled position (3) and an
    unnormalised axis (3) that :meth:`pirnet.scaling.Scaling.resnet_pose` normalises.
    """

    def __init__(self, cfg: NetConfig, hidden: int = 128) -> None:
        super().__init__()
        self.cfg = cfg
        self.cnn = Encoder(cfg, 3)
        r, c = cfg.grid_shape
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(self.cnn.out_channels * r * c, hidden),
                                  nn.ReLU(), nn.Linear(hidden, 6))

    def forward(self, b: torch.Tensor) -> torch.Tensor:
        return self.head(self.cnn(b))


def build(cfg: NetConfig, kind: str = "pirnet") -> nn.Module:
    if kind == "pirnet":
        return PIRNet(cfg)
    if kind == "resnet":
        return ResNetBaseline(cfg)
    raise ValueError(f"unknown network kind {kind!r} (pirnet, resnet)")
