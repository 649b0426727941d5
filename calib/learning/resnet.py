"""`calib train-resnet`: the data-driven ResNet baseline (paper §IV-C) as a checkpoint.

The network (:class:`pirnet.network.ResNetBaseline`) maps one frame's readings to the pose
directly — no physics, no pretraining, no L_p-div. It is trained from scratch on the single
readings of a subset's training configurations against their recorded poses, with early
stopping on the validation configurations' burst means
(:func:`calib.learning.resnet_baseline.train_resnet`), and written as a ``kind = "resnet"``
checkpoint (``weights_only`` loadable, as every checkpoint) that ``calib localize --method
resnet`` and ``calib benchmark paradigms --resnet`` read. Beside it, ``<out>.log.json``
(schema ``pirnet-resnet-log/1``, docs/outputs.md): the checkpoint's metadata — the dataset
and the subset file (when one was given) by path and sha256, the training and its score. Its position scaling is the box of
the training poses: the network cannot answer outside the box it saw, which the ResNet rows
of every result say by being scored on held-out positions inside it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

from calib.data.dataset import read_dataset
from calib.data.files import atomic_path, check_output, sha256_file, write_json
from calib.data.subsets import Subset, check_subset_matches, read_subset, select_dataset
from calib.learning.checkpoint import save_checkpoint
from calib.learning.finetune_files import log_paths
from calib.learning.resnet_baseline import RESNET_DEFAULTS, evaluate_resnet, resnet_scaling, train_resnet
from calib.learning.tuning import prepare
from pirnet.network import NetConfig

LOG_SCHEMA = "pirnet-resnet-log/1"  # <out>.log.json


@dataclass
class ResNetJob:
    data: Path
    subset: Subset
    out: Path
    overwrite: bool
    subset_path: Path | None = None  # the calib select file, when one was given


def resnet_job(data, *, fraction: float | None = None, subset=None, out, overwrite: bool = False) -> ResNetJob:
    """Check what ``calib train-resnet`` needs before any training: the dataset, exactly one
    of ``fraction`` (a ``spread`` subset, seed 0) or ``subset`` (a ``calib select`` file),
    and an output path that may be written."""
    if (fraction is None) == (subset is None):
        raise ValueError("give exactly one of --fraction or --subset")
    out = Path(out)
    check_output(out, overwrite=overwrite, option="--out")
    data = Path(data)
    ds = read_dataset(str(data))
    if subset is not None:
        sub = read_subset(subset)
        check_subset_matches(sub, data, ds.n_configs, where=str(subset))
    else:
        sub = select_dataset(data, fraction, "spread", 0, poses=ds.pose)
    return ResNetJob(data, sub, out, overwrite, None if subset is None else Path(subset))


def run_resnet(job: ResNetJob, *, epochs: int | None = None, seed: int = 0, progress=None) -> dict:
    """Train, score on the validation configurations, write the checkpoint and its
    ``.log.json``; returns the log."""
    ds = read_dataset(str(job.data))
    prep = prepare(ds)
    scaling = resnet_scaling(prep)
    cfg = replace(RESNET_DEFAULTS, seed=seed, **({"epochs": epochs} if epochs is not None else {}))
    net_cfg = NetConfig(grid_shape=scaling.grid_shape)
    net, log, secs = train_resnet(prep, job.subset, scaling, cfg, net_config=net_cfg, progress=progress)
    ev = evaluate_resnet(net, scaling, prep, job.subset.val) if job.subset.val else {}
    files = {"data_path": os.fspath(job.data), "data_sha256": sha256_file(job.data)}
    if job.subset_path is not None:
        files.update(subset_path=os.fspath(job.subset_path), subset_sha256=sha256_file(job.subset_path))
    meta = {"stage": "trained", **files,
            "subset": job.subset.to_dict(), "train_config": cfg.to_dict(), "train_log": log.to_dict(),
            "seconds": secs, "evaluation": {"validation": ev}}
    with atomic_path(job.out, overwrite=job.overwrite) as tmp:
        save_checkpoint(tmp, net, kind="resnet", net_config=net_cfg, scaling=scaling, array=ds.array,
                        magnet=ds.magnet, meta=meta)
    js, _ = log_paths(job.out)
    full = {"schema": LOG_SCHEMA, "model": os.fspath(job.out), **meta}
    write_json(js, full, overwrite=True)
    return full
