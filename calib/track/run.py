"""Dynamic tracking: a stream of frames localized one by one at the sensor's rate.

:func:`track_stream` takes the frames of a recording (``/stream/B``, ``/stream/t``) or of a
live source replayed from them, and for each frame, in order:

1. optionally removes the interference learnt by linear blind source separation
   (:class:`pirnet.tracking.bss.InterferenceSeparator`, streaming ``push``);
2. solves it with the method (:class:`calib.localize.Method`: lm, physics, loop, lut),
   **warm-started from the previous frame's LM pose** when that frame could be trusted
   (:func:`pirnet.lm.solve` tries the warm start first and falls back to its cold starts);
3. gives it the quality verdict of ``calib localize`` (:func:`calib.localize.quality`,
   :data:`calib.localize.QUALITY` bits);
4. optionally passes it through the adaptive Kalman filter
   (:class:`pirnet.tracking.filter.PoseFilter`): a trusted frame updates it (with the LM's
   5×5 covariance), a frame the verdict rejects only moves it on in time, a frame whose
   innovation fails the filter's χ² gate is flagged ``gated``.

The time each frame took (``compute_s``) and its latency (``latency_s``: the same when the
frames are processed as fast as they come; in a realtime replay, from the frame's arrival to
its output, waiting included) are measured per frame.

**Realtime replay** (``realtime=True``): frames arrive at their recorded times (or every
1/``rate_hz`` s) into a bounded buffer (:data:`BUFFER_FRAMES`). A frame that arrives while
the solver is busy waits there; the solver takes the oldest waiting frame, so after a stall (a
slow frame, another process taking the core) it catches up on every frame that waited. A
frame is **lost** only when more than the buffer holds are waiting: the oldest go, **dropped,
counted and listed** (``TrackResult.dropped``, flag ``dropped``), never silently. The
latency from a frame's arrival to its pose — the worst, p95 and p99 — says how far behind
the output fell.

Output: :func:`write_track` writes the ``pirnet-track/1`` file (HDF5, the ``/stream`` style:
one row per frame), atomically through :func:`calib.data.files.atomic_path`.
"""

from __future__ import annotations

import gc
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace

import h5py
import numpy as np

from calib.data.files import atomic_path, sha256_file
from calib.errors import UserError
from calib.localize import (
    QUALITY,
    QUALITY_MEANING,
    UNTRUSTED_RUN,
    Method,
    flag_meanings,
    quality,
)
from pirnet import lm
from pirnet.metrics import orientation_error_deg, position_error, summarize
from pirnet.tracking.bss import InterferenceSeparator, SeparatorConfig
from pirnet.tracking.filter import FilterConfig, PoseFilter

TRACK_METHODS = ("lm", "physics", "loop", "lut")  # the methods that track a stream
TRACK_SCHEMA = "pirnet-track/1"
SUMMARY_SCHEMA = "pirnet-track-summary/1"
#: a realtime replay's buffer of arrived frames waiting for the solver (1.28 s at the sensor's 200 Hz):
#: after a stall the solver catches up on all of them; only frames beyond it are lost
BUFFER_FRAMES = 256

#: the per-frame flag bits: calib.localize's quality verdict, and the tracker's own
TRACK_FLAGS = {**QUALITY, "dropped": 32, "gated": 64}
TRACK_FLAG_MEANING = {
    **QUALITY_MEANING,
    "dropped": "lost: more frames were waiting than the realtime buffer holds (realtime replay)",
    "gated": "the filter rejected it: its innovation failed the χ² gate",
}
#: verdicts that keep a frame out of the filter (the LUT's uncorrected pose still measures)
NOT_FED = QUALITY["no_signal"] | QUALITY["poor_fit"] | QUALITY["not_converged"] | QUALITY["far"]


class _WallClock:
    """The clock a realtime replay runs on: ``now()`` (s, monotonic) and ``sleep(s)``."""

    now = staticmethod(time.perf_counter)
    sleep = staticmethod(time.sleep)


@dataclass
class TrackResult:
    """One stream tracked: per frame (F) the time ``t`` (s), the method's pose (``pose``,
    (F, 6), NaN for a dropped frame), the filter's (``pose_filtered``, None without a
    filter; NaN where it had no state), the flag bits (``reasons``, :data:`TRACK_FLAGS`;
    0: a good frame), ``latency_s`` and ``compute_s`` (NaN: dropped), LM ``iterations``
    (−1: not solved or no LM), whether a warm start was offered (``warm``), the filter's
    NIS (NaN: none); the ``dropped`` frame indices."""

    t: np.ndarray
    pose: np.ndarray
    pose_filtered: np.ndarray | None
    reasons: np.ndarray
    latency_s: np.ndarray
    compute_s: np.ndarray
    iterations: np.ndarray
    warm: np.ndarray
    nis: np.ndarray
    dropped: np.ndarray
    method: str = ""
    label: str = ""
    realtime: bool = False
    rate_hz: float | None = None  # the replay rate asked for (None: the recorded times)
    wall_s: float = 0.0  # the whole run
    filter_config: FilterConfig | None = None
    separator_config: SeparatorConfig | None = None
    filtered_cov: np.ndarray | None = None  # (F, 5, 5) the filter's covariance, in filtered_basis
    filtered_basis: np.ndarray | None = None  # (F, 2, 3)
    filter_resets: int = 0
    separator_stats: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)  # the method's material {role: path}
    rejected_sensors: np.ndarray | None = None  # (F,) sensors left out as interfered (reject)
    reject_config: RejectConfig | None = None

    @property
    def flags(self) -> np.ndarray:
        """(F,) bool: frames that cannot be trusted (dropped, flagged or gated)."""
        return self.reasons != 0

    @property
    def gated(self) -> np.ndarray:
        return (self.reasons & TRACK_FLAGS["gated"]) != 0

    @property
    def gated_count(self) -> int:
        return int(self.gated.sum())

    @property
    def processed(self) -> np.ndarray:
        """(F,) bool: frames that were solved (not dropped)."""
        return (self.reasons & TRACK_FLAGS["dropped"]) == 0

    def reason_counts(self) -> dict:
        return {name: int(((self.reasons & bit) != 0).sum()) for name, bit in TRACK_FLAGS.items()
                if ((self.reasons & bit) != 0).any()}

    @property
    def untrusted(self) -> bool:
        """More than :data:`calib.localize.UNTRUSTED_RUN` of the frames cannot be trusted: the
        track is not a result (``calib track`` exits 1)."""
        return bool(self.flags.sum() > UNTRUSTED_RUN * len(self.t))

    def summary(self, gt=None) -> dict:
        """The run in numbers (JSON-ready; ms and degrees only in the names that say so).
        ``rate_hz`` is the sustainable rate: frames per second of solving (1 / mean
        ``compute_s``); ``output_rate_hz`` the frames put out per second of the stream.
        ``gt`` (F, 6): errors of the raw and the filtered poses against it."""
        F = len(self.t)
        done = self.processed
        n = int(done.sum())
        # the stream's duration as it was fed: a replay at rate_hz spaces the frames by 1/rate_hz
        span = ((F - 1) / self.rate_hz if self.rate_hz else float(self.t[-1] - self.t[0])) if F > 1 else 0.0
        mean_compute = float(np.nanmean(self.compute_s)) if n else math.nan
        counts = self.reason_counts()
        out = {
            "schema": SUMMARY_SCHEMA,
            "method": self.method,
            "label": self.label,
            "realtime": bool(self.realtime),
            "replay_rate_hz": self.rate_hz,
            "n_frames": F,
            "processed": n,
            "dropped": {"count": int(self.dropped.size), "fraction": float(self.dropped.size / F) if F else 0.0,
                        "indices": self.dropped.tolist()},
            "gated": self.gated_count,
            "filter_resets": int(self.filter_resets),
            "flagged": {"count": int(self.flags.sum()), "reasons": counts,
                        "meaning": flag_meanings(counts, TRACK_FLAG_MEANING)},
            "input_rate_hz": (F - 1) / span if span > 0 else None,
            "rate_hz": 1.0 / mean_compute if mean_compute > 0 else None,
            "output_rate_hz": (n - 1) / span if span > 0 and n > 1 else None,
            "latency_ms": {**summarize(self.latency_s * 1e3), "p99": _p99(self.latency_s * 1e3)},
            "compute_ms": summarize(self.compute_s * 1e3),
            "iterations": summarize(np.where(self.iterations >= 0, self.iterations, np.nan)),
            "warm_started": int(self.warm.sum()),
            "wall_s": float(self.wall_s),
            "filter": None if self.filter_config is None else asdict(self.filter_config),
            "separator": None if self.separator_config is None else
            {**asdict(self.separator_config), **self.separator_stats},
            "files": dict(self.files),
            "reject": None if self.reject_config is None else {
                **asdict(self.reject_config),
                "frames_with_rejections": int((self.rejected_sensors > 0).sum()),
                "sensors_rejected_per_frame": summarize(self.rejected_sensors[self.processed].astype(float))},
        }
        if gt is not None:
            gt = np.asarray(gt, dtype=np.float64)
            if gt.shape != self.pose.shape:
                raise ValueError(f"gt must be {self.pose.shape}, got {gt.shape}")
            out["pos_err_mm"] = {"raw": summarize(position_error(self.pose, gt) * 1e3)}
            out["ori_err_deg"] = {"raw": summarize(orientation_error_deg(self.pose, gt))}
            if self.pose_filtered is not None:
                out["pos_err_mm"]["filtered"] = summarize(position_error(self.pose_filtered, gt) * 1e3)
                out["ori_err_deg"]["filtered"] = summarize(orientation_error_deg(self.pose_filtered, gt))
        return out


@dataclass(frozen=True)
class RejectConfig:
    """Settings of :func:`reject_interfered`: a sensor is left out when its residual exceeds
    ``k`` times the frame's median sensor residual and ``floor_sigma`` times its noise; at
    most ``max_fraction`` of the sensors, over ``passes`` rounds of solving again."""

    k: float = 3.0
    floor_sigma: float = 5.0
    max_fraction: float = 1.0 / 3.0
    passes: int = 3

    def __post_init__(self) -> None:
        if not (self.k > 1 and self.floor_sigma > 0 and 0 < self.max_fraction < 1 and self.passes >= 1):
            raise ValueError(f"RejectConfig: k > 1, floor_sigma > 0, 0 < max_fraction < 1, passes >= 1; got {self}")


def reject_interfered(method: Method, B, sigma, valid, options, pose, res, tflags, cfg: RejectConfig):
    """Anti-interference by the physics of the disturbance: a soft-magnetic instrument in the
    volume is a local, induced dipole, so it distorts the sensors near it far more than the
    rest, while the magnet's model explains the others. After a solve, the sensors whose
    residual against the model at the solution stands out (over ``k`` × the median sensor's
    and ``floor_sigma`` × their noise) are left out and the frame solved again, warm-started,
    up to ``passes`` times; at most ``max_fraction`` of the sensors go (beyond that the
    disturbance is not local and the frame stays as it was, for the quality verdict to judge).
    Returns ``(pose, res, table_flags, valid, n_rejected)``.

    Linear blind source separation (:mod:`pirnet.tracking.bss`) cannot separate this
    disturbance: it is driven by the magnet's own field and moves with it (docs/tracking.md)."""
    valid = np.asarray(valid, dtype=bool)
    N = B.shape[0]
    cap = int(cfg.max_fraction * N)
    noise = None if sigma is None else np.linalg.norm(np.broadcast_to(sigma, B.shape), axis=1)
    out = (pose, res, tflags, valid, 0)
    vk = valid.copy()
    for _ in range(cfg.passes):
        pred = method.model.field(out[1].pose[:1])[0]
        r = np.linalg.norm(np.where(vk, B - pred, 0.0), axis=1)
        used = vk.any(axis=1)
        if used.sum() < 6:
            break
        thr = cfg.k * np.median(r[used])
        if noise is not None:
            thr = max(thr, cfg.floor_sigma * float(np.median(noise[used])))
        bad = used & (r > thr)
        if not bad.any():
            break
        vk = vk & ~bad[:, None]
        if (~vk.any(axis=1) & valid.any(axis=1)).sum() > cap:
            return out  # not local: the last solve that left out few enough
        p2, res2, tf2 = method.solve(B, sigma, vk, options, x0=out[1].pose[0])
        out = (p2, res2, tf2, vk.copy(), int((~vk.any(axis=1) & valid.any(axis=1)).sum()))
    return out


def _p99(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.percentile(v, 99)) if v.size else None


def frame_jitter_m(pose) -> float:
    """RMS frame-to-frame position change (m) over consecutive frames that both have a
    pose: on a static hold, the tracker's jitter."""
    p = np.asarray(pose, dtype=np.float64)[:, :3]
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d * d))) if d.size else math.nan


def _per_frame_noise(noise_T, F: int, N: int):
    """σ of frame k as (N, 3), or None."""
    if noise_T is None:
        return lambda k: None
    s = np.asarray(noise_T, dtype=np.float64)
    if s.ndim == 0:
        full = np.full((N, 3), float(s))
        return lambda k: full
    if s.shape == (N, 3):
        return lambda k: s
    if s.shape == (F, N, 3):
        return lambda k: s[k]
    raise ValueError(f"noise_T must be a scalar, (N, 3) or (F, N, 3) = {(F, N, 3)}, got {s.shape}")


def check_request(*, method: str, replay, bench, plan, record, realtime: bool, rate_hz, outputs) -> bool:
    """``calib track``'s options against each other, before anything is read: a replay of
    ``replay`` or a live recording (``bench``, ``plan``, ``record``: all three), somewhere for
    the track to go (``outputs``: --out, --json, --plot). Whether the stream is recorded live."""
    if method not in TRACK_METHODS:
        raise UserError(f"--method must be one of {', '.join(TRACK_METHODS)}, got {method!r}")
    live = bench is not None or plan is not None or record is not None
    if live and replay is not None:
        raise UserError("give --replay FILE, or --bench, --plan and --record for a live recording, not both")
    if not live and replay is None:
        raise UserError("give --replay FILE (a recording with a /stream), or --bench, --plan and --record")
    if live and (bench is None or plan is None or record is None):
        raise UserError("a live recording needs --bench, --plan (a trajectory) and --record (where it goes)")
    if rate_hz is not None and not realtime:
        raise UserError("--rate-hz is the rate of a --realtime replay: add --realtime")
    if all(o is None for o in outputs):
        raise UserError("give --out, --json or --plot: where the track goes")
    return live


def track_stream(frames_B, t_s, method: Method, *, noise_T=None, valid=None, filter: FilterConfig | None = None,
                 separator: InterferenceSeparator | SeparatorConfig | None = None, realtime: bool = False,
                 rate_hz: float | None = None, progress=None, options: lm.LMOptions = lm.LMOptions(),
                 warm_start: bool = True, center_m=None, clock=None,
                 reject: RejectConfig | None = None, buffer_frames: int = BUFFER_FRAMES) -> TrackResult:
    """Track the frames ``frames_B`` (F, N, 3) T at times ``t_s`` (F,) s with ``method``
    (:func:`calib.localize.build_method`); module docstring.

    ``noise_T``: σ per reading (scalar, (N, 3) or (F, N, 3); None: the LM's nominal σ and
    a covariance scaled by the residual); ``valid``: (F, N) or (F, N, 3) mask (non-finite
    readings are left out anyway); ``filter``: the Kalman filter's settings (None: no
    filter); ``separator``: an :class:`InterferenceSeparator`, or its settings (then built on
    the method's model); ``realtime``: replay at the recorded times (or every 1/``rate_hz``
    s, realtime only), dropping what cannot be kept up with; ``progress(k, F, status)``:
    called after each solved frame (``status``: t_s, pose, pose_filtered, latency_s,
    reasons, processed, dropped, rate_hz so far; B, valid: the frame as solved — after the
    separator — and the validity rule's mask, for a live view); ``warm_start=False``: every frame cold
    (the reference); ``center_m``: the array's centre for the ``far`` verdict (default: of
    the method's model's array); ``clock``: what a realtime replay runs on (an object with
    ``now()`` and ``sleep(s)``; default the wall clock); ``reject``: leave out the sensors an
    interferer distorts (:func:`reject_interfered`) and solve again; ``buffer_frames``: in a
    realtime replay, how many arrived frames wait for the solver, oldest first (a bounded
    buffer: after a stall the solver catches up on every frame that waited; a frame is lost —
    flagged ``dropped`` — only when more than this many wait; 1: always the newest)."""
    B = np.asarray(frames_B, dtype=np.float64)
    if B.ndim != 3 or B.shape[2] != 3:
        raise ValueError(f"frames_B must be (F, N, 3), got {B.shape}")
    F, N = B.shape[:2]
    t = np.asarray(t_s, dtype=np.float64)
    if t.shape != (F,):
        raise ValueError(f"t_s must be ({F},), one time per frame, got {t.shape}")
    if F == 0:
        raise ValueError("no frames to track")
    if not np.isfinite(t).all() or (np.diff(t) < 0).any():
        raise ValueError("t_s must be finite and non-decreasing")
    if int(buffer_frames) < 1:
        raise ValueError(f"buffer_frames must be >= 1, got {buffer_frames!r}")
    if rate_hz is not None:
        if not realtime:
            raise ValueError("rate_hz is the replay rate of a realtime replay: give realtime=True")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    ok = np.isfinite(B)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape not in ((F, N), (F, N, 3)):
            raise ValueError(f"valid must be ({F}, {N}) or ({F}, {N}, 3), got {v.shape}")
        ok &= v[..., None] if v.ndim == 2 else v
    sigma = _per_frame_noise(noise_T, F, N)
    if center_m is None:
        if method.model is None:
            raise ValueError(f"--method {method.name}: give center_m (the array's centre); "
                             "there is no model to take it from")
        center_m = method.model.array.positions.mean(axis=0)
    center = np.asarray(center_m, dtype=np.float64)
    sep = separator
    if isinstance(sep, SeparatorConfig):
        if method.model is None:
            raise ValueError(f"--method {method.name}: no forward model for the separator to fit")
        s = None if noise_T is None else np.asarray(noise_T, dtype=np.float64)
        if s is not None and s.ndim == 3:
            s = np.nanmedian(s, axis=0)
        sep = InterferenceSeparator(sep, method.model, noise_T=s, options=options)
    pf = PoseFilter(filter) if filter is not None else None

    pose = np.full((F, 6), np.nan)
    filt = np.full((F, 6), np.nan) if pf else None
    fcov = np.full((F, 5, 5), np.nan) if pf else None
    fbasis = np.full((F, 2, 3), np.nan) if pf else None
    reasons = np.zeros(F, dtype=np.uint8)
    latency = np.full(F, np.nan)
    compute = np.full(F, np.nan)
    iters = np.full(F, -1, dtype=np.int64)
    warm = np.zeros(F, dtype=bool)
    nis = np.full(F, np.nan)
    rejected = np.zeros(F, dtype=np.int64)
    dropped: list[int] = []
    arrival = (t - t[0]) if rate_hz is None else np.arange(F) / float(rate_hz)
    clock = clock or _WallClock()
    x0 = None  # the LM's pose of the last trusted frame
    if realtime:  # as a live tracker runs: warmed up (compiled kernels, caches) before the clock starts,
        method.solve(B[0], sigma(0), ok[0], options)  # and no cyclic-GC pause mid-stream
    gc_was_on = gc.isenabled()
    if realtime:
        gc.collect()
        gc.disable()
    try:
        start = clock.now()
        k_next = 0
        n_done = 0
        while k_next < F:
            if realtime:
                now = clock.now() - start
                while arrival[k_next] - now > 1e-9:  # a tolerance: the clock's sums round
                    clock.sleep(arrival[k_next] - now)
                    now = clock.now() - start
                newest = int(np.searchsorted(arrival, now, side="right")) - 1
                k = max(k_next, newest - int(buffer_frames) + 1)  # the oldest the buffer still holds
                dropped.extend(range(k_next, k))
                reasons[k_next:k] |= TRACK_FLAGS["dropped"]
            else:
                k = k_next
            t0 = clock.now()
            Bk = B[k]
            vk = ok[k]
            sk = sigma(k)
            if sep is not None:
                Bk = sep.push(np.where(vk, Bk, np.nan), vk)
            warm[k] = warm_start and x0 is not None
            p, res, tflags = method.solve(Bk, sk, vk, options, x0=x0 if warm[k] else None)
            if reject is not None and res is not None and method.model is not None:
                p, res, tflags, vk, rejected[k] = reject_interfered(method, Bk, sk, vk, options, p, res, tflags, reject)
            fr = SimpleNamespace(B=Bk[None], valid=vk[None], noise_T=None if sk is None else sk[None])
            reasons[k] |= quality(fr, p, res, tflags, center)[0]
            pose[k] = p[0]
            if res is not None:
                iters[k] = res.iterations[0]
            trusted = (reasons[k] & NOT_FED) == 0
            x0 = (res.pose[0] if res is not None else p[0]).copy() if trusted else None
            if pf is not None:
                out = None
                if trusted:
                    cov = None if res is None else res.cov[0, :5, :5]
                    basis = None if res is None else res.basis[0]
                    out = pf.update(t[k], p[0], cov, basis)
                    if out.gated:
                        reasons[k] |= TRACK_FLAGS["gated"]
                elif pf.initialized:
                    try:
                        out = pf.predict(t[k])
                    except ValueError:  # a gap too long to predict over: no filtered pose here
                        out = None
                if out is not None:
                    filt[k], fcov[k], fbasis[k], nis[k] = out.pose6, out.cov, out.basis, out.nis
            t1 = clock.now()
            compute[k] = t1 - t0
            latency[k] = (t1 - start) - arrival[k] if realtime else t1 - t0
            n_done += 1
            k_next = k + 1
            if progress is not None:
                el = t1 - start
                progress(k, F, {"t_s": float(t[k]), "pose": pose[k], "pose_filtered": None if filt is None else filt[k],
                                "latency_s": float(latency[k]), "reasons": int(reasons[k]), "processed": n_done,
                                "dropped": len(dropped), "rate_hz": n_done / el if el > 0 else math.nan,
                                "B": Bk, "valid": ok[k]})
        wall = clock.now() - start
    finally:
        if gc_was_on:
            gc.enable()
    stats = {}
    if sep is not None:
        stats = {"learnings": sep.learnings, "applied_frames": sep.applied, "not_applied_frames": sep.rejected}
    return TrackResult(
        t=t.copy(), pose=pose, pose_filtered=filt, reasons=reasons, latency_s=latency, compute_s=compute,
        iterations=iters, warm=warm, nis=nis, dropped=np.asarray(dropped, dtype=np.int64), method=method.name,
        label=method.label, realtime=bool(realtime), rate_hz=rate_hz, wall_s=float(wall),
        filter_config=None if pf is None else pf.config, separator_config=None if sep is None else sep.config,
        filtered_cov=fcov, filtered_basis=fbasis, filter_resets=0 if pf is None else pf.resets,
        separator_stats=stats, files=dict(method.files), rejected_sensors=rejected,
        reject_config=reject)


def write_track(path, result: TrackResult, *, pose_gt=None, dataset=None, overwrite: bool = True) -> None:
    """The ``pirnet-track/1`` file of ``result`` (HDF5, one row per frame), written
    atomically; ``pose_gt`` (F, 6): the ground truth at the frames' times (then the errors
    are written too); ``dataset``: the recording it came from (its path and sha256 go in the
    attributes)."""
    r = result
    with atomic_path(path, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["schema"] = TRACK_SCHEMA
        f.attrs["method"] = r.method
        f.attrs["method_label"] = r.label
        f.attrs["realtime"] = bool(r.realtime)
        f.attrs["replay_rate_hz"] = math.nan if r.rate_hz is None else float(r.rate_hz)
        f.attrs["filter"] = "" if r.filter_config is None else json.dumps(asdict(r.filter_config))
        f.attrs["separator"] = "" if r.separator_config is None else json.dumps(asdict(r.separator_config))
        f.attrs["filter_resets"] = int(r.filter_resets)
        f.attrs["wall_s"] = float(r.wall_s)
        if dataset is not None:
            f.attrs["dataset"] = os.fspath(dataset)
            if os.path.isfile(dataset):
                f.attrs["dataset_sha256"] = sha256_file(dataset)
        for role, p in r.files.items():
            f.attrs[f"{role}_path"] = p
            if os.path.isfile(p):
                f.attrs[f"{role}_sha256"] = sha256_file(p)
        f["t"] = r.t
        f["t"].attrs["meaning"] = "time of each frame, s (the recording's clock)"
        f["pose"] = r.pose
        f["pose"].attrs["meaning"] = "the method's pose per frame (x, y, z, ux, uy, uz), array frame, m; NaN: dropped"
        if r.pose_filtered is not None:
            f["pose_filtered"] = r.pose_filtered
            f["pose_filtered"].attrs["meaning"] = "the Kalman filter's pose per frame; NaN: no state"
            f["pose_filtered_cov"] = r.filtered_cov
            f["pose_filtered_cov"].attrs["meaning"] = ("the filter's covariance: position (3, m), axis along "
                                                      "pose_filtered_basis e1, e2 (2, rad)")
            f["pose_filtered_basis"] = r.filtered_basis
            f["nis"] = r.nis
            f["nis"].attrs["meaning"] = "normalized innovation squared (5 dof); NaN: no innovation"
        f["flags"] = r.flags
        f["flag_reasons"] = r.reasons
        f["flag_reasons"].attrs["meaning"] = "bits: " + ", ".join(f"{b} {k}" for k, b in TRACK_FLAGS.items())
        f["latency_s"] = r.latency_s
        f["latency_s"].attrs["meaning"] = ("per frame, s: the solve (and separation, filter); realtime: from the "
                                           "frame's arrival to its output; NaN: dropped")
        f["compute_s"] = r.compute_s
        f["iterations"] = r.iterations
        f["warm_start"] = r.warm
        f["dropped"] = r.dropped
        f["dropped"].attrs["meaning"] = "indices of the frames not solved (realtime replay: newer ones were waiting)"
        if r.rejected_sensors is not None and r.reject_config is not None:
            f["rejected_sensors"] = r.rejected_sensors
            f["rejected_sensors"].attrs["meaning"] = "sensors left out of the frame as distorted by an interferer"
        if pose_gt is not None:
            gt = np.asarray(pose_gt, dtype=np.float64)
            if gt.shape != r.pose.shape:
                raise ValueError(f"pose_gt must be {r.pose.shape}, got {gt.shape}")
            f["pose_gt"] = gt
            f["pos_err_m"] = position_error(r.pose, gt)
            f["ori_err_deg"] = orientation_error_deg(r.pose, gt)
            if r.pose_filtered is not None:
                f["pos_err_filtered_m"] = position_error(r.pose_filtered, gt)
                f["ori_err_filtered_deg"] = orientation_error_deg(r.pose_filtered, gt)


@dataclass
class TrackRun:
    """One ``calib track``: the stream of ``dataset`` prepared, the method built and checked
    against it (:func:`open_track`), then tracked (:meth:`run`); after it, the result, its
    summary (:func:`calib.track.truth.track_summary`) and the tracker's poses on the array's
    clock (None: the recording has none)."""

    dataset: os.PathLike
    frames: object  # calib.data.frames.StreamFrames
    method: Method
    array: object = None  # pirnet.geometry.SensorArray: the recording's, as surveyed
    result: TrackResult | None = None
    summary: dict | None = None
    pose_gt: np.ndarray | None = None

    @property
    def notes(self) -> list[str]:
        return list(self.frames.notes)

    def run(self, *, kalman: bool = False, bss: bool = False, reject_interfered: bool = False,
            realtime: bool = False, rate_hz: float | None = None, threads: int = 1, progress=None) -> TrackRun:
        """Track the stream (:func:`track_stream` with the filter, separation and rejection
        asked for, on ``threads`` torch threads) and score it."""
        import torch

        from calib.track.truth import track_summary

        torch.set_num_threads(threads)
        sf = self.frames
        self.result = track_stream(sf.B, sf.t, self.method, noise_T=sf.noise_T, valid=sf.valid,
                                   filter=FilterConfig() if kalman else None,
                                   separator=SeparatorConfig() if bss else None, realtime=realtime,
                                   rate_hz=rate_hz, progress=progress,
                                   reject=RejectConfig() if reject_interfered else None)
        self.summary, self.pose_gt = track_summary(sf, self.result, self.dataset)
        return self

    def figure_poses(self) -> dict:
        """The tracks ``--plot`` draws: the method's, and the filtered one when there is one."""
        res, label = self.result, self.method.label
        return {label: res.pose, **({f"{label}, filtered": res.pose_filtered} if res.pose_filtered is not None else {})}

    def untrusted_message(self) -> str:
        """Why the run exits 1 (:attr:`TrackResult.untrusted`), in one line."""
        s = self.summary
        reasons = ", ".join(f"{k}: {n}" for k, n in s["flagged"]["reasons"].items())
        return f"{s['flagged']['count']} of {s['n_frames']} frames cannot be trusted ({reasons})"


def open_track(dataset, method: str, *, physics=None, model=None, lut=None,
               max_survey_move_m: float | None = None) -> TrackRun:
    """The stream of ``dataset`` prepared (:func:`calib.data.frames.prepare_stream`) and the
    method ``method`` built from the files given and checked against it — everything
    ``calib track`` reads before its outputs are checked and the work starts."""
    from calib.data.dataset import read_dataset
    from calib.data.frames import prepare_stream
    from calib.localize import build_method

    ds = read_dataset(os.fspath(dataset))
    frames = prepare_stream(ds)
    meth = build_method(method, ds, physics=physics, model=model, lut=lut, max_survey_move_m=max_survey_move_m)
    return TrackRun(dataset, frames, meth, ds.array)
