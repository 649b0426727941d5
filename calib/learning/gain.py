"""A learned model judged against its base on configurations it never saw.

PIRNet corrects a base model — the point dipole, or the physics a diagnosis fitted. What it
learnt is worth keeping only where it beats that base on data that neither its training nor
its early stopping saw. After a fine-tuning:

1. **Shrinkage** (:func:`shrink_factor`, :func:`shrink_head`): the correction is scaled by the
   factor α ∈ [0, 1] that fits the validation configurations best (closed form: the
   least-squares α of the scaled output against the scaled target, clipped). The head is a
   1×1 convolution, so α multiplies its weights and bias: the checkpoint is a plain network,
   and α = 0 is the base exactly.
2. **The held-out comparison** (:func:`compare_to_base`): on each held-out configuration, the
   position error of LM on the base and of PIRNet-in-the-Loop (both against the same recorded
   or re-registered pose), and the field residual RMS of each at the recorded pose. For each
   quantity: the means, the relative gain ``1 − model / base`` with a paired bootstrap 95 %
   interval over configurations, and the one-sided Wilcoxon signed-rank p-value of "the model's
   error is smaller" (:func:`calib.diagnosis.significance.signed_rank_p`, the diagnosis' own test).
3. **The verdict**: PIRNet *improves* when its position error is smaller with p <
   :data:`P_GAIN` and the interval's lower end is above 0; otherwise it does not, and the
   fine-tuning writes its base (the head zeroed: ΔB ≡ 0) unless asked to keep the weights.

Which configurations are held out (:func:`calib.learning.judgement.held_out_configs`): those of
the run at positions the subset did not select; with fewer than 10 left, every configuration by
5-fold cross-validation with folds by position (each fold scored by a fine-tuning that never saw
its positions); with several runs, each run scored by a fine-tuning without it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pirnet.metrics import position_error

P_GAIN = 0.01  # one-sided signed-rank p-value under which a gain is significant
BOOTSTRAP = 2000  # paired resamples of the configurations for the interval
GAIN_SCHEMA = "pirnet-gain-over-base/1"


# --------------------------------------------------------------------------------------
# shrinkage


def shrink_factor(y: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The α ∈ [0, 1] minimising Σ m (α·y − t)² over the validation rows: ⟨y, t⟩ / ⟨y, y⟩,
    clipped (1 when the network predicts nothing)."""
    y, t = y.double(), target.double()
    m = torch.ones_like(y) if mask is None else mask.double().expand_as(y)
    yy = float((m * y * y).sum())
    if not yy > 0:
        return 1.0
    return float(min(1.0, max(0.0, float((m * y * t).sum()) / yy)))


def shrink_head(net: torch.nn.Module, alpha: float) -> None:
    """Scale PIRNet's output by ``alpha`` in place: the head (a 1×1 convolution, the last
    layer) and the per-sensor linear term are linear, so their weights (and the head's bias)
    times α scale ΔB by α; α = 0 is ΔB ≡ 0."""
    with torch.no_grad():
        net.head.weight.mul_(float(alpha))
        if net.head.bias is not None:
            net.head.bias.mul_(float(alpha))
        if getattr(net, "sensor_lin", None) is not None:
            net.sensor_lin.mul_(float(alpha))


def validation_output(net, val) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The network's scaled output, the scaled target and the mask on a validation set
    (:class:`pirnet.training.FieldSet`)."""
    with torch.no_grad():
        y = net(val.b, val.pose)
    return y, val.target, val.mask


# --------------------------------------------------------------------------------------
# the paired comparison


def paired_gain(base: np.ndarray, model: np.ndarray, *, seed: int = 0) -> dict:
    """Per-configuration errors of the base and of the model (same configurations, same
    truth): means, the gain ``1 − mean(model)/mean(base)`` with a paired bootstrap 95 %
    interval, and the one-sided signed-rank p-value of the model being better."""
    from calib.diagnosis.significance import signed_rank_p

    b, m = np.asarray(base, float), np.asarray(model, float)
    ok = np.isfinite(b) & np.isfinite(m)
    b, m = b[ok], m[ok]
    n = int(b.size)
    out = {"n": n, "base_mean": float(b.mean()) if n else None, "model_mean": float(m.mean()) if n else None,
           "gain": None, "ci95": [None, None], "p": 1.0, "ratio": None}
    if n == 0 or not b.mean() > 0:
        return out
    out["ratio"] = float(m.mean() / b.mean())
    out["gain"] = 1.0 - out["ratio"]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(BOOTSTRAP, n))
    g = 1.0 - m[idx].mean(axis=1) / np.maximum(b[idx].mean(axis=1), 1e-300)
    out["ci95"] = [float(np.quantile(g, 0.025)), float(np.quantile(g, 0.975))]
    out["p"] = signed_rank_p(b - m)
    return out


def significant(g: dict) -> bool:
    """A gain that the data support: p under :data:`P_GAIN` and the interval above 0."""
    lo = g.get("ci95", [None])[0]
    return bool(g.get("gain") is not None and g["p"] < P_GAIN and lo is not None and lo > 0)


def field_rms_per_config(prep, model, configs) -> np.ndarray:
    """RMS (T) over each configuration's valid components of B_mean − the model at the
    recorded pose (``model`` None: the base)."""
    c = np.asarray(configs, int)
    pred = prep.B_base[c] if model is None else model.field(prep.pose[c])
    v = prep.valid_m[c]
    r = np.where(v, prep.Bm[c] - pred, 0.0)
    return np.sqrt((r ** 2).sum(axis=(1, 2)) / np.maximum(v.sum(axis=(1, 2)), 1))


def errors_per_config(model, prep, configs) -> dict:
    """Position error (m) of LM on the base and of PIRNet-in-the-Loop (``model``), and the
    field residual (T) of each, per configuration of ``configs``."""
    from calib.learning.evaluation import LOOP_OPTIONS, LOOP_OPTIONS_F32, localize_with
    from pirnet.forward import DipoleModel

    c = np.asarray(configs, int)
    res, _ = localize_with(DipoleModel(prep.ds.array, prep.moment), prep, c)
    if prep.physics is not None:
        res, _ = localize_with(prep.base, prep, c, warm=res.pose, options=LOOP_OPTIONS)
    base_pose = res.pose
    f32 = getattr(model, "dtype", torch.float64) == torch.float32
    res, _ = localize_with(model, prep, c, warm=base_pose, options=LOOP_OPTIONS_F32 if f32 else LOOP_OPTIONS)
    return {"position_base_m": position_error(base_pose, prep.pose[c]),
            "position_model_m": position_error(res.pose, prep.pose[c]),
            "field_base_T": field_rms_per_config(prep, None, c),
            "field_model_T": field_rms_per_config(prep, model, c)}


def compare_to_base(errors: dict, *, measured_on: str, base_label: str, n_runs: int = 1) -> dict:
    """The record of a comparison (``gain_over_base`` in the checkpoint and its log) from
    :func:`errors_per_config`'s arrays (pooled over withheld runs)."""
    pos = paired_gain(errors["position_base_m"], errors["position_model_m"])
    fld = paired_gain(errors["field_base_T"], errors["field_model_T"])
    return {"schema": GAIN_SCHEMA, "measured_on": measured_on, "base": base_label, "n_configs": pos["n"],
            "n_runs": n_runs, "p_threshold": P_GAIN, "position": pos, "field": fld,
            "improves": significant(pos)}


def verdict_line(g: dict) -> str:
    """One line: "PIRNet improves on the physics by X % (…)" or that it does not."""
    pos = g["position"]
    if pos.get("gain") is None:
        return f"PIRNet could not be compared with {g['base']} (no held-out configuration with a result)"
    lo, hi = pos["ci95"]
    what = (f"position {pos['base_mean'] * 1e3:.3g} → {pos['model_mean'] * 1e3:.3g} mm, "
            f"{_pct(pos['gain'])} [{_pct(lo)}, {_pct(hi)}], p {_p(pos['p'])}; on {g['n_configs']} {g['measured_on']}")
    if g["improves"]:
        return f"PIRNet improves on {g['base']} by {pos['gain'] * 100:.0f} % ({what})"
    return f"PIRNet does not improve on its base here ({what}); {g['base']} is the model to use"


def _pct(v) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v * 100:+.0f} %"


def _p(p: float) -> str:
    return f"{p:.1g}" if p < 0.01 else f"{p:.2f}"
