"""Localize every configuration (or every reading) of a dataset and score it.

The readings are prepared by :func:`calib.data.frames.prepare_frames`, as for every command:
the recorded background is subtracted, saturated, overflowed and invalid readings are
masked, and the noise of what is fitted is *measured* from the scatter within bursts (so
the covariance LM reports is the Cramér–Rao bound of each frame). Then one batched LM call
localizes everything, and single-frame solves of a sample of frames give the per-frame
latency.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass

import h5py
import numpy as np

from pirnet import lm
from pirnet.forward import DipoleModel, ForwardModel
from pirnet.metrics import orientation_error_deg, position_error, summarize

from calib.data.dataset import Dataset
from calib.data.files import atomic_path, sha256_file
from calib.data.frames import Frames, prepare_frames, register_ground_truth

POSES_SCHEMA = "pirnet-poses/1"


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
    physics_notes: Sequence[str] = (),
) -> Localization:
    """Localize ``ds`` with ``model`` (default: the point dipole), or with the augmented
    ``physics`` of a diagnosis (:class:`pirnet.augmented.Physics`); its registration effects
    then correct the ground truth the errors are scored against. ``physics_notes`` (what of
    a physics.json did not apply to this run, :func:`calib.diagnosis.files.physics_for_dataset`)
    join the summary's notes."""
    fr = prepare_frames(ds, per_sample=per_sample)
    fr.notes.extend(physics_notes)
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


def _correct_ground_truth(ds: Dataset, fr: Frames, physics) -> None:
    fr.gt, note = register_ground_truth(ds, physics, fr.gt, fr.config_index)
    if note:
        fr.notes.append(note)


def write_poses(path: str, loc: Localization, *, overwrite: bool = True) -> None:
    """Estimated poses with their errors and uncertainties, written atomically (an existing
    ``path`` is replaced only with ``overwrite``)."""
    r, fr = loc.result, loc.frames
    with atomic_path(path, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["schema"] = POSES_SCHEMA
        f.attrs["method"] = loc.method
        if loc.dataset_path:
            f.attrs["dataset"] = os.fspath(loc.dataset_path)
            f.attrs["dataset_sha256"] = sha256_file(loc.dataset_path)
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
