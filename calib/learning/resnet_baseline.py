"""The data-driven ResNet baseline (paper §IV-C): trained from scratch on a bench's
configurations and scored on the same burst means as PIRNet.

The data-driven ResNet baseline (:func:`train_resnet`, :func:`evaluate_resnet`) learns
the pose directly from single readings of the same configurations (no pretraining, no
physics branch, no L_p-div) and is scored on the same burst means.

The command that writes it as a checkpoint, ``calib train-resnet``, is
:mod:`calib.learning.resnet`'s.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from calib.data.subsets import Subset
from calib.learning.evaluation import pose_summary
from calib.learning.tuning import Prepared
from pirnet.network import NetConfig, ResNetBaseline, require_grid
from pirnet.resnet_pose import pose_set, predict_pose
from pirnet.scaling import Scaling
from pirnet.training import TrainConfig, TrainLog, fit_resnet

# budgeted by epochs, not seconds (~2.3 s an epoch at 100 % on one thread): the cosine
# schedule then runs to its end and the result does not depend on how busy the machine is
RESNET_DEFAULTS = TrainConfig(epochs=50, batch_size=256, lr=2e-3, lambda_pdiv=0.0, patience=25,
                              max_time_s=None, weight_decay=1e-5)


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
    out.update(pose_summary(est, prep.pose[c]))
    return out
