"""What the diagnosis fits: burst means, their noise floor, poses, context and the split.

The readings are those of every command (:func:`calib.data.frames.prepare_readings`: the
validity rule, background subtraction, the pooled within-burst σ, the burst means).
The noise floor of each burst-mean reading is *measured*:

* the scatter of readings within bursts (pooled per sensor and axis) over √(valid samples);
* plus the tracker's pose uncertainty pushed through the field gradient,
  σ²_pose = Σ_k (∂B/∂p_k)² σ²_p_k, with σ_p from ``/configs/pose_std`` divided by √n when the
  file says how many tracker samples it summarises (``pose_std_n_samples``). Near the
  array this term dominates: the field changes by ~25 µT per mm at 60 mm.

With one reading per configuration the scatter within bursts cannot be measured; it is then
measured from the background captures' scatter (the magnet away: the sensors' own noise)
where they hold at least :data:`MIN_BACKGROUND_READINGS` readings of every sensor axis, and
otherwise *assumed* (:class:`NoiseSource`, which says from what): the sensor model's typical
noise (QMC5883L: 0.25 µT per reading), else two LSB of the file's ``/array@lsb_T``, else the
simulated plant's default sensor noise, each with the quantisation step.

Where the file has no ``/configs/pose_std`` the tracker's error per axis, σ_t, comes from
``--tracker-sigma-mm`` (source "option"), the bench file's ``[tracker] sigma_m`` ("bench"), or
is estimated from the data ("estimated", :func:`estimate_tracker_sigma`): the maximum-
likelihood σ_t of the residual r_c of each configuration under the covariance
C_c = D_c + σ_t² J_c J_cᵀ, D_c the sensor-noise variances, J_c the position Jacobian of the
field (3 columns per configuration: the pose error is shared by all readings of one
configuration). A field-model effect leaves a residual mostly outside the three pose
directions of each configuration, where a larger σ_t only costs likelihood (log det C), so it
is not taken for tracker error; the engine re-estimates σ_t from the held-out residual after
the selected effects, so that what they explain is not absorbed either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from calib.data.dataset import Dataset
from calib.data.frames import pooled_sigma, prepare_readings
from pirnet.augmented import Context
from pirnet.dipole import dipole_field_and_jacobian

#: typical RMS noise of one reading from the sensor's datasheet, when it cannot be measured
#: (per axis, tesla)
TYPICAL_NOISE_T = {"QMC5883L": 2.5e-7}
#: the fewest readings of every sensor axis in the background captures whose scatter
#: measures the noise where the configurations have one reading each
MIN_BACKGROUND_READINGS = 10
#: what would replace an assumed noise figure by a measured one
TO_MEASURE_NOISE = (f"record ≥ 2 readings per configuration, or a background capture of ≥ "
                    f"{MIN_BACKGROUND_READINGS} readings, to measure it")
#: sensor_model values that declare nothing
UNDECLARED_MODELS = ("", "unknown")


#: how the noise of a run with bursts is known
BURSTS = "measured from the scatter of the readings within bursts"


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@dataclass(frozen=True)
class NoiseSource:
    """Where the floor's σ of one reading comes from: ``kind`` "bursts" or "background"
    (measured from a scatter), or "sensor model", "lsb", "default" (assumed); ``sigma_T`` its
    RMS over sensor axes (T per reading); ``about`` says it in words, for the report."""

    kind: str
    sigma_T: float
    about: str

    @property
    def measured(self) -> bool:
        return self.kind in ("bursts", "background")

    def to_json(self) -> dict:
        return {"kind": self.kind, "measured": self.measured, "sigma_T": self.sigma_T, "about": self.about,
                "to_measure": None if self.measured else TO_MEASURE_NOISE}


def assumed_noise(array) -> NoiseSource:
    """The σ of one reading (per axis) assumed for ``array`` when nothing measured it: the
    sensor model's typical noise (:data:`TYPICAL_NOISE_T`), else two LSB, else the simulated
    plant's default sensor noise; each with the quantisation step LSB/√12."""
    from calib.config.sim import EFFECTS

    model = array.sensor_model or ""
    lsb = array.lsb_T or 0.0
    declared = model.strip().lower() not in UNDECLARED_MODELS
    which = (f"sensor_model {model!r}, for which calib/diagnosis/data.py has no typical noise" if declared else
             f"a sensor_model {model!r} (no sensor model declared)" if model else "no sensor model declared")
    quant = f", with the quantisation step of /array@lsb_T ({lsb * 1e6:.3g} µT)" if lsb else ""
    typical = TYPICAL_NOISE_T.get(model)
    if typical is not None:
        kind, est = "sensor model", typical
        about = f"the {model}'s typical noise, {typical * 1e6:.3g} µT (its datasheet){quant}"
    elif lsb:
        kind, est = "lsb", 2.0 * lsb
        about = f"two counts of /array@lsb_T, {est * 1e6:.3g} µT, for {which}{quant}"
    else:
        kind, est = "default", float(EFFECTS["sensor_noise"]["sigma_T"])
        about = (f"the default sensor noise of calib/sim/plant.py, {est * 1e6:.3g} µT, for {which} and no "
                 "/array@lsb_T")
    return NoiseSource(kind, float(np.hypot(est, lsb / np.sqrt(12.0))), about)


def background_sigma(ds: Dataset) -> tuple[np.ndarray | None, int]:
    """σ of one reading per sensor and axis (N, 3) from the scatter of the background captures
    (:func:`calib.data.frames.pooled_sigma`), and the fewest readings of a sensor axis behind
    it; None where they hold fewer than :data:`MIN_BACKGROUND_READINGS` of some sensor axis, or
    a sensor axis whose readings never vary (below one count: bounded, not measured)."""
    if ds.background_B is None:
        return None, 0
    bgB = np.asarray(ds.background_B, dtype=np.float64)
    ok = np.isfinite(bgB)
    n = int(ok.reshape(-1, *bgB.shape[2:]).sum(axis=0).min())
    sigma, _ = pooled_sigma(bgB, ok)
    if sigma is None or n < MIN_BACKGROUND_READINGS or not (sigma > 1e-14).all():
        return None, n
    return sigma, n


def marker_sigma(ds: Dataset) -> float | None:
    """The per-axis σ of one surveyed marker from the file's repeated sensor surveys
    (``survey_rms_m``: each sensor's RMS 3-D distance from the position kept, over
    ``survey_count`` surveys): √(mean RMS² · n/(n − 1) / 3) over the sensors surveyed at
    least twice; None where the file has no such surveys."""
    if ds.survey_rms_m is None:
        return None
    rms = np.asarray(ds.survey_rms_m, dtype=np.float64)
    if ds.survey_count is None:  # how many is not said: no small-sample correction
        ok, dof = np.isfinite(rms), np.ones(rms.shape)
    else:
        n = np.asarray(ds.survey_count, dtype=np.float64)
        ok = np.isfinite(rms) & (n >= 2)
        dof = np.where(ok, n / np.maximum(n - 1.0, 1.0), 1.0)  # the RMS about their own mean
    if not ok.any():
        return None
    return float(np.sqrt(np.mean(rms[ok] ** 2 * dof[ok]) / 3.0))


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
    noise_source: NoiseSource = field(default_factory=lambda: NoiseSource("bursts", math.nan, BURSTS))
    temperature_kind: str | None = None  # "temperature" or "time" (the drift's variable)
    count: np.ndarray | None = None  # (C, N, 3) readings behind each burst mean
    # the tracker's error: G (C, N, 3, K) = ∂B/∂p · σ_p per pose component, so that the pose
    # part of the covariance of configuration c is G_c G_cᵀ (its diagonal is sigma_pose²)
    pose_G: np.ndarray | None = None
    J_pos: np.ndarray | None = None  # (C, N, 3, 3) ∂B/∂position at the recorded poses
    tracker_sigma_m: float | None = None  # per axis; None where the file's pose_std is used per configuration
    tracker_source: str = "file"  # file, option, bench or estimated
    marker_sigma_m: float | None = None  # per-axis σ of one surveyed marker (:func:`marker_sigma`)

    @property
    def n_configs(self) -> int:
        return self.B.shape[0]

    @property
    def noise_measured(self) -> bool:
        return self.noise_source.measured

    def background_offsets(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The error of the subtracted background mean — one offset per sensor axis, shared by
        every configuration it was subtracted from: (C,) which mean each configuration's is,
        and (C, N, 3) its σ; None where no background mean was subtracted."""
        if self.sigma_bg is None:
            return None
        return np.zeros(self.n_configs, dtype=int), np.broadcast_to(self.sigma_bg, self.B.shape)

    def nearest_sensor_m(self) -> np.ndarray:
        """(C,) the distance from each configuration's magnet to the nearest sensor (m)."""
        d = np.linalg.norm(self.pose[:, None, :3] - self.ds.array.positions[None], axis=-1)
        return d.min(axis=1)

    def floor_rms(self, idx=None) -> float:
        """RMS over configurations, sensors and axes of the floor (the residual of a perfect
        model), over ``idx`` (default all)."""
        s = self.sigma if idx is None else self.sigma[idx]
        w = self.w if idx is None else self.w[idx]
        return float(np.sqrt(np.mean(s[w > 0] ** 2)))

    def noise_floor_rms(self) -> float:
        """RMS of the sensor-noise part of the floor (no tracker term)."""
        return float(np.sqrt(np.mean(self.sigma_noise[self.w > 0] ** 2)))

    def with_tracker_sigma(self, sigma_m: float, source: str | None = None) -> DiagnosisData:
        """The same data with the tracker's position error σ_t per axis in the floor and the
        weights of every configuration: σ² = σ²_noise + σ_t² Σ_k (∂B/∂p_k)²."""
        G = float(sigma_m) * self.J_pos
        var_pose = np.sum(G**2, axis=-1)
        sigma = np.sqrt(self.sigma_noise**2 + var_pose)
        used = self.w > 0 if self.count is None else self.count > 0
        return replace(self, sigma=sigma, w=np.where(used, 1.0 / sigma, 0.0), sigma_pose=np.sqrt(var_pose),
                       pose_G=G, tracker_sigma_m=float(sigma_m), tracker_source=source or self.tracker_source)

    def chi2_full(self, r: np.ndarray, per_sensor: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """χ² of each configuration's residual r (C, N, 3) under its full covariance
        D_c + G_c G_cᵀ (the pose error shared by its readings), and the number of readings
        used: under the floor χ²_c / k_c has mean 1, whatever the tracker's share.
        ``per_sensor``: (C, N) each, of each sensor's readings under their own block of that
        covariance (the marginal of those readings)."""
        C = self.n_configs
        shape = (C * r.shape[1], 3) if per_sensor else (C, r[0].size)
        used = (self.w > 0).reshape(shape)
        dinv = np.where(used, 1.0 / self.sigma_noise.reshape(shape) ** 2, 0.0)
        rr = np.where(used, r.reshape(shape), 0.0)
        chi = np.sum(rr**2 * dinv, axis=1)
        if self.pose_G is not None:
            G = self.pose_G.reshape(*shape, -1)
            A = np.einsum("cmk,cm,cml->ckl", G, dinv, G)
            b = np.einsum("cmk,cm,cm->ck", G, dinv, rr)
            eye = np.eye(A.shape[-1])[None]
            chi = chi - np.einsum("ck,ck->c", b, np.linalg.solve(A + eye, b[..., None])[..., 0])
        k = used.sum(axis=1)
        return (chi.reshape(C, -1), k.reshape(C, -1)) if per_sensor else (chi, k)

    def localize(self, model, idx: np.ndarray) -> np.ndarray:
        """Poses (len(idx), 6) by LM on the burst means of configurations ``idx``: on the
        point dipole (``model`` None) or on ``model`` (a :class:`Physics`, registration
        effects left out). Several runs (:mod:`calib.diagnosis.runs`) use each run's array."""
        from pirnet import lm
        from pirnet.forward import DipoleModel

        fm = (DipoleModel.for_magnet(self.ds.array, self.ds.magnet) if model is None
              else model.for_localization())
        return lm.solve(fm, self.B[idx], valid=self.w[idx] > 0).pose


#: the range searched for the tracker's error (m per axis)
TRACKER_SIGMA_RANGE_M = (1e-7, 5e-3)


def estimate_tracker_sigma(r: np.ndarray, d: DiagnosisData) -> float:
    """Maximum-likelihood σ_t (m, per axis) of the residual r (C, N, 3) under
    C_c = D_c + σ_t² J_c J_cᵀ (module docstring). With A_c = J_cᵀ D_c⁻¹ J_c = U Λ Uᵀ and
    β_c = Uᵀ J_cᵀ D_c⁻¹ r_c, −2 log L = Σ_c Σ_k [log(1 + σ_t² λ_ck) − β_ck² σ_t² / (1 + σ_t² λ_ck)]
    + const: a one-dimensional search in log σ_t. 0 where the residual wants none."""
    from scipy.optimize import minimize_scalar

    C = d.n_configs
    used = (d.w > 0).reshape(C, -1)
    dinv = np.where(used, 1.0 / d.sigma_noise.reshape(C, -1) ** 2, 0.0)
    rr = np.where(used, r.reshape(C, -1), 0.0)
    J = d.J_pos.reshape(C, used.shape[1], 3)
    A = np.einsum("cmk,cm,cml->ckl", J, dinv, J)
    b = np.einsum("cmk,cm,cm->ck", J, dinv, rr)
    lam, U = np.linalg.eigh(A)
    lam = np.maximum(lam, 0.0)
    beta2 = np.einsum("ckl,ck->cl", U, b) ** 2

    def nll(log_s: float) -> float:
        s2 = math.exp(2.0 * log_s)
        q = 1.0 + s2 * lam
        return float(np.sum(np.log(q) - beta2 * s2 / q))

    lo, hi = (math.log(x) for x in TRACKER_SIGMA_RANGE_M)
    grid = np.linspace(lo, hi, 60)  # the likelihood can have a shoulder: start from a grid
    k = int(np.argmin([nll(g) for g in grid]))
    a, b_ = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(nll, bounds=(a, b_), method="bounded", options={"xatol": 1e-4})
    # at the lower end the likelihood is flat: no tracker error is seen
    return 0.0 if k == 0 else float(math.exp(res.x))


def prepare(ds: Dataset, *, folds: int = 3, seed: int = 0, tracker_sigma_m: float | None = None,
            tracker_source: str = "option") -> DiagnosisData:
    """The diagnosis' data. ``tracker_sigma_m`` (from ``tracker_source``: "option" or
    "bench") is the tracker's position error per axis; given, it replaces the file's
    pose_std. Without it and without pose_std the floor starts with no tracker term and the
    source is "estimated": :func:`calib.diagnosis.engine.diagnose_data` estimates it."""
    r = prepare_readings(ds)
    notes = list(r.notes)
    if r.background_T is None:
        notes.append("no background capture: a uniform background and sensor offsets stay in "
                     "the residual (the 'background' and 'sensor_offset' effects can take them)")
    C, N = ds.n_configs, ds.n_sensors
    cnt, bg, sig1 = r.count, r.background_T, r.sigma_T
    if sig1 is not None:
        noise = NoiseSource("bursts", _rms(sig1), BURSTS)
    else:
        sig1, n_bg = background_sigma(ds)
        if sig1 is not None:
            noise = NoiseSource("background", _rms(sig1), f"measured from the scatter of the background "
                                                          f"captures ({n_bg} readings of each sensor axis)")
            notes.append(f"one reading per configuration: the noise is {noise.about}")
        else:
            noise = assumed_noise(ds.array)
            sig1 = np.full((N, 3), noise.sigma_T)
            notes.append(f"one reading per configuration and no background capture of ≥ {MIN_BACKGROUND_READINGS} "
                         f"readings: the noise is not measured; the floor assumes {noise.sigma_T * 1e6:.3g} µT per "
                         f"reading, {noise.about}; {TO_MEASURE_NOISE}")
    sig_noise = sig1[None] / np.sqrt(np.maximum(cnt, 1))
    # tracker pose uncertainty through the field gradient
    _, J = dipole_field_and_jacobian(ds.pose, ds.array.positions, ds.magnet.nominal_moment_Am2,
                                     ds.array.rotations)
    G = None
    if tracker_sigma_m is not None:
        source = tracker_source
        if ds.pose_std is not None:
            notes.append(f"the tracker's error is taken from the {tracker_source} "
                         f"({tracker_sigma_m * 1e3:.3g} mm per axis), not from the file's pose_std")
        var_pose = np.zeros_like(sig_noise)  # set by with_tracker_sigma below
    elif ds.pose_std is not None:
        source = "file"
        n_trk = ds.attrs.get("pose_std_n_samples")
        sp = np.asarray(ds.pose_std, dtype=np.float64)
        if n_trk:
            sp = sp / np.sqrt(float(n_trk))
        else:
            notes.append("pose_std does not say how many tracker samples it summarises; it is used "
                         "as the pose uncertainty itself (a conservative floor)")
        G = J * sp[:, None, None, :]
        var_pose = np.einsum("cnak,ck->cna", J**2, sp**2)
    else:
        source = "estimated"
        var_pose = np.zeros_like(sig_noise)  # estimated by the engine from the residual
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
    d = DiagnosisData(ds, r.B_mean, w, sigma, sig_noise, sig_pose, r.pose, ctx,
                      split, sigma_bg, notes, noise, temp_kind, cnt, G, J[..., :3].copy(),
                      None, source, marker_sigma(ds))
    return d.with_tracker_sigma(tracker_sigma_m, source) if tracker_sigma_m is not None else d
