"""Losses (paper eqs. 3–5), the training rows and the training loops of PIRNet and the ResNet baseline.

The tensors' scaling is :mod:`pirnet.scaling`'s (:class:`~pirnet.scaling.Scaling`); the
ResNet baseline's rows and its pose predictions are :mod:`pirnet.resnet_pose`'s.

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
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from .network import grid_flat, grid_image
from .resnet_pose import PoseSet
from .scaling import Scaling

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
