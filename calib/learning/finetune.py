"""`calib finetune`: adapt a pretrained PIRNet to a bench from a few of its configurations.

The command in two steps. :func:`finetune_job` reads and checks every input — the pretrained
PIRNet, the run or runs of one bench, the configurations, the diagnosed physics, the
checkpoint path — before any training starts. :func:`run_finetune` fine-tunes
(:func:`calib.learning.tuning.finetune`: the training rows, the physics as the base, a shared
prior bound to the magnet), judges the result against its base on what it never saw
(:mod:`calib.learning.judgement`), scores it on the validation configurations
(:func:`calib.learning.evaluation.evaluate_pirnet`, read back by :func:`validation_scores`) and
writes the checkpoint, its log and loss curve (:mod:`calib.learning.finetune_files`).
:func:`finetune_config` is the training configuration the command's options give.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from calib.data.dataset import Dataset, read_dataset
from calib.data.files import check_output, sha256_file
from calib.data.subsets import Subset, SubsetError, check_subset_matches, read_subset, select_dataset
from calib.diagnosis.files import fitted_on_configs, fitted_on_file, physics_for_dataset
from calib.learning.checkpoint import load_checkpoint
from calib.learning.evaluation import evaluate_pirnet
from calib.learning.finetune_files import input_files, save_finetuned
from calib.learning.gain import compare_to_base
from calib.learning.judgement import CV_FOLDS, decide, fold_errors, held_out_configs, judge, withheld_run_errors
from calib.learning.tuning import FINETUNE_DEFAULTS, Finetuned, Prepared, finetune, pirnet_model, prepare
from pirnet.pirnet_model import Checkpoint, CheckpointError, check_compatible
from pirnet.training import TrainConfig
from pirnet.workspace import outside_note


def finetune_config(*, seed: int, epochs: int | None = None, max_time_s: float | None = None,
                    lambda_pdiv: float | None = None) -> TrainConfig:
    """:data:`FINETUNE_DEFAULTS` with ``seed`` and the settings given (None: the default's)."""
    given = {"epochs": epochs, "max_time_s": max_time_s, "lambda_pdiv": lambda_pdiv}
    return replace(FINETUNE_DEFAULTS, seed=seed, **{k: v for k, v in given.items() if v is not None})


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
        decide(ft, g, keep_if_no_gain)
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
