"""The one preparation of a dataset's readings, for every command.

``calib localize``, ``calib diagnose``, ``calib finetune`` and ``calib pretrain --like`` read a
dataset's readings through :func:`prepare_readings`, so one file gives every command the
same readings:

* **validity** — a reading component is used only when its sample is marked valid
  (``/configs/valid``), it is finite, it lies below :data:`SATURATION_MARGIN` of the full
  scale (hard clipping), and the sensor did not flag the reading as overflowed
  (``/configs/overflow``, the QMC5883L's OVL bit: all three axes of that reading);
* **background** — the mean of the recorded background captures is subtracted;
* **noise** — σ of one reading, per sensor and axis, pooled from the scatter of the used
  readings within bursts (not measured with one reading per configuration);
* **burst means** — each configuration's mean over its used readings, with the number of
  readings behind each value (0: the value is not used) and its σ/√count.

:func:`prepare_frames` turns that into what a localization fits: the burst means, or every
reading on its own (``per_sample``). :func:`register_ground_truth` applies a diagnosis'
registration effects to the recorded poses the frames are scored against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calib.data.dataset import Dataset, DatasetError
from pirnet.augmented import REGISTRATION_EFFECTS, Context

SATURATION_MARGIN = 0.999  # a reading at ≥ 99.9 % of full scale is treated as clipped


@dataclass
class Readings:
    """Every reading of a dataset as the commands use it (SI, float64)."""

    B: np.ndarray  # (C, S, N, 3) readings, background subtracted (when it was)
    valid: np.ndarray  # (C, S, N, 3) bool: the validity rule
    B_mean: np.ndarray  # (C, N, 3) burst means over the valid readings (0 where count is 0)
    count: np.ndarray  # (C, N, 3) number of valid readings behind each burst mean
    sigma_T: np.ndarray | None  # (N, 3) σ of one reading within a burst; None: not measured
    background_T: np.ndarray | None  # (N, 3) the subtracted background mean, or None
    pose: np.ndarray  # (C, 6) recorded poses
    notes: list[str] = field(default_factory=list)

    @property
    def noise_mean_T(self) -> np.ndarray | None:
        """(C, N, 3) σ of each burst mean, σ/√count; None when σ is not measured."""
        if self.sigma_T is None:
            return None
        return self.sigma_T / np.sqrt(np.maximum(self.count, 1))


@dataclass
class Frames:
    """What is fitted: B (P, N, 3), its σ (P, N, 3) or None, the mask, and provenance."""

    B: np.ndarray
    valid: np.ndarray  # (P, N, 3) bool
    noise_T: np.ndarray | None
    gt: np.ndarray  # (P, 6)
    config_index: np.ndarray
    sample_index: np.ndarray  # −1 for a burst mean
    count: np.ndarray  # (P, N, 3) readings behind each value (0 or 1 for single readings)
    notes: list[str] = field(default_factory=list)


def saturated_readings(B: np.ndarray, full_scale_T: float | None, overflow=None) -> np.ndarray:
    """(…, N, 3) bool: the reading components the validity rule leaves out as saturated — at
    or above :data:`SATURATION_MARGIN` of ``full_scale_T`` (None: no full scale declared), or
    of a reading the sensor flagged overflowed (``overflow`` (…, N), all three axes). ``B``
    as read, before any background is subtracted."""
    finite = np.isfinite(B)
    clipped = np.zeros(B.shape, dtype=bool)
    if full_scale_T:
        clipped = np.abs(np.where(finite, B, 0.0)) >= SATURATION_MARGIN * full_scale_T
    if overflow is not None:
        clipped = clipped | np.asarray(overflow, dtype=bool)[..., None]
    return clipped


def burst_means(B: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each burst's mean over its ``valid`` readings of ``B`` (C, S, N, 3) — 0 where none is —
    and the count behind each value (C, N, 3)."""
    count = valid.sum(axis=1)
    return np.where(valid, B, 0.0).sum(axis=1) / np.maximum(count, 1), count


def live_burst(burst_T, full_scale_T: float | None, *, overflow=None,
               background_T=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One burst as it is collected (``burst_T`` (S, N, 3), sensor axes, T; ``overflow`` (S, N)
    the OVL flags; ``background_T`` (N, 3) the session's background mean, or None), under
    the rule a file's bursts are read with: its mean (N, 3) over the readings that are
    finite and not saturated, background less, the mask of the values that have one (N, 3),
    and which sensors had a reading left out as saturated (N,)."""
    B = np.asarray(burst_T, dtype=np.float64)[None]
    clipped = saturated_readings(B, full_scale_T, None if overflow is None else np.asarray(overflow)[None])
    valid = np.isfinite(B) & ~clipped
    if background_T is not None:
        B = B - np.asarray(background_T, dtype=np.float64)
    mean, count = burst_means(B, valid)
    return mean[0], count[0] > 0, clipped[0].any(axis=(0, 2))


def valid_readings(ds: Dataset) -> tuple[np.ndarray, list[str]]:
    """(C, S, N, 3) bool, the validity rule, and notes on what it left out."""
    B = np.asarray(ds.B, dtype=np.float64)
    C, S, N = B.shape[:3]
    sample_ok = ds.valid_mask()[:, :, None, None]
    finite = np.isfinite(B)
    ovl = None
    if "overflow" in ds.extras:
        ovl = np.asarray(ds.extras["overflow"], dtype=bool)
        if ovl.shape != (C, S, N):
            raise DatasetError(f"{ds.path}: /configs/overflow: has shape {ovl.shape}, expected "
                               f"{(C, S, N)} (one flag per reading of each sensor)")
    clipped = saturated_readings(B, ds.array.full_scale_T, ovl)
    notes = []
    n_clip = int((clipped & sample_ok).any(axis=-1).sum())
    if n_clip:
        notes.append(f"{n_clip} sensor readings at full scale or flagged as overflowed were "
                     "left out (saturated)")
    n_bad = int((~finite & sample_ok).any(axis=-1).sum())
    if n_bad:
        notes.append(f"{n_bad} non-finite sensor readings in samples marked valid were left out")
    return sample_ok & finite & ~clipped, notes


def pooled_sigma(B: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """σ of one reading per sensor and axis (N, 3), pooled over bursts from the scatter of
    the ``valid`` readings of ``B`` (C, S, N, 3) about their burst mean, with Σ(n − 1)
    degrees of freedom. None when no burst holds two valid readings. A sensor axis with no
    two valid readings in any burst takes the median σ of the others (and a note says so)."""
    if B.shape[1] < 2:
        return None, None
    n = valid.sum(axis=1)  # (C, N, 3)
    Bv = np.where(valid, B, 0.0)
    mean = Bv.sum(axis=1) / np.maximum(n, 1)
    dev = np.where(valid, Bv - mean[:, None], 0.0)
    dof = np.maximum(n - 1, 0).sum(axis=0)  # (N, 3)
    if not (dof > 0).any():
        return None, None
    sigma = np.sqrt(np.maximum((dev**2).sum(axis=(0, 1)) / np.maximum(dof, 1), 1e-30))
    note = None
    if not (dof > 0).all():
        sigma = np.where(dof > 0, sigma, np.median(sigma[dof > 0]))
        note = (f"{int((dof == 0).sum())} sensor axes never had two valid readings in one burst: "
                "their noise is taken as the median of the others'")
    return sigma, note


def _subtract_background(ds: Dataset, B: np.ndarray, notes: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """``B`` less the mean of the background captures (and a note saying so), and that mean
    (None, ``B`` unchanged, when the file has none)."""
    bg = ds.background_mean()
    if bg is None:
        return B, None
    notes.append(f"background subtracted: mean of {ds.background_B.shape[0]} capture(s), "
                 f"|B_bg| median {np.median(np.linalg.norm(bg, axis=1)) * 1e6:.1f} µT")
    return B - bg, bg


def prepare_readings(ds: Dataset, *, subtract_background: bool = True) -> Readings:
    """``ds``'s readings under the validity rule, background subtracted, with the pooled
    within-burst σ and the burst means (see the module's description)."""
    B = np.asarray(ds.B, dtype=np.float64)
    valid, notes = valid_readings(ds)
    sigma, note = pooled_sigma(B, valid)
    notes += [note] if note else []
    B, bg = _subtract_background(ds, B, notes) if subtract_background else (B, None)
    B_mean, count = burst_means(B, valid)
    return Readings(B, valid, B_mean, count, sigma, bg, np.asarray(ds.pose, dtype=np.float64), notes)


def prepare_frames(ds: Dataset, *, per_sample: bool = False, subtract_background: bool = True) -> Frames:
    """What a localization of ``ds`` fits: its burst means, or (``per_sample``) every reading."""
    r = prepare_readings(ds, subtract_background=subtract_background)
    notes = list(r.notes)
    if r.sigma_T is None:
        notes.append("one reading per configuration: noise not measured, the covariance is "
                     "scaled by each frame's residual instead of being the Cramér–Rao bound")
    C, S, N = r.B.shape[:3]
    if per_sample:
        Bf = r.B.reshape(C * S, N, 3)
        valid = r.valid.reshape(C * S, N, 3)
        noise = None if r.sigma_T is None else np.broadcast_to(r.sigma_T, Bf.shape)
        return Frames(Bf, valid, None if noise is None else np.ascontiguousarray(noise),
                      np.repeat(r.pose, S, axis=0), np.repeat(np.arange(C), S),
                      np.tile(np.arange(S), C), valid.astype(np.int64), notes)
    return Frames(r.B_mean, r.count > 0, r.noise_mean_T, r.pose, np.arange(C), np.full(C, -1),
                  r.count, notes)


@dataclass
class StreamFrames:
    """A recording's ``/stream`` as tracking fits it: the frames on the array's clock,
    background subtracted, the validity rule, σ of one reading, and the tracker's poses on
    its own clock (None when the recording has none)."""

    B: np.ndarray  # (F, N, 3)
    t: np.ndarray  # (F,) s, the array's clock
    valid: np.ndarray  # (F, N, 3) bool
    noise_T: np.ndarray | None  # (N, 3) σ of one reading, from the background captures' scatter
    pose: np.ndarray | None  # (G, 6) the tracker's poses
    pose_t: np.ndarray | None  # (G,) s, the tracker's clock
    notes: list[str] = field(default_factory=list)


def prepare_stream(ds: Dataset, *, subtract_background: bool = True) -> StreamFrames:
    """``ds``'s stream under the same rules as its bursts: finite, below
    :data:`SATURATION_MARGIN` of the full scale, the mean background capture subtracted; σ of
    one reading pooled from the background captures (the magnet is off then: the scatter is
    the sensors' own noise). :class:`DatasetError` when the file has no stream."""
    st = ds.stream
    if not st or "B" not in st or "t" not in st:
        raise DatasetError(f"{ds.path}: no /stream to track (a recording of calib track --bench or calib "
                           "simulate --plan TRAJECTORY.toml has one; a collection run of bursts has not)")
    B = np.asarray(st["B"], dtype=np.float64)
    t = np.asarray(st["t"], dtype=np.float64)
    notes: list[str] = []
    finite = np.isfinite(B)
    clipped = saturated_readings(B, ds.array.full_scale_T)
    if clipped.any():
        notes.append(f"{int(clipped.any(axis=-1).sum())} sensor readings at full scale were left out (saturated)")
    valid = finite & ~clipped
    sigma = None
    if ds.background_B is not None:
        bgB = np.asarray(ds.background_B, dtype=np.float64)  # (K, S, N, 3)
        sigma, note = pooled_sigma(bgB, np.isfinite(bgB))
        notes += [note] if note else []
    B, bg = _subtract_background(ds, B, notes) if subtract_background else (B, None)
    if sigma is None:
        notes.append("no background capture with two readings: noise not measured, the covariance is "
                     "scaled by each frame's residual")
    pose = st.get("pose")
    pose_t = st.get("pose_t")
    return StreamFrames(B, t, valid, sigma, None if pose is None else np.asarray(pose, dtype=np.float64),
                        None if pose_t is None else np.asarray(pose_t, dtype=np.float64), notes)


# /configs/tracker_free_pose of a simulated run: the pose a noise-free tracker would record
# through the file's registrations. Never an input of a method: it splits a simulated run's
# position error into the tracker's and the method's (calib.localize, docs/sim-bench.md).
TRACKER_FREE_POSE = "tracker_free_pose"


def tracker_free_truth(ds: Dataset, configs: np.ndarray, physics=None) -> np.ndarray | None:
    """(P, 6) the tracker-free poses of ``ds``'s configurations ``configs`` (a simulated run's
    :data:`TRACKER_FREE_POSE`, with ``physics``' registration effects applied as to the
    recorded poses), or None when the file has none."""
    free = ds.extras.get(TRACKER_FREE_POSE)
    if free is None:
        return None
    poses = np.asarray(free, np.float64)[np.asarray(configs, int)]
    return poses if physics is None else register_ground_truth(ds, physics, poses, configs)[0]


def register_ground_truth(ds: Dataset, physics, poses: np.ndarray, configs: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Apply the diagnosis' registration effects (magnet offset, magnetic axis) to recorded
    body ``poses`` of ``ds``'s configurations ``configs``: the errors are then those of the
    magnetic pose. Returns the poses (unchanged when nothing applies) and a note, or None."""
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
