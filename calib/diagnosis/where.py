"""Where the gap lies: a residual by sensor, axis, height, lateral distance, axis direction and
field magnitude (:func:`where`, :func:`where_residual`), and what it costs in pose — the LM
pose errors over the workspace, of the point dipole or of each fold's physics
(:func:`pose_errors`, :func:`pose_errors_of_steps`), summarized by :func:`stats`.
"""

from __future__ import annotations

import numpy as np

from calib.diagnosis.data import DiagnosisData
from pirnet.augmented import Physics
from pirnet.metrics import orientation_error_deg, position_error, summarize


def pose_errors_of_steps(steps: list[dict], d: DiagnosisData) -> list[dict]:
    """The steps of a selection with their LM pose errors (each step's fold physics)."""
    out = []
    for st in steps:
        st = dict(st)
        pe = pose_errors(st.pop("physics"), d)
        st["pose_error_after_mm"] = stats(pe["pos_mm"])
        st["orientation_error_after_deg"] = stats(pe["ori_deg"])
        out.append(st)
    return out


def pose_errors(models: list[Physics] | None, d: DiagnosisData) -> dict:
    """LM over every configuration, each with its fold's physics (None: the plain dipole),
    scored against the ground truth corrected by the fitted registration effects."""
    if models is None:
        est, gt = d.localize(None, np.arange(d.n_configs)), d.pose
    else:
        est = np.empty((d.n_configs, 6))
        gt = np.empty((d.n_configs, 6))
        for m, (_, idx) in zip(models, d.folds):
            est[idx] = d.localize(m, idx)
            gt[idx] = m.magnet_pose(d.pose[idx], d.ctx.take(idx))
    return {"pos_mm": position_error(est, gt) * 1e3, "ori_deg": orientation_error_deg(est, gt), "pose": est}


def stats(x: np.ndarray) -> dict:
    """The mean, std, median and 95th percentile of pose errors ``x``, as the report gives them."""
    s = summarize(x)
    return {"mean": s["mean"], "std": s["std"], "median": s["median"], "p95": s["p95"]}


def where(phys: Physics, d: DiagnosisData, idx: np.ndarray | None = None) -> dict:
    """Where the residual of ``phys`` lies: per sensor, axis, height, lateral, axis polar
    angle and field magnitude (RMS over the readings used)."""
    idx = np.arange(d.n_configs) if idx is None else idx
    return where_residual(phys.predict(d.pose[idx], d.ctx.take(idx)) - d.B[idx], d, idx)


def where_residual(r: np.ndarray, d: DiagnosisData, idx: np.ndarray | None = None) -> dict:
    """Where a residual (len(idx), N, 3) lies."""
    idx = np.arange(d.n_configs) if idx is None else idx
    used = d.w[idx] > 0
    r2 = np.where(used, r**2, np.nan)
    per_sensor = np.sqrt(np.nanmean(r2, axis=(0, 2)))
    per_axis = np.sqrt(np.nanmean(r2, axis=(0, 1)))
    per_sa = np.sqrt(np.nanmean(r2, axis=0))
    rc = np.sqrt(np.nanmean(r2, axis=(1, 2)))  # per configuration
    pose = d.pose[idx]
    floor_c = np.sqrt(np.nanmean(np.where(used, d.sigma[idx] ** 2, np.nan), axis=(1, 2)))
    Bmag = np.sqrt(np.nanmean(np.where(used, d.B[idx] ** 2, np.nan), axis=(1, 2)))

    def binned(values, name, unit_scale=1.0, nbins=6):
        v = np.asarray(values, float)
        edges = np.unique(np.quantile(v, np.linspace(0, 1, nbins + 1)))
        if edges.size < 2:
            edges = np.array([v.min(), v.max() + 1e-12])
        out = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (v >= lo) & (v <= hi if hi == edges[-1] else v < hi)
            if m.any():
                out.append({f"{name}_lo": lo * unit_scale, f"{name}_hi": hi * unit_scale,
                            "rms_T": float(np.sqrt(np.mean(rc[m] ** 2))),
                            "floor_T": float(np.sqrt(np.mean(floor_c[m] ** 2))), "n": int(m.sum())})
        return out

    polar = np.degrees(np.arccos(np.clip(pose[:, 5], -1, 1)))
    return {
        "per_sensor_rms_T": per_sensor.tolist(),
        "per_axis_rms_T": per_axis.tolist(),
        "per_sensor_axis_rms_T": per_sa.tolist(),
        "by_height": binned(pose[:, 2], "z_m"),
        "by_lateral": binned(np.linalg.norm(pose[:, :2], axis=1), "lateral_m"),
        "by_axis_polar": binned(polar, "polar_deg"),
        "by_field": binned(Bmag, "field_rms_T"),
        "per_config_rms_T": rc.tolist(),
        "per_config_floor_T": floor_c.tolist(),
    }
