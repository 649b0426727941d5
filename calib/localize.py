"""Localize every configuration (or every reading) of a dataset and score it.

The readings are prepared once, at this boundary: the recorded background is subtracted,
saturated and invalid readings are masked, and the noise of what is fitted is *measured*
from the scatter within bursts (so the covariance LM reports is the Cramér–Rao bound of
each frame). Then one batched LM call localizes everything, and single-frame solves of a
sample of frames give the per-frame latency.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field

import h5py
import numpy as np

from pirnet import lm
from pirnet.forward import DipoleModel, ForwardModel
from pirnet.metrics import orientation_error_deg, position_error, summarize

from calib.data.dataset import Dataset

POSES_SCHEMA = "pirnet-poses/1"
SATURATION_MARGIN = 0.999  # a reading at ≥ 99.9 % of full scale is treated as clipped


@dataclass
class Frames:
    """What is fitted: B (P, N, 3), its σ (P, N, 3) or None, the mask, and provenance."""

    B: np.ndarray
    valid: np.ndarray  # (P, N, 3) bool
    noise_T: np.ndarray | None
    gt: np.ndarray  # (P, 6)
    config_index: np.ndarray
    sample_index: np.ndarray  # −1 for a burst mean
    notes: list[str] = field(default_factory=list)


def within_burst_sigma(ds: Dataset) -> np.ndarray | None:
    """Pooled per-sensor, per-axis σ of single readings from the scatter within bursts."""
    mask = ds.valid_mask()
    if ds.n_samples < 2:
        return None
    B = np.asarray(ds.B, dtype=np.float64)
    n = mask.sum(axis=1)  # (C,)
    use = n >= 2
    if not use.any():
        return None
    Bm = np.where(mask[:, :, None, None], B, np.nan)[use]
    var = np.nanvar(Bm, axis=1, ddof=1)  # (C', N, 3)
    dof = (n[use] - 1).astype(np.float64)
    pooled = np.nansum(var * dof[:, None, None], axis=0) / dof.sum()
    return np.sqrt(np.maximum(pooled, 1e-30))


def prepare_frames(ds: Dataset, *, per_sample: bool = False, subtract_background: bool = True) -> Frames:
    B = np.asarray(ds.B, dtype=np.float64)
    mask = ds.valid_mask()
    notes: list[str] = []
    sat = np.zeros(B.shape, dtype=bool)
    fs = ds.array.full_scale_T
    if fs:
        sat = np.abs(np.nan_to_num(B)) >= SATURATION_MARGIN * fs
        n_sat = int((sat & mask[:, :, None, None]).any(axis=-1).sum())
        if n_sat:
            notes.append(f"{n_sat} sensor readings at full scale were left out (saturated)")
    ok = mask[:, :, None, None] & ~sat & np.isfinite(B)
    bg = ds.background_mean() if subtract_background else None
    if bg is not None:
        B = B - bg
        notes.append(f"background subtracted: mean of {ds.background_B.shape[0]} capture(s), "
                     f"|B_bg| median {np.median(np.linalg.norm(bg, axis=1)) * 1e6:.1f} µT")
    sigma = within_burst_sigma(ds)
    if sigma is None:
        notes.append("one reading per configuration: noise not measured, the covariance is "
                     "scaled by each frame's residual instead of being the Cramér–Rao bound")
    C, S = B.shape[:2]
    if per_sample:
        Bf = B.reshape(C * S, ds.n_sensors, 3)
        valid = ok.reshape(C * S, ds.n_sensors, 3)
        noise = None if sigma is None else np.broadcast_to(sigma, Bf.shape)
        gt = np.repeat(ds.pose, S, axis=0)
        ci = np.repeat(np.arange(C), S)
        si = np.tile(np.arange(S), C)
    else:
        cnt = ok.sum(axis=1)  # (C, N, 3)
        Bf = np.where(ok, B, 0.0).sum(axis=1) / np.maximum(cnt, 1)
        valid = cnt > 0
        if sigma is not None:
            noise = sigma / np.sqrt(np.maximum(cnt, 1))
        else:
            noise = None
        gt, ci, si = ds.pose, np.arange(C), np.full(C, -1)
    return Frames(Bf, valid, None if noise is None else np.ascontiguousarray(noise), gt, ci, si, notes)


@dataclass
class Localization:
    method: str
    frames: Frames
    result: lm.LMResult
    latency_s: np.ndarray
    dataset_path: str | None
    model_note: str = ""

    @property
    def pos_err_m(self) -> np.ndarray:
        return position_error(self.result.pose, self.frames.gt)

    @property
    def ori_err_deg(self) -> np.ndarray:
        return orientation_error_deg(self.result.pose, self.frames.gt)

    def summary(self) -> dict:
        r = self.result
        out = {
            "method": self.method,
            "dataset": self.dataset_path,
            "n": int(len(r)),
            "per_sample": bool((self.frames.sample_index >= 0).any()),
            "pos_err_mm": summarize(self.pos_err_m * 1e3),
            "ori_err_deg": summarize(self.ori_err_deg),
            "latency_ms": summarize(self.latency_s * 1e3),
            "converged_fraction": float(r.converged.mean()),
            "iterations": summarize(r.iterations),
            "residual_rms_uT": summarize(r.rms_T * 1e6),
            "notes": list(self.frames.notes),
        }
        if r.noise_known:
            out["crlb_pos_mm"] = summarize(r.pos_std_m * 1e3)
            out["reduced_chi2"] = summarize(r.reduced_chi2)
        if r.background is not None:
            out["background_uT_median"] = (np.median(r.background, axis=0) * 1e6).tolist()
        if r.scale is not None:
            out["moment_scale_median"] = float(np.median(r.scale))
        return out


def localize(
    ds: Dataset,
    model: ForwardModel | None = None,
    *,
    method: str = "lm",
    per_sample: bool = False,
    options: lm.LMOptions = lm.LMOptions(),
    latency_frames: int = 200,
    physics=None,
) -> Localization:
    """Localize ``ds`` with ``model`` (default: the point dipole), or with the augmented
    ``physics`` of a diagnosis (:class:`pirnet.augmented.Physics`); its registration effects
    then correct the ground truth the errors are scored against."""
    fr = prepare_frames(ds, per_sample=per_sample)
    if physics is not None:
        model = physics.for_localization()
        _correct_ground_truth(ds, fr, physics)
    model = model or DipoleModel.for_magnet(ds.array, ds.magnet)
    res = lm.solve(model, fr.B, noise_T=fr.noise_T, valid=fr.valid, options=options)
    # per-frame latency: each frame solved alone, cold start, as a tracker would see it
    P = fr.B.shape[0]
    idx = np.linspace(0, P - 1, min(P, latency_frames)).astype(int)
    lat = np.empty(idx.size)
    lm.solve(model, fr.B[0], noise_T=None if fr.noise_T is None else fr.noise_T[0],
             valid=fr.valid[0], options=options)  # warm-up, not timed
    for k, i in enumerate(idx):
        noise = None if fr.noise_T is None else fr.noise_T[i]
        t0 = time.perf_counter()
        lm.solve(model, fr.B[i], noise_T=noise, valid=fr.valid[i], options=options)
        lat[k] = time.perf_counter() - t0
    return Localization(method, fr, res, lat, ds.path)


def register_ground_truth(ds: Dataset, physics, poses: np.ndarray, configs: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Apply the diagnosis' registration effects (magnet offset, magnetic axis) to recorded
    body ``poses`` of ``ds``'s configurations ``configs``: the errors are then those of the
    magnetic pose. Returns the poses (unchanged when nothing applies) and a note, or None."""
    from pirnet.augmented import REGISTRATION_EFFECTS, Context

    reg = [e for e in REGISTRATION_EFFECTS if e in physics.params]
    if not reg:
        return poses, None
    body = ds.extras.get("body_quat_wxyz")
    needs_roll = "magnetization_tilt" in reg or physics.params.get("magnet_offset", np.zeros(1)).size == 3
    if body is None and needs_roll:
        return poses, (f"the physics corrects the ground truth ({', '.join(reg)}) but the file has no "
                       "body orientation: scored against the uncorrected poses")
    ctx = Context.from_quats(None if body is None else np.asarray(body)[np.asarray(configs, int)])
    return (physics.magnet_pose(poses, ctx),
            f"ground truth corrected by the diagnosis' registration effects: {', '.join(reg)}")


def _correct_ground_truth(ds: Dataset, fr: Frames, physics) -> None:
    fr.gt, note = register_ground_truth(ds, physics, fr.gt, fr.config_index)
    if note:
        fr.notes.append(note)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_poses(path: str, loc: Localization) -> None:
    """Estimated poses with their errors and uncertainties, written atomically."""
    r, fr = loc.result, loc.frames
    tmp = f"{path}.tmp-{os.getpid()}"
    with h5py.File(tmp, "w") as f:
        f.attrs["schema"] = POSES_SCHEMA
        f.attrs["method"] = loc.method
        if loc.dataset_path:
            f.attrs["dataset"] = os.fspath(loc.dataset_path)
            f.attrs["dataset_sha256"] = _sha256(loc.dataset_path)
        f.attrs["noise_known"] = r.noise_known
        f["pose"] = r.pose
        f["pose"].attrs["meaning"] = "estimated (x, y, z, ux, uy, uz), array frame, m"
        f["pose_gt"] = fr.gt
        f["config_index"] = fr.config_index
        f["sample_index"] = fr.sample_index
        f["pos_err_m"] = loc.pos_err_m
        f["ori_err_deg"] = loc.ori_err_deg
        f["iterations"] = r.iterations
        f["converged"] = r.converged
        f["residual_rms_T"] = r.rms_T
        f["pos_std_m"] = r.pos_std_m
        f["ori_std_rad"] = r.ori_std_rad
        f["cov"] = r.cov
        f["cov"].attrs["meaning"] = ("covariance in tangent coordinates: position (3, m), "
                                     "axis along tangent_basis e1, e2 (2, rad), then background "
                                     "(3, T) and moment scale (1) when estimated")
        f["tangent_basis"] = r.basis
        if r.background is not None:
            f["background_T"] = r.background
        if r.scale is not None:
            f["moment_scale"] = r.scale
        f["latency_s"] = loc.latency_s
    os.replace(tmp, path)
