"""What the diagnosis fits: burst means, their noise floor, poses, context and the split.

The readings are those of every command (:func:`calib.data.frames.prepare_readings`: the
validity rule, background subtraction, the pooled within-burst σ, the burst means).
The noise floor of each burst-mean reading is *measured*:

* the scatter of readings within bursts (pooled per sensor and axis) over √(valid samples);
* plus the tracker's pose uncertainty pushed through the field gradient,
  σ²_pose = Σ_k (∂B/∂p_k)² σ²_p_k, with σ_p from ``/configs/pose_std`` divided by √n when the
  file says how many tracker samples it summarises (``pose_std_n_samples``). Near the
  array this term dominates: the field changes by ~25 µT per mm at 60 mm.

With one reading per configuration the scatter cannot be measured; the floor then uses a
stated estimate — the sensor model's typical noise (QMC5883L: 0.25 µT per reading, else
2 LSB) and the quantisation step — and the report says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pirnet.augmented import Context
from pirnet.dipole import dipole_field_and_jacobian

from calib.data.dataset import Dataset
from calib.data.frames import prepare_readings

#: typical RMS noise of one reading, when it cannot be measured (per axis, tesla)
TYPICAL_NOISE_T = {"QMC5883L": 2.5e-7}


@dataclass
class DiagnosisData:
    ds: Dataset
    B: np.ndarray  # (C, N, 3) burst means, background subtracted
    w: np.ndarray  # (C, N, 3) 1/σ_floor, 0 where a reading is not used
    sigma: np.ndarray  # (C, N, 3) floor per reading (T)
    sigma_noise: np.ndarray  # (C, N, 3) the sensor-noise part
    sigma_pose: np.ndarray  # (C, N, 3) the tracker-pose part
    pose: np.ndarray  # (C, 6)
    ctx: Context
    folds: list[tuple[np.ndarray, np.ndarray]]  # (train, held-out) configuration indices
    sigma_bg: np.ndarray | None = None  # (N, 3) error of the subtracted background mean
    notes: list[str] = field(default_factory=list)
    noise_measured: bool = True
    temperature_kind: str | None = None  # "temperature" or "time" (the drift's variable)
    count: np.ndarray | None = None  # (C, N, 3) readings behind each burst mean

    @property
    def n_configs(self) -> int:
        return self.B.shape[0]

    def floor_rms(self, idx=None) -> float:
        """RMS over configurations, sensors and axes of the floor (the residual of a perfect
        model), over ``idx`` (default all)."""
        s = self.sigma if idx is None else self.sigma[idx]
        w = self.w if idx is None else self.w[idx]
        return float(np.sqrt(np.mean(s[w > 0] ** 2)))


def prepare(ds: Dataset, *, folds: int = 3, seed: int = 0) -> DiagnosisData:
    r = prepare_readings(ds)
    notes = list(r.notes)
    if r.background_T is None:
        notes.append("no background capture: a uniform background and sensor offsets stay in "
                     "the residual (the 'background' and 'sensor_offset' effects can take them)")
    C, N = ds.n_configs, ds.n_sensors
    cnt, bg, sig1 = r.count, r.background_T, r.sigma_T
    measured = sig1 is not None
    if not measured:
        typical = TYPICAL_NOISE_T.get(ds.array.sensor_model or "", None)
        lsb = ds.array.lsb_T or 0.0
        est = typical if typical is not None else 2.0 * lsb
        if not est:
            est = 2.5e-7
        sig1 = np.full((N, 3), float(np.hypot(est, lsb / np.sqrt(12.0))))
        notes.append(f"one reading per configuration: the noise is not measured; the floor uses "
                     f"{sig1[0, 0] * 1e6:.2f} µT per reading (the sensor model's typical noise and "
                     "its quantisation step)")
    sig_noise = sig1[None] / np.sqrt(np.maximum(cnt, 1))
    # tracker pose uncertainty through the field gradient
    _, J = dipole_field_and_jacobian(ds.pose, ds.array.positions, ds.magnet.nominal_moment_Am2,
                                     ds.array.rotations)
    if ds.pose_std is not None:
        n_trk = ds.attrs.get("pose_std_n_samples")
        sp = np.asarray(ds.pose_std, dtype=np.float64)
        if n_trk:
            sp = sp / np.sqrt(float(n_trk))
        else:
            notes.append("pose_std does not say how many tracker samples it summarises; it is used "
                         "as the pose uncertainty itself (a conservative floor)")
        var_pose = np.einsum("cnak,ck->cna", J**2, sp**2)
    else:
        var_pose = np.zeros_like(sig_noise)
        notes.append("no pose_std: the tracker's pose uncertainty is not in the floor")
    sig_pose = np.sqrt(var_pose)
    sigma_bg = None
    if bg is not None:
        # the subtracted background mean has its own noise: a per-sensor offset common to
        # every configuration, part of the floor
        n_bg = int(np.isfinite(ds.background_B).all(axis=-1).sum(axis=(0, 1)).min())
        sigma_bg = sig1 / np.sqrt(max(n_bg, 1))
        sig_noise = np.sqrt(sig_noise**2 + sigma_bg[None] ** 2)
    sigma = np.sqrt(sig_noise**2 + var_pose)
    w = np.where(cnt > 0, 1.0 / sigma, 0.0)

    body = ds.extras.get("body_quat_wxyz")
    temp_kind = None
    T = None
    mask = ds.valid_mask()  # the samples whose temperature and time count
    if ds.temperature is not None:
        T = np.nanmean(np.where(mask, ds.temperature, np.nan), axis=1)
        temp_kind = "temperature"
    elif ds.n_configs > 1:
        T = np.nanmean(np.where(mask, ds.t, np.nan), axis=1) / 3600.0  # hours
        temp_kind = "time"
    ctx = Context.from_quats(body, T)
    if body is None:
        notes.append("no body orientation (/configs/body_quat_wxyz): the magnet's roll is unknown, "
                     "so magnetization_tilt cannot be fitted and magnet_offset only along the axis")
    # K folds by configuration: every configuration is held out exactly once
    rng = np.random.default_rng(seed)
    order = rng.permutation(C)
    k = max(2, min(folds, C))
    parts = [np.sort(order[i::k]) for i in range(k)]
    split = [(np.sort(np.concatenate(parts[:i] + parts[i + 1:])), parts[i]) for i in range(k)]
    return DiagnosisData(ds, r.B_mean, w, sigma, sig_noise, sig_pose, r.pose, ctx,
                         split, sigma_bg, notes, measured, temp_kind, cnt)
