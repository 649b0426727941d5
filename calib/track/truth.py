"""A track scored as a lab scores its own recordings: the tracker's poses brought onto the
array's clock by the estimated lag (:func:`ground_truth`), the track length and Fréchet distance
(:func:`track_metrics`), and the summary ``calib track`` prints and writes (:func:`track_summary`)."""

from __future__ import annotations

import math
import os

import numpy as np

from calib.data.files import sha256_file
from calib.data.frames import StreamFrames
from pirnet.metrics import frechet_distance, track_length
from pirnet.tracking.clock import estimate_lag, poses_at

MAX_LAG_UNCERTAINTY_S = 0.010  # a lag estimate less certain than this is not applied

def ground_truth(sf: StreamFrames, pose) -> tuple[np.ndarray | None, dict]:
    """The tracker's poses at the frames' times (F, 6), the tracker's clock brought onto the
    array's by the lag estimated between them and ``pose`` (the frames' own localization,
    e.g. the dipole LM's), and what was estimated. A hold (no motion to correlate) takes lag
    0, which is exact for a static pose."""
    if sf.pose is None or sf.pose_t is None or len(sf.pose_t) < 2:
        return None, {"lag_s": None, "reason": "the recording has no tracker poses"}
    est = estimate_lag(sf.t, pose, sf.pose_t, sf.pose)
    usable = est.ok and math.isfinite(est.uncertainty_s) and est.uncertainty_s <= MAX_LAG_UNCERTAINTY_S
    lag = est.lag_s if usable else 0.0
    reason = est.reason if not est.ok else "" if usable else (
        f"the lag is too uncertain to use (±{est.uncertainty_s * 1e3:.0f} ms: too little motion to correlate); "
        "taken as 0")
    info = {"lag_s": est.lag_s if est.ok else None, "lag_uncertainty_s": est.uncertainty_s if est.ok else None,
            "correlation": est.correlation, "used_lag_s": lag, "reason": reason}
    return poses_at(sf.t, sf.pose_t, sf.pose, lag), info


TRACK_LENGTH_RATE_HZ = 10.0  # track length is measured on the track taken at this rate


def track_metrics(t, pose, gt) -> dict:
    """Track length (on the track taken at :data:`TRACK_LENGTH_RATE_HZ`: at the sensor's
    200 Hz a track length mostly sums the frame-to-frame jitter, 9 000 steps of tens of µm
    over a 45 s withdrawal) and the Fréchet distance to ``gt`` (same sampling), mm."""
    t, pose, gt = np.asarray(t), np.asarray(pose), np.asarray(gt)
    m = np.isfinite(pose).all(axis=1) & np.isfinite(gt).all(axis=1)
    if m.sum() < 2:
        return {"track_length_mm": None, "frechet_mm": None}
    step = max(1, int(round((len(t) - 1) / max(t[-1] - t[0], 1e-9) / TRACK_LENGTH_RATE_HZ)))
    p, g = pose[m][::step], gt[m][::step]
    return {"track_length_mm": track_length(p) * 1e3, "frechet_mm": frechet_distance(p[:, :3], g[:, :3]) * 1e3}


def track_summary(sf: StreamFrames, result, dataset) -> tuple[dict, np.ndarray | None]:
    """The summary of ``result`` (:class:`calib.track.run.TrackResult`), the track of the stream
    ``sf`` of ``dataset``, as ``calib track`` writes it: with the dataset and its hash, the
    clock lag, and against the tracker's poses (:func:`ground_truth`) the errors, the track
    length and the Fréchet distance of the raw and the filtered track. Also those poses (None:
    the recording has none)."""
    gt, lag = ground_truth(sf, result.pose)
    summary = result.summary(gt=gt)
    summary["dataset"], summary["dataset_sha256"] = os.fspath(dataset), sha256_file(dataset)
    summary["clock_lag"] = lag
    if gt is not None:
        summary["track"] = {"rate_hz": TRACK_LENGTH_RATE_HZ,
                            "ground_truth_length_mm": track_metrics(sf.t, gt, gt)["track_length_mm"]}
        for kind, pose in (("raw", result.pose), ("filtered", result.pose_filtered)):
            if pose is not None:
                summary["track"][kind] = track_metrics(sf.t, pose, gt)
    return summary, gt
