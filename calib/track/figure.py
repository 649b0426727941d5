"""One stream's figure (``calib track --plot``, ``calib benchmark tracking --figures``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pirnet.metrics import position_error


def track_figure(path, t, gt, poses: dict, *, title: str = "", interval=None, overwrite: bool = True) -> Path:
    """One stream's figure: the 3-D trajectories (ground truth and each of ``poses``, (F, 6)
    each) and the per-frame position error over time, the interference interval shaded
    (the paper's Figs. 7, 10, 11 analogues); written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from calib.data.files import atomic_path

    fig = plt.figure(figsize=(12, 4.8), layout="constrained")
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax = fig.add_subplot(1, 2, 2)
    if gt is not None:
        ok = np.isfinite(gt).all(axis=1)
        ax3.plot(*(gt[ok, :3].T * 1e3), color="k", lw=2, label="ground truth (tracker)")
    for label, pose in poses.items():
        if pose is None:
            continue
        m = np.isfinite(pose).all(axis=1)
        ax3.plot(*(pose[m, :3].T * 1e3), lw=1, label=label)
        if gt is not None:
            ax.plot(t, position_error(pose, gt) * 1e3, lw=1, label=label)
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    ax3.set_title(f"{title}: trajectories, array frame", fontsize=10)
    ax3.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.05))
    if interval:
        ax.axvspan(*interval, color="orange", alpha=0.2, label="instrument in the volume")
    ax.set_xlabel("time on the array's clock (s)")
    ax.set_ylabel("position error (mm)")
    if gt is not None:
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no tracker poses in the recording: no error to show", ha="center", transform=ax.transAxes)
    ax.set_title(f"{title}: per-frame position error", fontsize=10)
    path = Path(path)
    with atomic_path(path, overwrite=overwrite, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path
