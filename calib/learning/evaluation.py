"""A model scored on a bench's burst means: the field residual and PIRNet-in-the-Loop.

Evaluation (:func:`evaluate_pirnet`): on burst means, the field residual RMS at the
recorded pose before (``B − B_base``: the dipole or the physics) and after (``B − B_corr``)
correction, and the pose
errors of PIRNet-in-the-Loop, ``lm.solve(PIRNetModel, B)``, against the recorded (or
re-registered) poses.

:func:`localize_with` is the one LM on burst means that these scores and the per-configuration
errors of :func:`calib.learning.gain.errors_per_config` use.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from calib.learning.tuning import Prepared
from pirnet import lm
from pirnet.forward import DipoleModel
from pirnet.metrics import orientation_error_deg, position_error, summarize


def field_rms_uT(prep: Prepared, model=None, configs=None) -> float:
    """RMS over valid readings of B_mean − (B_base or B_corr) at the recorded poses, µT."""
    c = np.arange(prep.n_configs) if configs is None else np.asarray(configs, int)
    pred = prep.B_base[c] if model is None else model.field(prep.pose[c])
    r = np.where(prep.valid_m[c], prep.Bm[c] - pred, 0.0)
    return float(np.sqrt((r ** 2).sum() / max(prep.valid_m[c].sum(), 1)) * 1e6)


def pose_summary(est: np.ndarray, gt: np.ndarray) -> dict:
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
            out["dipole"] = pose_summary(res.pose, prep.pose[c])  # against the same poses
            res, secs = localize_with(prep.base, prep, c, warm=res.pose, options=LOOP_OPTIONS)
        if model is not None:
            f32 = getattr(model, "dtype", torch.float64) == torch.float32
            res, secs = localize_with(model, prep, c, warm=res.pose,
                                      options=LOOP_OPTIONS_F32 if f32 else LOOP_OPTIONS)
        out.update(pose_summary(res.pose, prep.pose[c]))
        out.update({"converged_fraction": float(res.converged.mean()),
                    "median_iterations": float(np.median(res.iterations)),
                    "lm_seconds": secs, "lm_residual_rms_uT": float(np.median(res.rms_T) * 1e6)})
    return out
