"""The quality verdict of a localized frame: the reasons (bits of :data:`QUALITY`) it cannot
be trusted, and the share of flagged frames above which a run exits 1 (:data:`UNTRUSTED_RUN`)."""

from __future__ import annotations

import numpy as np

from calib.data.frames import Frames
from pirnet import lm

#: the quality verdict of a localized frame: bits of the reasons it cannot be trusted
QUALITY = {"no_signal": 1, "poor_fit": 2, "not_converged": 4, "far": 8, "outside_table": 16,
           "outside_workspace": 32}
QUALITY_MEANING = {
    "no_signal": "the readings carry no magnet: their RMS is under {snr:g}× the noise",
    "poor_fit": "the model leaves over {fit:.0%} of the field unexplained",
    "not_converged": "LM did not converge",
    "far": "the estimate is over {far:g} m from the array",
    "outside_table": "outside the lookup table's grid (the LM's pose, uncorrected)",
    "outside_workspace": "outside the workspace the model was made for (its correction extrapolates)",
}
MIN_SNR = 5.0  # signal RMS over noise RMS under which a frame has no magnet in it
MAX_UNEXPLAINED = 0.05  # share of the field energy a trusted fit may leave (docs/solver.md)
MAX_DISTANCE_M = 0.5  # from the array's centre
UNTRUSTED_RUN = 0.5  # a run with more flagged frames than this exits 1


def flag_meanings(names, meanings: dict | None = None) -> dict[str, str]:
    """What each flag of ``names`` means, in words with this verdict's thresholds filled in
    (``meanings``: the table, default :data:`QUALITY_MEANING`; a tracker's adds its own) — the
    one text of a flag every output gives."""
    table = QUALITY_MEANING if meanings is None else meanings
    return {k: table[k].format(snr=MIN_SNR, fit=MAX_UNEXPLAINED, far=MAX_DISTANCE_M) for k in names}


def quality(fr: Frames, pose: np.ndarray, res, table_flags: np.ndarray, center: np.ndarray,
            workspace=None) -> np.ndarray:
    """The reasons (bit mask, :data:`QUALITY`) each frame cannot be trusted; 0 for a good one.

    ``no_signal``: the RMS of the valid readings is under :data:`MIN_SNR` times their noise
    (measured, else the sensors' nominal σ); ``poor_fit``: the fit leaves more than
    :data:`MAX_UNEXPLAINED` of the field's energy unexplained (the same share the LM's
    acceptance rule takes as a wrong basin); ``not_converged``; ``far``: more than
    :data:`MAX_DISTANCE_M` from the array's centre; ``outside_table``: a LUT query outside
    its grid; ``outside_workspace``: the estimate outside ``workspace`` (a learned model's,
    :class:`pirnet.workspace.Workspace`)."""
    P = pose.shape[0]
    v = fr.valid
    n = np.maximum(v.sum(axis=(1, 2)), 1)
    B = np.where(v, np.nan_to_num(fr.B), 0.0)
    sig = lm.NOMINAL_SIGMA_T if fr.noise_T is None else np.where(v, np.nan_to_num(fr.noise_T, nan=np.inf), np.inf)
    snr = np.sqrt((np.where(v, (B / sig) ** 2, 0.0)).sum(axis=(1, 2)) / n)
    reasons = np.zeros(P, dtype=np.uint8)
    reasons[snr < MIN_SNR] |= QUALITY["no_signal"]
    if res is not None:
        signal_rms = np.sqrt((B * B).sum(axis=(1, 2)) / n)
        with np.errstate(invalid="ignore", divide="ignore"):
            unexplained = (res.rms_T / signal_rms) ** 2
        reasons[~(unexplained <= MAX_UNEXPLAINED)] |= QUALITY["poor_fit"]
        reasons[~res.converged] |= QUALITY["not_converged"]
    reasons[~(np.linalg.norm(pose[:, :3] - center, axis=1) <= MAX_DISTANCE_M)] |= QUALITY["far"]
    reasons[np.asarray(table_flags, dtype=bool)] |= QUALITY["outside_table"]
    if workspace is not None:
        reasons[~workspace.contains(pose)] |= QUALITY["outside_workspace"]
    return reasons


def reason_counts(reasons: np.ndarray) -> dict:
    return {name: int(((reasons & bit) != 0).sum()) for name, bit in QUALITY.items() if ((reasons & bit) != 0).any()}
