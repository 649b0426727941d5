"""A fine-tuning judged against its base on what it never saw ("never worse than its base").

One run: the configurations at positions the subset did not select (:func:`held_out_configs`),
or — for a subset of (nearly) every configuration — cross-validation with the folds by
position (:func:`fold_errors`); several runs: every run scored by a fine-tuning without it
(:func:`withheld_run_errors`). The comparison and its verdict are
:func:`calib.learning.gain.compare_to_base`'s; :func:`decide` records it in the fine-tuning and,
without a gain, resets the network to its base (ΔB ≡ 0).
"""

from __future__ import annotations

import os
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import torch

from calib.data.subsets import Subset
from calib.learning.gain import compare_to_base, errors_per_config, shrink_head
from calib.learning.tuning import Finetuned, Prepared, finetune, pirnet_model
from pirnet.pirnet_model import Checkpoint
from pirnet.training import TrainConfig

if TYPE_CHECKING:
    from calib.learning.finetune import FinetuneJob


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


def decide(ft: Finetuned, g: dict | None, keep_if_no_gain: bool) -> dict | None:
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
    return decide(ft, g, keep_if_no_gain)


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
