"""What is left: the held-out residual of the selected physics against the floor, pooled and
region by region (:func:`what_is_left`).

Each held-out configuration's χ² per reading under its full covariance (sensor noise and the
tracker's error through the field gradient), of the residual with the subtracted background
mean's shared error taken out (:func:`offset_free`), against 1: a one-sided signed-rank test
over configurations (:func:`left_over`), and a residual above :data:`UNEXPLAINED_RATIO` × the
floor. Pooled over every configuration, and per region (:func:`unexplained_regions`: halves
and thirds of the heights and of the distances to the nearest sensor, each sensor's
readings), each against its own floor, Holm-corrected over the regions (:func:`holm`) at
:data:`~calib.diagnosis.significance.P_SIGNIFICANT`. ``unexplained.status``
(:func:`unexplained_status`, docs/diagnosis.md) says whether anything is significant; where
the noise is assumed, :func:`noise_note` says how large a sensor noise would account for
what is left.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from calib.diagnosis.data import TO_MEASURE_NOISE, DiagnosisData
from calib.diagnosis.significance import P_SIGNIFICANT, signed_rank_p

UNEXPLAINED_RATIO = 1.2
#: what is left is also judged region by region: the held-out configurations in halves and in
#: thirds of their heights and of their distances to the nearest sensor, and each sensor's
#: readings; one family, Holm-corrected at P_SIGNIFICANT
REGION_SPLITS = (2, 3)
#: ``unexplained.status``: nothing significant; significant, but the residual within
#: UNEXPLAINED_RATIO of the floor (the floor's own uncertainty); significant and above it
UNEXPLAINED_STATUS = ("at_floor", "within_floor_uncertainty", "unexplained")


def holm(p) -> np.ndarray:
    """Holm's step-down adjusted p-values of a family of tests: each one is significant at a
    family-wise level α when its adjusted p is below α."""
    p = np.asarray(p, float)
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (p.size - np.arange(p.size))))
    out = np.empty(p.size)
    out[order] = adj
    return out


def offset_free(d: DiagnosisData, r: np.ndarray) -> tuple[DiagnosisData, np.ndarray]:
    """The data and held-out residual ``r`` (C, N, 3) the test of what is left is taken on:
    the error of a subtracted background mean is one offset per sensor axis shared by every
    configuration it was subtracted from, not noise independent from one configuration to the
    next, so each sensor axis' (inverse-variance weighted) mean over those configurations is
    taken out of ``r`` and that error out of the sensor noise (unchanged where no background
    was subtracted). Otherwise a sensor whose background mean happens to be 3σ off makes all
    its configurations' χ² exceed 1 together."""
    bo = d.background_offsets()
    if bo is None:
        return d, r
    group, s_bg = bo
    used = d.w > 0
    out = r.copy()
    for g in np.unique(group):
        m = group == g
        w2 = np.where(used[m], d.w[m] ** 2, 0.0)
        mean = (w2 * r[m]).sum(axis=0) / np.maximum(w2.sum(axis=0), 1e-300)
        out[m] = np.where(used[m], r[m] - mean, r[m])
    noise = np.sqrt(np.maximum(d.sigma_noise**2 - s_bg**2, 1e-30))
    return dataclasses.replace(d, sigma_noise=noise), out


def left_over(d: DiagnosisData, r: np.ndarray, chi: np.ndarray, k: np.ndarray, configs: np.ndarray,
              sensor: int | None = None) -> dict:
    """The held-out residual ``r`` (C, N, 3) of the configurations ``configs`` (a (C,) mask) —
    of one sensor's readings where ``sensor`` is given — against their own floor: its RMS, the
    floor's and its parts', their ratio, and the test of what is left: each configuration's χ²
    per reading (``chi``, ``k``: of the region's readings under their full covariance, one
    per configuration of ``configs``, of :func:`offset_free`'s residual) against 1, one-sided
    signed-rank."""
    sl = (configs, slice(None)) if sensor is None else (configs, sensor)
    used = d.w[sl] > 0

    def rms(x):
        return float(np.sqrt(np.mean(x[sl][used] ** 2))) if used.any() else 0.0

    rms_T, floor = rms(r), rms(d.sigma)
    keep = k > 0
    return {"n": int(keep.sum()), "rms_T": rms_T, "floor_T": floor,
            "floor_parts_T": {"sensor_noise": rms(d.sigma_noise), "tracker_pose": rms(d.sigma_pose)},
            "ratio": rms_T / floor if floor > 0 else math.inf,
            "chi2_per_reading": float(chi.sum() / max(int(k.sum()), 1)),
            "p": signed_rank_p(chi[keep] / k[keep] - 1.0)}


def _bands(v: np.ndarray) -> list[np.ndarray]:
    """Masks of the halves and thirds (:data:`REGION_SPLITS`) of ``v`` by its quantiles, each
    band once (ties at a quantile can make a third a half), none that is every value."""
    out: list[np.ndarray] = []
    for k in REGION_SPLITS:
        edges = np.unique(np.quantile(v, np.linspace(0, 1, k + 1)))
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (v >= lo) & ((v <= hi) if hi == edges[-1] else (v < hi))
            if 2 <= m.sum() < v.size and not any(np.array_equal(m, o) for o in out):
                out.append(m)
    return out


def unexplained_regions(d: DiagnosisData, r: np.ndarray) -> list[dict]:
    """What is left, region by region (:data:`REGION_SPLITS`): the held-out configurations by
    height band and by band of distance to the nearest sensor, and each sensor's readings;
    each with :func:`left_over`, its Holm-adjusted p over the regions (``p_holm``) and
    whether it is significant: ``p_holm`` < P_SIGNIFICANT and its residual above
    UNEXPLAINED_RATIO × its own floor."""
    d0, r0 = offset_free(d, r)
    chi, k = d0.chi2_full(r0)
    chi_s, k_s = d0.chi2_full(r0, per_sensor=True)
    arr = d.ds.array
    out = []
    for kind, v in (("height", d.pose[:, 2]), ("distance_to_nearest_sensor", d.nearest_sensor_m())):
        for m in _bands(v):
            out.append({"kind": kind, "range_m": [float(v[m].min()), float(v[m].max())], "sensor": None,
                        "sensor_label": None, **left_over(d, r, chi[m], k[m], m)})
    every = np.ones(d.n_configs, dtype=bool)
    for i in range(arr.n):
        out.append({"kind": "sensor", "range_m": None, "sensor": i, "sensor_label": arr.label(i),
                    **left_over(d, r, chi_s[:, i], k_s[:, i], every, i)})
    adj = holm([g["p"] for g in out])
    for g, pa in zip(out, adj):
        g["p_holm"] = float(pa)
        g["significant"] = bool(pa < P_SIGNIFICANT and g["ratio"] > UNEXPLAINED_RATIO)
    return out


def region_order(g: dict) -> tuple[float, float]:
    """The order of regions by significance: the smallest Holm-adjusted p first, then the
    largest ratio to the floor."""
    return g["p_holm"], -g["ratio"]


def unexplained_status(pooled: dict, regions: list[dict]) -> str:
    """:data:`UNEXPLAINED_STATUS` of what is left: "unexplained" where the pooled test or a
    region is significant (p, Holm-adjusted for a region, below P_SIGNIFICANT and the residual
    above UNEXPLAINED_RATIO × its floor); "within_floor_uncertainty" where a p is below
    P_SIGNIFICANT but only the ratio guard clears it; else "at_floor"."""
    if pooled["significant"] or any(g["significant"] for g in regions):
        return "unexplained"
    if pooled["p"] < P_SIGNIFICANT or any(g["p_holm"] < P_SIGNIFICANT for g in regions):
        return "within_floor_uncertainty"
    return "at_floor"


@dataclass
class LeftOver:
    """What is left, judged (:func:`what_is_left`)."""

    pooled: dict  # :func:`left_over` of every configuration, and whether it is significant
    t: float  # the t-statistic of the χ² per reading against 1, for comparison
    regions: list[dict]  # :func:`unexplained_regions`
    status: str  # one of :data:`UNEXPLAINED_STATUS`

    @property
    def significant(self) -> bool:
        return self.status == "unexplained"

    @property
    def flagged(self) -> list[dict]:
        """The significant regions, the most significant first (:func:`region_order`)."""
        return sorted((g for g in self.regions if g["significant"]), key=region_order)


def what_is_left(d: DiagnosisData, r: np.ndarray) -> LeftOver:
    """Is the held-out residual ``r`` (C, N, 3) of the selected physics still above the floor?
    Each configuration's χ² under its full covariance (the pose error shared by its readings)
    per reading, against 1: a one-sided signed-rank test over configurations, and more than
    UNEXPLAINED_RATIO × the floor; pooled and per region."""
    d0, r0 = offset_free(d, r)
    chi_full, k_used = d0.chi2_full(r0)
    per_c = chi_full / np.maximum(k_used, 1)
    n = per_c.size
    t = float((per_c.mean() - 1.0) / (per_c.std(ddof=1) / math.sqrt(n))) if n > 1 and per_c.std() > 0 else 0.0
    pooled = left_over(d, r, chi_full, k_used, np.ones(d.n_configs, dtype=bool))
    pooled["significant"] = bool(pooled["p"] < P_SIGNIFICANT and pooled["ratio"] > UNEXPLAINED_RATIO)
    regions = unexplained_regions(d, r)
    return LeftOver(pooled, t, regions, unexplained_status(pooled, regions))


def noise_note(d: DiagnosisData, left: LeftOver) -> str | None:
    """Where the noise is assumed and a region is significant, the note of how large a sensor
    noise would account for what is left there (None otherwise): with one reading per
    configuration, a noise σ' per reading instead of the assumed σ adds σ'² − σ² to every
    reading's variance; the most significant region's excess says how large σ' would be."""
    flagged = left.flagged
    if not flagged or d.noise_measured:
        return None
    g = flagged[0]
    implied = math.sqrt(g["floor_parts_T"]["sensor_noise"] ** 2 + max(g["rms_T"] ** 2 - g["floor_T"] ** 2, 0.0))
    return (f"the noise is assumed ({d.noise_source.sigma_T * 1e6:.3g} µT per reading, "
            f"{d.noise_source.about}): a sensor noise of {implied * 1e6:.3g} µT per reading would "
            f"account for what is left in the most significant region; {TO_MEASURE_NOISE}")
