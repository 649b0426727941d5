"""`calib finetune`: adapt a pretrained PIRNet to a bench from a few of its configurations.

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

Evaluation (:func:`evaluate_pirnet`): on burst means, the field residual RMS at the
recorded pose before (``B − B_base``: the dipole or the physics) and after (``B − B_corr``)
correction, and the pose
errors of PIRNet-in-the-Loop, ``lm.solve(PIRNetModel, B)``, against the recorded (or
re-registered) poses.
From a shared prior (a pretraining over a range of magnets, ``calib pretrain --corpus
inventory``) the network is first bound to the dataset's magnet
(:meth:`pirnet.pirnet_model.Checkpoint.for_magnet`: its descriptor is fixed in the scaling);
the fine-tuned checkpoint then belongs to that magnet alone.

The data-driven ResNet baseline (:func:`train_resnet`, :func:`evaluate_resnet`) learns
the pose directly from single readings of the same configurations (no pretraining, no
physics branch, no L_p-div) and is scored on the same burst means.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from calib.data.dataset import Dataset, read_dataset
from calib.data.files import atomic_path, check_output, sha256_file, write_json
from calib.data.frames import prepare_readings, register_ground_truth
from calib.data.subsets import Subset, SubsetError, check_subset_matches, read_subset, select_dataset
from calib.diagnosis.files import fitted_on_configs, fitted_on_file, physics_for_dataset
from calib.learning.gain import compare_to_base, errors_per_config, shrink_factor, shrink_head, validation_output
from pirnet import lm
from pirnet.augmented import Physics
from pirnet.dipole import dipole_field
from pirnet.forward import DipoleModel, ForwardModel
from pirnet.metrics import orientation_error_deg, position_error, summarize
from pirnet.network import NetConfig, PIRNet, ResNetBaseline, require_grid, with_sensor_linear
from pirnet.pirnet_model import (
    Checkpoint,
    CheckpointError,
    PIRNetModel,
    check_compatible,
    load_checkpoint,
    save_checkpoint,
)
from pirnet.training import (
    FieldSet,
    Scaling,
    TrainConfig,
    TrainLog,
    field_set,
    fit_pirnet,
    fit_resnet,
    kernel_fields,
    pose_set,
    predict_pose,
)
from pirnet.workspace import outside_note

#: the paper's weight of the pseudo-divergence penalty (eq. 5); the fine-tuning default is 0:
#: the residual a bench leaves is mostly per sensor (gains, axes, a chip's nonlinearity), which
#: the smoothness prior works against — 0 was better at 20, 50 and 100 % on the dipole once the
#: magnet is registered, and on the diagnosed physics of sim-remainder.toml (docs/pirnet.md,
#: "The paper's recipe on our bench"); ``--lambda-pdiv 0.1`` is the paper's setting
PAPER_LAMBDA_PDIV = 0.1
FINETUNE_DEFAULTS = TrainConfig(epochs=800, batch_size=32, lr=1e-3, lambda_pdiv=0.0, patience=150,
                                max_time_s=110.0)
# budgeted by epochs, not seconds (~2.3 s an epoch at 100 % on one thread): the cosine
# schedule then runs to its end and the result does not depend on how busy the machine is
RESNET_DEFAULTS = TrainConfig(epochs=50, batch_size=256, lr=2e-3, lambda_pdiv=0.0, patience=25,
                              max_time_s=None, weight_decay=1e-5)



def finetune_config(*, seed: int, epochs: int | None = None, max_time_s: float | None = None,
                    lambda_pdiv: float | None = None) -> TrainConfig:
    """:data:`FINETUNE_DEFAULTS` with ``seed`` and the settings given (None: the default's)."""
    given = {"epochs": epochs, "max_time_s": max_time_s, "lambda_pdiv": lambda_pdiv}
    return replace(FINETUNE_DEFAULTS, seed=seed, **{k: v for k, v in given.items() if v is not None})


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


def field_rms_uT(prep: Prepared, model=None, configs=None) -> float:
    """RMS over valid readings of B_mean − (B_base or B_corr) at the recorded poses, µT."""
    c = np.arange(prep.n_configs) if configs is None else np.asarray(configs, int)
    pred = prep.B_base[c] if model is None else model.field(prep.pose[c])
    r = np.where(prep.valid_m[c], prep.Bm[c] - pred, 0.0)
    return float(np.sqrt((r ** 2).sum() / max(prep.valid_m[c].sum(), 1)) * 1e6)


def _pose_summary(est: np.ndarray, gt: np.ndarray) -> dict:
    pe = position_error(est, gt) * 1e3
    oe = orientation_error_deg(est, gt)
    return {"pos_err_mm": summarize(pe), "ori_err_deg": summarize(oe)}


LOOP_OPTIONS = lm.LMOptions(chi2_accept=float("inf"))
# a float32 network rounds B_corr at ~1e-7 of ΔB: the cost cannot settle to 1e-12, so the
# solve ends on a relative decrease of 1e-7 (≪ the noise: the pose moves by ≪ its CRLB)
LOOP_OPTIONS_F32 = lm.LMOptions(chi2_accept=float("inf"), ftol=1e-7)


def localize_with(model, prep: Prepared, configs=None, *, warm: np.ndarray | None = None,
                  options: lm.LMOptions | None = None) -> tuple[lm.LMResult, float]:
    """LM on the burst means of ``configs`` with ``model``; ``warm`` (P, 6) start poses."""
    c = np.arange(prep.n_configs) if configs is None else np.asarray(configs, int)
    t0 = time.perf_counter()
    res = lm.solve(model, prep.Bm[c], noise_T=None if prep.noise_m is None else prep.noise_m[c],
                   valid=prep.valid_m[c], x0=warm, options=options or lm.LMOptions())
    return res, time.perf_counter() - t0


def evaluate_pirnet(model, prep: Prepared, configs=None, *, loop: bool = True) -> dict:
    """Field RMS before (the base) / after (``model``) and (``loop``) the pose errors of LM
    on ``model`` (None: on the base alone) on burst means.

    Each frame's LM on B_corr starts from the point-dipole LM solution (through the base's
    when that is the diagnosed physics; the cold-start seeds follow only if it does not
    converge): a solve from the seeds as well would be ~3× slower, since with a model error
    far above the noise no start reaches the χ² that ends the search early."""
    c = np.arange(prep.n_configs) if configs is None else np.asarray(configs, int)
    out = {"n": int(c.size), "field_rms_uT_before": field_rms_uT(prep, None, c),
           "field_rms_uT_after": field_rms_uT(prep, model, c) if model is not None else None}
    if loop:
        res, secs = localize_with(DipoleModel(prep.ds.array, prep.moment), prep, c)
        if prep.physics is not None:
            out["dipole"] = _pose_summary(res.pose, prep.pose[c])  # against the same poses
            res, secs = localize_with(prep.base, prep, c, warm=res.pose, options=LOOP_OPTIONS)
        if model is not None:
            f32 = getattr(model, "dtype", torch.float64) == torch.float32
            res, secs = localize_with(model, prep, c, warm=res.pose,
                                      options=LOOP_OPTIONS_F32 if f32 else LOOP_OPTIONS)
        out.update(_pose_summary(res.pose, prep.pose[c]))
        out.update({"converged_fraction": float(res.converged.mean()),
                    "median_iterations": float(np.median(res.iterations)),
                    "lm_seconds": secs, "lm_residual_rms_uT": float(np.median(res.rms_T) * 1e6)})
    return out


# --------------------------------------------------------------------------------------
# the data-driven baseline


def resnet_scaling(prep: Prepared, like: Scaling | None = None) -> Scaling:
    if like is not None:
        return like
    p = prep.pose[:, :3]
    lo, hi = p.min(0), p.max(0)
    return Scaling(grid_shape=require_grid(prep.ds.array), pos_center_m=tuple((lo + hi) / 2),
                   pos_half_range_m=tuple(np.maximum((hi - lo) / 2, 1e-3)))


def reading_means(prep: Prepared, configs, readings: slice) -> tuple[np.ndarray, np.ndarray]:
    """Burst means over ``readings`` of ``configs`` (valid readings only) and their mask."""
    c = np.asarray(configs, int)
    B, v = prep.B[c][:, readings], prep.valid[c][:, readings]
    n = v.sum(axis=1)
    return np.where(v, B, 0.0).sum(axis=1) / np.maximum(n, 1), n > 0


def train_resnet(prep: Prepared, sub: Subset, scaling: Scaling, cfg: TrainConfig | None = None, *,
                 net_config: NetConfig | None = None, progress=None, readings: slice = slice(None),
                 val_readings: slice | None = None) -> tuple[ResNetBaseline, TrainLog, float]:
    """The ResNet baseline from scratch on ``sub``: single readings in, recorded pose out.

    ``readings`` selects the readings of each training configuration that are trained on
    (default all); early stopping watches the validation configurations' burst means, over
    ``val_readings`` only when given."""
    cfg = cfg or RESNET_DEFAULTS
    t0 = time.perf_counter()
    tr = np.asarray(sub.train, int)
    Btr, vtr = prep.B[tr][:, readings], prep.valid[tr][:, readings]
    rows = np.repeat(tr, Btr.shape[1])
    train = pose_set(scaling, Btr.reshape(-1, *prep.B.shape[2:]), prep.pose[rows],
                     vtr.reshape(-1, *prep.valid.shape[2:]))
    va = np.asarray(sub.val, int)
    val = None
    if va.size:
        Bv, vv = ((prep.Bm[va], prep.valid_m[va]) if val_readings is None
                  else reading_means(prep, va, val_readings))
        val = pose_set(scaling, Bv, prep.pose[va], vv)
    torch.manual_seed(cfg.seed)
    net = ResNetBaseline(net_config or NetConfig(grid_shape=scaling.grid_shape))
    log = fit_resnet(net, scaling, train, val, cfg, progress=progress)
    return net, log, time.perf_counter() - t0


def evaluate_resnet(net, scaling: Scaling, prep: Prepared, configs=None, *,
                    readings: slice | None = None) -> dict:
    """Pose errors of the ResNet on burst means (over ``readings`` only, when given)."""
    c = np.arange(prep.n_configs) if configs is None else np.asarray(configs, int)
    t0 = time.perf_counter()
    Bm, vm = (prep.Bm[c], prep.valid_m[c]) if readings is None else reading_means(prep, c, readings)
    est = predict_pose(net, scaling, Bm, vm)
    out = {"n": int(c.size), "seconds": time.perf_counter() - t0}
    out.update(_pose_summary(est, prep.pose[c]))
    return out


# --------------------------------------------------------------------------------------
# files


def log_paths(out: str | os.PathLike) -> tuple[Path, Path]:
    """``models/x.pt`` → (``models/x.log.json``, ``models/x.png``)."""
    out = Path(out)
    return out.with_suffix(".log.json"), out.with_suffix(".png")


def plot_log(path: str | os.PathLike, log: TrainLog, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    ax.plot(log.epochs, log.train_loss, label="train (L_data + λ·L_p-div)")
    ax.plot(log.epochs, log.train_data, "--", label="train L_data", alpha=0.7)
    if log.val_loss:
        ax.plot(log.epochs, log.val_loss, label="validation L_data (burst means)")
    if log.best_epoch:
        ax.axvline(log.best_epoch, color="grey", lw=0.8, ls=":", label=f"best epoch {log.best_epoch}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (scaled units: (ΔB / (κ·s))²)")
    ax.set_title(title or "fine-tuning")
    ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)


LOG_SCHEMA = "pirnet-finetune-log/1"  # <model>.log.json


def input_files(**paths: str | os.PathLike | None) -> dict:
    """``role=path`` → ``{"<role>_path": path, "<role>_sha256": its sha256}`` for each path
    given (None: left out): the files a checkpoint was made from."""
    out: dict = {}
    for role, path in paths.items():
        if path is not None:
            out[f"{role}_path"], out[f"{role}_sha256"] = os.fspath(path), sha256_file(path)
    return out


def save_finetuned(out: str | os.PathLike, ft: Finetuned, prep: Prepared, data_path: str,
                   data_sha256: str, *, inputs: dict | None = None, runs: list[dict] | None = None) -> dict:
    """Checkpoint + ``.log.json`` (schema ``pirnet-finetune-log/1``) + loss-curve ``.png``
    beside it; returns the log dict. ``inputs``: the other files it was made from, as
    :func:`input_files` gives them (``pretrained_path`` / ``pretrained_sha256``, and
    ``physics_…``, ``subset_…`` when those were used); ``runs``: every run fine-tuned on
    (``data_path``, ``data_sha256``, ``subset``), the first being ``data_path``'s."""
    ck = ft.checkpoint
    meta = {"stage": "finetuned", "variant": ck.variant, "array_id": prep.ds.attrs.get("array_id") or None,
            "workspace": ck.workspace.to_dict(),
            "physics": None if prep.physics is None else prep.physics.to_json(),
            "pretrained": {"path": ck.path, "corpus": ck.meta.get("corpus"),
                           "data_sha256": ck.meta.get("data_sha256"),
                           "shared_prior": ck.meta.get("shared_prior")},
            "data_sha256": data_sha256, "data_path": data_path, **(inputs or {}), "subset": ft.subset.to_dict(),
            "train_config": ft.train_config.to_dict(), "train_log": ft.log.to_dict(),
            "seconds": ft.seconds, "evaluation": ft.evaluation, "shrink": ft.shrink,
            "gain_over_base": ft.gain_over_base,
            "runs": runs or [{"data_path": data_path, "data_sha256": data_sha256, "subset": ft.subset.to_dict()}]}
    with atomic_path(out) as tmp:
        save_checkpoint(tmp, ft.net, kind="pirnet", net_config=ck.net_config, scaling=ck.scaling,
                        array=prep.ds.array, magnet=prep.ds.magnet, meta=meta)
    js, png = log_paths(out)
    log = {"schema": LOG_SCHEMA, "model": os.fspath(out), **meta}
    write_json(js, log)
    subs = [ft.subset, *ft.more_subsets]
    n_tr, n_va = sum(len(x.train) for x in subs), sum(len(x.val) for x in subs)
    plot_log(png, ft.log, f"fine-tuning on {n_tr} + {n_va} configurations"
                          + (f" of {len(subs)} runs" if len(subs) > 1 else "")
                          + f" ({ft.subset.strategy}, {ft.subset.fraction:g})")
    return log


# --------------------------------------------------------------------------------------
# the command: calib finetune


@dataclass
class RunPart:
    """One run of a ``calib finetune``: its file, its prepared data and its configurations."""

    data: Path
    prep: Prepared
    subset: Subset
    physics_saw_validation: bool = False  # the physics was fitted on validation configurations too


@dataclass
class FinetuneJob:
    """A checked ``calib finetune``: every input read and found consistent, the output
    path checked, before any training starts. Several runs of one bench: ``runs`` in the
    order given (the first's survey is the checkpoint's)."""

    checkpoint: Checkpoint
    runs: list[RunPart]
    out: Path
    base_label: str  # what PIRNet corrects, as the score table names it
    made_folder: bool = False  # the checkpoint's folder did not exist and was made
    inputs: dict = field(default_factory=dict)  # input_files(): data, pretrained, physics, subset
    max_survey_move_m: float | None = None  # the re-survey tolerance (None: pirnet.survey's)
    sensor_linear: bool = True  # add the per-sensor linear term to a prior without it

    @property
    def data(self) -> Path:
        return self.runs[0].data

    @property
    def prep(self) -> Prepared:
        return self.runs[0].prep

    @property
    def subset(self) -> Subset:
        return self.runs[0].subset

    @property
    def physics_saw_validation(self) -> bool:
        return any(r.physics_saw_validation for r in self.runs)


def default_model_path(ds: Dataset) -> Path:
    """``models/<magnet id>.pt`` (the magnet's shape when the dataset names no id), the
    id reduced to characters that are safe in a file name."""
    mid = str(ds.attrs.get("magnet_id") or ds.magnet.shape)
    return Path("models") / f"{''.join(c if c.isalnum() or c in '-_.' else '_' for c in mid)}.pt"


def finetune_job(pretrained: str | os.PathLike, data: str | os.PathLike | Sequence[str | os.PathLike], *,
                 fraction: float | None = None, subset: str | os.PathLike | None = None,
                 out: str | os.PathLike | None = None, physics: str | os.PathLike | None = None,
                 overwrite: bool = True, max_survey_move_m: float | None = None,
                 sensor_linear: bool = True) -> FinetuneJob:
    """Read and check what ``calib finetune`` needs: the pretrained PIRNet, the dataset(s)
    (runs of the same array and magnet, each on its own survey), the configurations (one
    run: exactly one of ``subset``, a file from ``calib select``, or ``fraction``, a
    ``spread`` subset with seed 0; several runs: ``fraction`` of each run, default all of
    it, a fifth of them for early stopping), the diagnosed ``physics`` to correct (default:
    the point dipole; a joint physics of the runs applies to each by the survey rule), and
    the checkpoint path ``out`` (default :func:`default_model_path`; its folder is created,
    ``job.made_folder`` says so; an existing checkpoint is replaced only with
    ``overwrite``). A prior of another survey of the dataset's array is used on the
    dataset's survey (``max_survey_move_m``: the tolerance, :mod:`pirnet.survey`).
    ``sensor_linear``: add the per-sensor linear term to a prior without it."""
    ck = load_checkpoint(pretrained)
    if ck.kind != "pirnet":
        raise CheckpointError(f"{pretrained}: a {ck.kind} checkpoint cannot be fine-tuned as PIRNet")
    paths = [Path(data)] if isinstance(data, (str, os.PathLike)) else [Path(d) for d in data]
    several = len(paths) > 1
    if several and subset is not None:
        raise SubsetError("--subset is for one run; with several runs give --fraction (of each run) or nothing "
                          "(every configuration, a fifth for early stopping)")
    if len({p.resolve() for p in paths}) < len(paths):
        raise SubsetError("the same run is given twice: each run is fine-tuned on once")
    runs: list[RunPart] = []
    for path in paths:
        ds = read_dataset(str(path))
        notes = check_compatible(ck, ds.array, ds.magnet, what=str(path), array_id=ds.attrs.get("array_id"),
                                 max_survey_move_m=max_survey_move_m)
        if runs:
            _same_bench(runs[0].prep.ds, ds, runs[0].data, path)
        if subset is not None:
            sub = read_subset(subset)
            check_subset_matches(sub, path, ds.n_configs, where=str(subset))
        else:
            sub = select_dataset(path, 1.0 if fraction is None else fraction, "spread", 0, poses=ds.pose)
        phys, saw_val = None, False
        if physics is not None:
            transfer = physics_for_dataset(physics, ds, max_survey_move_m=max_survey_move_m)
            phys = transfer.physics
            fitted = fitted_on_configs(physics)
            saw_val = fitted_on_file(physics, path) and (fitted is None or bool(set(fitted) & set(sub.val)))
        prep = prepare(ds, phys)
        prep.notes[:0] = notes + (transfer.notes if physics is not None else [])
        outside = outside_note(ck.workspace, ds.pose, str(pretrained), str(path))
        if outside:
            prep.notes.append(outside + "; calib pretrain --like DATASET makes a prior for the data's workspace")
        runs.append(RunPart(path, prep, sub, saw_val))
    out = Path(out) if out is not None else default_model_path(runs[0].prep.ds)
    if out.parent.is_dir():
        check_output(out, overwrite=overwrite, option="--out")
    made = not out.parent.is_dir()
    out.parent.mkdir(parents=True, exist_ok=True)
    inputs = input_files(data=paths[0], pretrained=pretrained, physics=physics, subset=subset)
    return FinetuneJob(ck, runs, out, "dipole LM" if physics is None else f"LM on {physics}", made, inputs,
                       max_survey_move_m, sensor_linear)


def _same_bench(first: Dataset, ds: Dataset, first_path, path) -> None:
    """Several runs must be of one array and one magnet (the ids, where both name them)."""
    for key, what in (("array_id", "array"), ("magnet_id", "magnet")):
        a, b = first.attrs.get(key), ds.attrs.get(key)
        if a and b and a != b:
            raise SubsetError(f"{path}: another {what} ({key} {b!r}) than {first_path} ({a!r}): fine-tune the runs of "
                              "one bench together")


CV_FOLDS = 5  # a subset of every configuration is judged by this many folds
#: configurations closer than this to one training saw count as seen: the judgement is on
#: positions the network never saw (another axis at a trained position is easier than a new
#: place, and a plan with several axes per position would flatter the model otherwise)
SAME_POSITION_M = 1e-3


def position_groups(pose: np.ndarray) -> np.ndarray:
    """(C,) a group id per configuration: configurations within :data:`SAME_POSITION_M` of each
    other share one (the first of them names it)."""
    p = np.asarray(pose, float)[:, :3]
    gid = np.full(len(p), -1)
    for i in range(len(p)):
        if gid[i] < 0:
            near = (gid < 0) & (np.linalg.norm(p - p[i], axis=1) <= SAME_POSITION_M)
            gid[near] = i
    return gid


def held_out_configs(prep: Prepared, sub: Subset) -> np.ndarray:
    """The configurations of the run at positions the subset did not select (empty: none)."""
    seen = sorted(set(sub.train) | set(sub.val))
    rest = np.array([c for c in range(prep.n_configs) if c not in set(seen)], dtype=int)
    if rest.size == 0 or not seen:
        return rest
    d = np.linalg.norm(prep.pose[rest, None, :3] - prep.pose[None, seen, :3], axis=-1).min(axis=1)
    return rest[d > SAME_POSITION_M]


def fold_errors(ck: Checkpoint, prep: Prepared, sub: Subset, cfg: TrainConfig | None, *, k: int = CV_FOLDS,
                max_survey_move_m: float | None = None, status=None, sensor_linear: bool = True) -> dict:
    """A subset of (nearly) every configuration judged by ``k``-fold cross-validation, the folds
    by position (:func:`position_groups`): each fold's configurations scored by a fine-tuning
    on the subset without any configuration at their positions. The errors pooled."""
    groups = position_groups(prep.pose)
    ids = np.unique(groups)
    rng = np.random.default_rng([0, 31])
    pooled: dict[str, list] = {}
    for f, part_ids in enumerate(np.array_split(rng.permutation(ids), k)):
        fold = np.flatnonzero(np.isin(groups, part_ids))
        if status:
            status(f"cross-validating: fold {f + 1}/{k}…")
        out = set(int(c) for c in fold)
        part = replace(sub, train=[c for c in sub.train if c not in out], val=[c for c in sub.val if c not in out])
        ft = finetune(ck, prep, part, cfg, max_survey_move_m=max_survey_move_m, sensor_linear=sensor_linear)
        e = errors_per_config(pirnet_model(ft.net, ft.checkpoint, prep, torch.float32), prep, fold)
        for key, v in e.items():
            pooled.setdefault(key, []).append(v)
    return {key: np.concatenate(v) for key, v in pooled.items()}


def _decide(ft: Finetuned, g: dict | None, keep_if_no_gain: bool) -> dict | None:
    """Record the comparison ``g`` in ``ft`` and, without a gain, reset the network to its
    base (ΔB ≡ 0) unless ``keep_if_no_gain``."""
    if g is not None:
        g["shrink"] = ft.shrink
        if g["improves"] or keep_if_no_gain:
            g["written"] = "the fine-tuned network"
        else:
            shrink_head(ft.net, 0.0)
            g["written"] = "its base (the correction set to zero: no gain was shown)"
    ft.gain_over_base = g
    return g


def judge(ft: Finetuned, prep: Prepared, base_label: str, *, keep_if_no_gain: bool = False,
          cv: dict | None = None) -> dict | None:
    """Compare ``ft``'s network with its base on the configurations of its run it never saw
    (:func:`held_out_configs`), or — for a subset of every configuration — on the folds of
    ``cv`` (:func:`fold_errors`), by :func:`calib.learning.gain.compare_to_base`; without a gain
    the network is reset to its base (ΔB ≡ 0) unless ``keep_if_no_gain``. The record (also in
    ``ft.gain_over_base``) says what was written."""
    configs = held_out_configs(prep, ft.subset)
    if configs.size >= 2 * CV_FOLDS or (configs.size and cv is None):
        model = pirnet_model(ft.net, ft.checkpoint, prep, torch.float32)
        g = compare_to_base(errors_per_config(model, prep, configs),
                            measured_on="held-out configurations (at positions training never saw)",
                            base_label=base_label)
    elif cv is not None:
        g = compare_to_base(cv, measured_on=f"held-out folds ({CV_FOLDS} folds by position: each scored by a "
                                            "fine-tuning that never saw its positions)", base_label=base_label)
    else:
        g = None
    return _decide(ft, g, keep_if_no_gain)


def withheld_run_errors(job: FinetuneJob, cfg: TrainConfig | None, *, status=None) -> tuple[dict, list[dict]]:
    """Leave one run out: for each run, a fine-tuning on the others scores every configuration
    of it (:func:`calib.learning.gain.errors_per_config`). The errors pooled over the runs, and
    each run's own comparison."""
    pooled: dict[str, list] = {}
    per_run = []
    for i, r in enumerate(job.runs):
        if status:
            status(f"leaving out run {i + 1}/{len(job.runs)} ({r.data.name})…")
        others = [o for j, o in enumerate(job.runs) if j != i]
        ft = finetune(job.checkpoint, others[0].prep, others[0].subset, cfg, max_survey_move_m=job.max_survey_move_m,
                      more=[(o.prep, o.subset) for o in others[1:]], sensor_linear=job.sensor_linear)
        e = errors_per_config(pirnet_model(ft.net, ft.checkpoint, r.prep, torch.float32), r.prep,
                              np.arange(r.prep.n_configs))
        for k, v in e.items():
            pooled.setdefault(k, []).append(v)
        g = compare_to_base(e, measured_on="its configurations", base_label=r.prep.base_name)
        per_run.append({"data": os.fspath(r.data), "n_configs": g["n_configs"], "position": g["position"],
                        "field": g["field"], "improves": g["improves"], "shrink": ft.shrink,
                        "best_epoch": ft.log.best_epoch})
    return {k: np.concatenate(v) for k, v in pooled.items()}, per_run


def validation_scores(ft: Finetuned, data) -> list[dict]:
    """The scores of :func:`run_finetune` on the validation configurations, one
    ``{"data", "validation", "base_validation"}`` per run (``data``: the first run's dataset);
    none when they were not scored."""
    if ft.evaluation.get("runs"):
        return ft.evaluation["runs"]
    if ft.evaluation.get("validation"):
        return [{"data": str(data), "validation": ft.evaluation["validation"],
                 "base_validation": ft.evaluation["base_validation"]}]
    return []


def run_finetune(job: FinetuneJob, cfg: TrainConfig | None = None, *, evaluate: bool = True,
                 progress=None, status=None, keep_if_no_gain: bool = False) -> Finetuned:
    """Fine-tune ``job`` (every run together), judge it against its base on what it never saw
    (``evaluate``: one run — :func:`judge` on its configurations outside the subset, or by
    cross-validation when the subset took every one (:func:`fold_errors`); several —
    every run scored by a fine-tuning without it, :func:`withheld_run_errors`; a network that
    shows no gain is reset to its base unless ``keep_if_no_gain``), score PIRNet-in-the-Loop
    and the base alone on each run's validation configurations (``evaluation["validation"]``
    and ``["base_validation"]`` for the first, ``["runs"]`` for each when several), and write
    the checkpoint, its log and loss curve. ``status(text)`` says what runs besides the
    final training."""
    ck, prep, sub = job.checkpoint, job.prep, job.subset
    several = len(job.runs) > 1
    pooled = per_run = cv = None
    if evaluate and several:
        pooled, per_run = withheld_run_errors(job, cfg, status=status)
        if status:
            status("fine-tuning on every run…")
    elif evaluate and held_out_configs(prep, sub).size < 2 * CV_FOLDS and prep.n_configs >= 2 * CV_FOLDS:
        cv = fold_errors(ck, prep, sub, cfg, max_survey_move_m=job.max_survey_move_m, status=status,
                         sensor_linear=job.sensor_linear)
        if status:
            status("fine-tuning on every configuration…")
    ft = finetune(ck, prep, sub, cfg, progress=progress, max_survey_move_m=job.max_survey_move_m,
                  more=[(r.prep, r.subset) for r in job.runs[1:]], sensor_linear=job.sensor_linear)
    if evaluate and several:
        g = compare_to_base(pooled, measured_on="withheld runs (each scored by a fine-tuning without it)",
                            base_label=prep.base_name, n_runs=len(job.runs))
        g["per_run"] = per_run
        _decide(ft, g, keep_if_no_gain)
    elif evaluate:
        if status:
            status("comparing with the base on what training never saw…")
        judge(ft, prep, prep.base_name, keep_if_no_gain=keep_if_no_gain, cv=cv)
    if evaluate and any(r.subset.val for r in job.runs):
        if status:
            status("scoring on the validation configurations…")
        scores = []
        for r in job.runs:
            if r.subset.val:
                model = pirnet_model(ft.net, ck, r.prep, torch.float32)
                scores.append({"data": os.fspath(r.data), "validation": evaluate_pirnet(model, r.prep, r.subset.val),
                               "base_validation": evaluate_pirnet(None, r.prep, r.subset.val)})
        ft.evaluation = {"validation": scores[0]["validation"], "base_validation": scores[0]["base_validation"]}
        if several:
            ft.evaluation["runs"] = scores
    files = dict(job.inputs) or input_files(data=job.data)
    data_path, data_sha256 = files.pop("data_path"), files.pop("data_sha256")
    runs = [{"data_path": os.fspath(r.data), "data_sha256": sha256_file(r.data), "subset": r.subset.to_dict()}
            for r in job.runs]
    save_finetuned(job.out, ft, prep, data_path, data_sha256, inputs=files, runs=runs)
    return ft
