"""Simulated streams: the plant following a trajectory while the array and the tracker record.

The dynamic counterpart of :mod:`calib.sim.simulate`: the same plant (built as the simulated
bench builds it, :func:`calib.bench.connect.make_plant`) with the magnet's body moved along a
trajectory (:mod:`calib.config.trajectory`); the array streams at the trajectory's sensor
rate and the tracker at its tracker rate, each on its own clock.

The recording (``pirnet-calib/1``, ``source = "sim"``) holds:

* ``/stream/B``, ``/stream/t`` — every frame: the plant's readings with the sensor noise and
  the ADC as :meth:`~calib.sim.plant.Plant.sample_counts` gives them, converted to tesla as
  the host does; times on the array's clock, which is also the plant's clock (the one a
  bench file's time-dependent effects, e.g. ``moving_ferromagnetic``'s interval, are given
  in). The motion starts at :data:`LEAD_IN_S` (root attribute ``stream_start_s``);
* ``/stream/pose``, ``/stream/pose_t`` — the tracker's poses of the body (array frame), each
  with the simulated tracker's noise (``[sim] tracker_noise_m`` / ``tracker_noise_rad`` per
  sample, as :class:`~calib.bench.devices.tracker.sim.SimTracker` applies it), stamped on
  the tracker's clock: ``t_tracker = t_array + lag_s`` (the bench's ``[tracker] lag_s``);
* ``/background`` — a capture with the magnet off the tool before the motion and one after,
  as ``calib collect`` takes them (parked, :data:`BACKGROUND_SAMPLES` readings);
* ``/configs`` — empty (``n_complete = 0``): a stream-only recording has no static
  configurations.

Readings are computed batched (:meth:`Plant.readings_at`): frames within :data:`CHUNK_S` share
one plant time for the slow time-dependent effects (temperature, drifts: far below one ADC
step over that span), except while a moving ferromagnetic instrument is in the volume, where
each frame has its own time (its position changes the field frame by frame).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from calib.config.bench import BenchConfig, registration_values
from calib.config.trajectory import BACKGROUND_SAMPLES, LEAD_IN_S, StreamError, Trajectory, check_sim_rates
from calib.data.files import check_output
from calib.data.writer import DatasetWriter
from calib.sim.plant import Plant
from calib.sim.simulate import _tracked, ideal_effects

LEAD_OUT_S = 1.0  # after the motion, before the "after" background
CHUNK_S = 0.25  # frames computed at one plant time (outside a moving instrument's interval)


def digitize(plant: Plant, b: np.ndarray, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """Sensor outputs ``b`` (..., N, 3) tesla (before noise) as :meth:`Plant.sample_counts`
    turns them into counts — the sensor noise when on (drawn from ``rng``), the ADC (rounding,
    clipping at full scale, the OVL flag) — and back to tesla as the host converts them.
    Returns (B (..., N, 3) float64 T, overflow (..., N) bool)."""
    e = plant.effects
    if e.on("sensor_noise") and rng is not None:
        b = b + rng.normal(scale=e["sensor_noise"]["sigma_T"], size=b.shape)
    counts = b / plant.lsb_T
    if e.on("adc"):
        fs = plant.full_scale_T / plant.lsb_T
        over = np.any(np.abs(counts) > fs, axis=-1)
        counts = np.clip(np.rint(counts), -fs, fs)
    else:
        over = np.zeros(counts.shape[:-1], dtype=bool)
        counts = np.clip(np.rint(counts), -32768, 32767)
    return counts.astype(np.int16).astype(np.float64) * plant.lsb_T, over


def _chunks(t: np.ndarray, interval: tuple[float, float] | None) -> list[np.ndarray]:
    """Frame indices in groups that share one plant time: spans of CHUNK_S, single frames
    inside the moving instrument's interval."""
    inside = np.zeros(t.shape, bool) if interval is None else (t >= interval[0]) & (t <= interval[1])
    out: list[np.ndarray] = []
    i, n = 0, t.size
    while i < n:
        if inside[i]:
            out.append(np.array([i]))
            i += 1
            continue
        j = i
        while j < n and not inside[j] and t[j] - t[i] < CHUNK_S:
            j += 1
        out.append(np.arange(i, j))
        i = j
    return out


def stream_readings(plant: Plant, poses: np.ndarray, t: np.ndarray, rng: np.random.Generator | None,
                    progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frames (F, N, 3) tesla and overflow flags (F, N) of the magnet at nominal ``poses``
    (F, 6) at array times ``t`` (F,), batched (see the module's note on time)."""
    ideal = np.empty((t.size, plant.n_sensors, 3))
    groups = _chunks(t, plant.effects.moving_interval())
    done = 0
    for g in groups:
        ideal[g] = plant.readings_at(poses[g], float(np.median(t[g])))
        done += g.size
        if progress:
            progress(done, t.size)
    return digitize(plant, ideal, rng)


def _background(plant: Plant, park: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A capture with the magnet off the tool, parked: readings (S, N, 3) T at times ``t``."""
    plant.set_magnet_pose_array(park)
    plant.set_magnet_present(False)
    try:
        return np.stack([plant.sample_tesla(float(x))[0] for x in t])
    finally:
        plant.set_magnet_present(True)


def tracker_poses(cfg: BenchConfig, truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The tracker's view (G, 6) of the nominal poses ``truth`` (G, 6): per-sample noise of
    the simulated tracker (position σ per axis, axis turned by σ in each tangent direction)."""
    return np.stack([_tracked(rng, p, cfg.sim.tracker_noise_m, cfg.sim.tracker_noise_rad, 1)
                     for p in truth])


def simulate_stream(out: str | os.PathLike, cfg: BenchConfig, traj: Trajectory, *,
                    seed: int | None = None, ideal: bool = False, overwrite: bool = False,
                    progress: Callable[[int, int], None] | None = None) -> str:
    """Record ``traj`` on the simulated bench ``cfg`` into ``out`` (see the module); returns
    ``out``. ``ideal`` keeps only the sensor noise and the ADC (the tracker keeps its noise,
    as in ``calib simulate --ideal``); ``seed`` (default the bench's) draws the hidden truth
    and every noise. ``progress(frames_done, frames)``. The file is written once everything
    is computed; an existing ``out`` is refused unless ``overwrite``
    (:class:`~calib.data.files.OutputError`); :class:`StreamError` for a stream the bench
    cannot record."""
    if cfg.sim is None:
        raise StreamError(f"{cfg.path}: a simulated stream needs a simulated bench (kind = \"sim\")")
    check_output(out, overwrite=overwrite)
    check_sim_rates(cfg, traj)
    from calib.bench.connect import make_plant

    seed = cfg.sim.seed if seed is None else int(seed)
    effects = ideal_effects(cfg.sim.effects) if ideal else cfg.sim.effects
    plant = make_plant(replace(cfg, sim=replace(cfg.sim, effects=effects, seed=seed)))
    rate, lag = traj.sensor_rate_hz, cfg.tracker_lag_s

    tau = traj.sample_times(rate)
    t = LEAD_IN_S + tau
    B, over = stream_readings(plant, traj.poses(tau), t, np.random.default_rng([seed, 21]), progress)
    tau_trk = traj.sample_times(traj.tracker_rate_hz)
    pose = tracker_poses(cfg, traj.poses(tau_trk), np.random.default_rng([seed, 22]))
    pose_t = LEAD_IN_S + tau_trk + lag

    dt = 1.0 / rate
    t_before = dt * np.arange(BACKGROUND_SAMPLES)
    t_after = LEAD_IN_S + traj.duration_s + LEAD_OUT_S + t_before
    if t_before[-1] >= LEAD_IN_S:
        raise StreamError(f"{traj.source}: trajectory.sensor_rate_hz: {rate:g} Hz leaves no time for "
                          f"the {BACKGROUND_SAMPLES}-reading background capture before the motion")
    bg_before = _background(plant, cfg.park_pose, t_before)
    bg_after = _background(plant, cfg.park_pose, t_after)

    interval = effects.moving_interval()
    attrs = {
        "bench": f"{cfg.name} (calib simulate, stream{', ideal' if ideal else ''})",
        "magnet_id": cfg.magnet_id, "array_id": cfg.array_id, "sim_seed": seed,
        "sim_effects": ",".join(sorted(effects.enabled)),
        "registration": json.dumps(registration_values(cfg)),
        "trajectory": traj.name, "trajectory_kind": traj.kind, "trajectory_file": traj.source,
        "trajectory_sha256": traj.sha256, "sensor_rate_hz": float(rate),
        "tracker_rate_hz": float(traj.tracker_rate_hz), "stream_start_s": LEAD_IN_S,
        "stream_duration_s": float(traj.duration_s),
        "tracker_sigma_m": float(cfg.sim.tracker_noise_m),
        "sim_tracker_lag_s": float(lag),  # the simulation's truth, for checking an estimate
        "stream_overflow_frames": int(np.any(over, axis=1).sum()),
        "interference_interval_s": None if interval is None else np.asarray(interval, float),
    }
    with DatasetWriter(out, array=cfg.array, magnet=cfg.magnet, n_samples=1, source="sim",
                       attrs=attrs, overwrite=overwrite, whole=True) as w:
        w.write_background(bg_before, t_before)
        w.write_stream(B, t, pose, pose_t)
        w.write_background(bg_after, t_after)
    return os.fspath(out)


def stream_truth(traj: Trajectory, t_array: np.ndarray, start_s: float = LEAD_IN_S) -> np.ndarray:
    """The nominal poses (F, 6) at array times ``t_array`` of a stream that started its
    motion at ``start_s`` (root attribute ``stream_start_s``): the noise-free truth a
    simulated stream's frames can be scored against."""
    return traj.poses(np.asarray(t_array, float) - start_s)


__all__ = ["simulate_stream", "stream_readings", "stream_truth", "digitize", "tracker_poses", "LEAD_OUT_S"]
