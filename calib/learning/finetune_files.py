"""The files of a fine-tuning: the checkpoint with its ``.log.json`` (schema
``pirnet-finetune-log/1``, docs/outputs.md) and loss curve ``.png`` beside it
(:func:`save_finetuned`), and the record of the files it was made from (:func:`input_files`).

:func:`log_paths` also names the log of ``calib train-resnet``'s checkpoint.
"""

from __future__ import annotations

import os
from pathlib import Path

from calib.data.files import atomic_path, sha256_file, write_json
from calib.learning.checkpoint import save_checkpoint
from calib.learning.tuning import Finetuned, Prepared
from pirnet.training import TrainLog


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
