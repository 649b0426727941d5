"""The fine-tuning itself: a dataset prepared for it, its training rows, :func:`finetune`
(one run or several) and the fine-tuned network as the bench's forward model (:func:`pirnet_model`).

Training rows: every reading of every selected training configuration is a sample (the
paper's "temporal resampling"): its background-subtracted field is the target B_real, and
the model's input is B_sim at the configuration's *recorded* pose (the tracker's), so all
50 readings of a configuration share one input and differ in their noise. Saturated or
invalid readings are masked out of the loss (:func:`calib.data.frames.prepare_readings`).
Early stopping watches the data loss on the validation configurations' burst means (the
noise-free target the training converges to, up to its σ/√50 noise), and the best epoch's
weights are kept.

With the physics of a diagnosis (``prepare(ds, physics)``) the correction is added to that
physics instead of the point dipole: the network learns ``B_real − B_physics``, what the
diagnosis left unexplained, and the diagnosis' registration effects (magnet offset,
magnetic axis) correct the recorded poses the model is trained and scored on, as
``calib localize --physics`` does.

From a shared prior (a pretraining over a range of magnets, ``calib pretrain --corpus
inventory``) the network is first bound to the dataset's magnet
(:meth:`pirnet.pirnet_model.Checkpoint.for_magnet`: its descriptor is fixed in the scaling);
the fine-tuned checkpoint then belongs to that magnet alone.

The command around it (inputs read and checked, the judgement against the base, the files
written) is :mod:`calib.learning.finetune`'s.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from calib.data.dataset import Dataset
from calib.data.frames import prepare_readings, register_ground_truth
from calib.data.subsets import Subset
from calib.learning.gain import shrink_factor, shrink_head, validation_output
from pirnet.augmented import Physics
from pirnet.dipole import dipole_field
from pirnet.forward import DipoleModel, ForwardModel
from pirnet.network import PIRNet, require_grid, with_sensor_linear
from pirnet.pirnet_model import Checkpoint, PIRNetModel, check_compatible
from pirnet.scaling import Scaling, kernel_fields
from pirnet.training import FieldSet, TrainConfig, TrainLog, field_set, fit_pirnet

#: the paper's weight of the pseudo-divergence penalty (eq. 5); the fine-tuning default is 0:
#: the residual a bench leaves is mostly per sensor (gains, axes, a chip's nonlinearity), which
#: the smoothness prior works against — 0 was better at 20, 50 and 100 % on the dipole once the
#: magnet is registered, and on the diagnosed physics of sim-remainder.toml (docs/pirnet.md,
#: "The paper's recipe on our bench"); ``--lambda-pdiv 0.1`` is the paper's setting
PAPER_LAMBDA_PDIV = 0.1
FINETUNE_DEFAULTS = TrainConfig(epochs=800, batch_size=32, lr=1e-3, lambda_pdiv=0.0, patience=150,
                                max_time_s=110.0)


@dataclass
class Prepared:
    """A dataset as the training and the evaluation use it (all SI, float64)."""

    pose: np.ndarray  # (C, 6) recorded poses (re-registered by the physics, when it has that)
    B: np.ndarray  # (C, S, N, 3) background-subtracted readings
    valid: np.ndarray  # (C, S, N, 3)
    Bm: np.ndarray  # (C, N, 3) burst means
    valid_m: np.ndarray  # (C, N, 3)
    noise_m: np.ndarray | None  # (C, N, 3) σ of the burst means
    B_sim: np.ndarray  # (C, N, 3) dipole at the recorded poses
    kernel: np.ndarray  # (C, 3, N, 3) unit-axis dipole fields at the recorded positions
    moment: float
    ds: Dataset
    base: ForwardModel  # what ΔB is added to: the point dipole or the diagnosed physics
    B_base: np.ndarray  # (C, N, 3) the base at ``pose``
    physics: Physics | None = None  # as diagnosed (with its registration effects)
    notes: list[str] = field(default_factory=list)

    @property
    def n_configs(self) -> int:
        return self.pose.shape[0]

    @property
    def base_name(self) -> str:
        """What PIRNet corrects, in words: "the point dipole" or "the diagnosed physics"."""
        return "the point dipole" if self.physics is None else "the diagnosed physics"

    @property
    def shift(self) -> np.ndarray:
        """B_base − B_sim (C, N, 3): subtracted from the targets, so the network (whose
        output is added to B_sim in its training loss) learns B_real − B_base."""
        return self.B_base - self.B_sim


def prepare(ds: Dataset, physics: Physics | None = None) -> Prepared:
    """``ds`` for fine-tuning and scoring; with ``physics`` (a diagnosis of this bench) as
    the base of the correction, its registration effects applied to the recorded poses."""
    require_grid(ds.array)
    r = prepare_readings(ds)
    C = ds.n_configs
    moment = ds.magnet.nominal_moment_Am2
    pose, notes = np.array(ds.pose, dtype=np.float64), []
    base: ForwardModel = DipoleModel(ds.array, moment)
    if physics is not None:
        pose, note = register_ground_truth(ds, physics, pose, np.arange(C))
        notes += [note] if note else []
        base = physics.for_localization()
    B_sim = dipole_field(pose, ds.array.positions, moment, ds.array.rotations)
    K = kernel_fields(pose, ds.array.positions, moment, ds.array.rotations)
    B_base = B_sim if physics is None else base.field(pose)
    return Prepared(pose, r.B, r.valid, r.B_mean, r.count > 0, r.noise_mean_T, B_sim, K, moment, ds,
                    base, B_base, physics, notes)


def sample_rows(prep: Prepared, configs, scaling: Scaling, dtype=torch.float32, *,
                kernel: bool = False) -> FieldSet:
    """One row per reading of ``configs``."""
    c = np.asarray(configs, int)
    S = prep.B.shape[1]
    rows = np.repeat(c, S)
    target = prep.B[c] - prep.shift[c][:, None]
    return field_set(scaling, prep.pose[rows], prep.B_sim[rows], target.reshape(-1, *prep.B.shape[2:]),
                     prep.valid[c].reshape(-1, *prep.valid.shape[2:]), rows, dtype,
                     prep.kernel[rows] if kernel else None)


def mean_rows(prep: Prepared, configs, scaling: Scaling, dtype=torch.float32, *,
              kernel: bool = False, weighted: bool = False) -> FieldSet:
    """One row per configuration (burst means). ``weighted``: each reading component
    weighs by the number of valid readings averaged into it — the loss is then that of
    training on every reading (see :func:`finetune`) up to a constant."""
    c = np.asarray(configs, int)
    w = prep.valid[c].sum(axis=1).astype(np.float64) if weighted else prep.valid_m[c]
    return field_set(scaling, prep.pose[c], prep.B_sim[c], prep.Bm[c] - prep.shift[c], w, c, dtype,
                     prep.kernel[c] if kernel else None)


@dataclass
class Finetuned:
    net: torch.nn.Module
    checkpoint: Checkpoint  # the pretrained one it started from (a shared prior: bound to the magnet)
    log: TrainLog
    train_config: TrainConfig
    subset: Subset
    seconds: float
    evaluation: dict = field(default_factory=dict)
    shrink: float = 1.0  # the factor ΔB was scaled by (calib.learning.gain.shrink_factor)
    more_subsets: list = field(default_factory=list)  # the subsets of the further runs, in order
    gain_over_base: dict | None = None  # calib.learning.gain.compare_to_base, with what was written


def finetune(ck: Checkpoint, prep: Prepared, sub: Subset, cfg: TrainConfig | None = None, *,
             rows: str = "mean", progress=None, max_survey_move_m: float | None = None,
             more: Sequence[tuple[Prepared, Subset]] = (), sensor_linear: bool = False) -> Finetuned:
    """Fine-tune a copy of ``ck``'s network on ``sub``'s training configurations (and on those
    of each further run of ``more``, each on its own survey; early stopping and the shrinkage
    on every run's validation configurations together).

    Every valid reading of a training configuration is a sample with the configuration's
    B_sim and pose as input. Those inputs are the same for all the readings of a
    configuration, so Σ_s w_s (f − y_s)² = n (f − ȳ)² + const: ``rows="mean"`` (default)
    trains on the burst mean weighted by its count n — the same objective and gradient as
    one row per reading, without the minibatch noise of the readings' own noise and 50×
    cheaper per epoch. ``rows="samples"`` materialises one row per reading. ``sensor_linear``:
    add the per-sensor linear term (:class:`pirnet.network.NetConfig`) to a network without it
    (zero at the start: the same model)."""
    if rows not in ("mean", "samples"):
        raise ValueError(f"rows must be 'mean' or 'samples', got {rows!r}")
    import copy

    parts = [(prep, sub), *more]
    for p, _ in parts:
        check_compatible(ck, p.ds.array, p.ds.magnet, what=p.ds.path or "the dataset",
                         array_id=p.ds.attrs.get("array_id"), max_survey_move_m=max_survey_move_m)
    ck = ck.for_magnet(prep.ds.magnet)  # a shared prior: this magnet's descriptor from now on
    cfg = cfg or FINETUNE_DEFAULTS
    if ck.variant == "no-pdiv":
        cfg = replace(cfg, lambda_pdiv=0.0)
    t0 = time.perf_counter()
    if sensor_linear and isinstance(ck.net, PIRNet) and not ck.net_config.sensor_linear:
        grown = with_sensor_linear(ck.net)
        ck = replace(ck, net=grown, net_config=grown.cfg)
    net = copy.deepcopy(ck.net).float().train()
    kern = ck.net_config.kernel_channels
    train = concat_sets([sample_rows(p, s.train, ck.scaling, kernel=kern) if rows == "samples"
                         else mean_rows(p, s.train, ck.scaling, kernel=kern, weighted=True) for p, s in parts])
    val = concat_sets([mean_rows(p, s.val, ck.scaling, kernel=kern) for p, s in parts if s.val])
    # the pseudo-divergence on the first run's grid (a re-survey turns the sensors by a few
    # degrees at most: the smoothness prior does not depend on it)
    log = fit_pirnet(net, ck.scaling, train, val, cfg, pitch_m=prep.ds.array.pitch_m,
                     rotations=prep.ds.array.rotations, progress=progress)
    alpha = 1.0
    if val is not None and len(val):  # shrinkage: ΔB scaled by the α that fits the validation best
        alpha = shrink_factor(*validation_output(net, val))
        shrink_head(net, alpha)
    return Finetuned(net, ck, log, cfg, sub, time.perf_counter() - t0, shrink=alpha,
                     more_subsets=[s for _, s in more])


def concat_sets(sets: list[FieldSet]) -> FieldSet | None:
    """Rows of several runs as one set (None for none); a missing mask is all ones."""
    if not sets:
        return None
    if len(sets) == 1:
        return sets[0]
    masks = None
    if any(s.mask is not None for s in sets):
        masks = torch.cat([torch.ones_like(s.target) if s.mask is None else s.mask.to(s.target.dtype)
                           for s in sets])
    return FieldSet(torch.cat([s.b for s in sets]), torch.cat([s.pose for s in sets]), torch.cat([s.s for s in sets]),
                    torch.cat([s.target for s in sets]), masks, np.concatenate([s.group for s in sets]))


def pirnet_model(net, ck: Checkpoint, prep: Prepared, dtype=torch.float64) -> PIRNetModel:
    """``net`` with ``ck``'s scaling as the forward model of ``prep``'s bench (a shared prior
    bound to the dataset's magnet first)."""
    ck = ck.for_magnet(prep.ds.magnet)
    return PIRNetModel(prep.ds.array, prep.moment, net, ck.scaling, base=prep.base, dtype=dtype)
