"""`calib simulate`: a collection run read straight from the simulated plant.

A view of the same plant the simulated bench serves over its serial link, without the link,
the robot or the tracker loop: for each configuration of a plan the magnet is put at the
target (plus the robot's repeatability; displaced by the robot's hidden registration error,
:mod:`calib.sim.world`), a burst is sampled at the array's rate, and the recorded pose is
what the tracker reports of the body through the file's registration, with the tracker's
noise (averaged over the tracker windows, as `calib collect` does). Background captures are
taken with the magnet off the tool. ``--ideal`` keeps only sensor noise and the ADC, and no
registration error, so the point-dipole model is exact: the data for solver checks.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from calib.config.bench import BenchConfig, registration_values
from calib.config.plan import Plan
from calib.config.sim import EffectConfig
from calib.data.frames import TRACKER_FREE_POSE
from calib.data.writer import DatasetWriter
from calib.sim.effects import FLOOR
from calib.sim.plant import Plant, body_rotation
from calib.sim.world import sim_world
from pirnet.pose import matrix_to_quat, quat_to_matrix

CADENCE_S = 3.0  # move + settle + burst per configuration on the real bench


@dataclass
class PlantRun:
    B: np.ndarray  # (C, S, N, 3) T, sensor axes
    t: np.ndarray  # (C, S) s
    overflow: np.ndarray  # (C, S, N)
    temperature: np.ndarray  # (C, S) °C
    pose_nominal: np.ndarray  # (C, 6) body's nominal magnet pose (perfect tracker)
    body_quat: np.ndarray  # (C, 4) body orientation in the array frame, w first
    background_B: np.ndarray  # (K, S', N, 3)
    background_t: np.ndarray  # (K, S')
    plant: Plant


def ideal_effects(effects: EffectConfig) -> EffectConfig:
    """Only the effects of the noise floor (sensor noise, the ADC)."""
    return replace(effects, enabled=set(effects.enabled) & FLOOR, params=effects.params)


def _run_seed(seed: int, stream: int, run: int) -> list[int]:
    """The seed of one random stream of run ``run`` (0: as before runs were numbered)."""
    return [seed, stream] if run == 0 else [seed, stream, int(run)]


def plant_run(cfg: BenchConfig, plan: Plan, effects: EffectConfig | None = None,
              seed: int | None = None,
              progress: Callable[[int, int], None] | None = None, run: int = 0) -> PlantRun:
    """Sample a whole plan from a fresh plant (hidden truth from ``seed``; ``run``: which run of
    the bench — the same truth, its own sensor noise, robot repeatability and tracker noise)."""
    seed = cfg.sim.seed if seed is None else seed
    from calib.bench.connect import make_plant  # the one plant of a simulated bench, in its world

    cfg_seed = replace(cfg, sim=replace(cfg.sim, seed=seed))
    world = sim_world(cfg_seed)
    plant = make_plant(cfg_seed, effects, world, run=run)
    # the robot places the body through its file registration: really, displaced by this
    robot_error = world.robot_error(cfg)
    rng = np.random.default_rng(_run_seed(seed, 7, run))
    dt = 1.0 / cfg.rate_hz
    N, S, C = cfg.array.n, plan.samples_per_config, plan.n_configs

    def burst(t0: float, n: int):
        B = np.empty((n, N, 3))
        over = np.empty((n, N), dtype=bool)
        temp = np.empty(n)
        t = t0 + dt * np.arange(n)
        for k in range(n):
            counts, over[k], temp[k] = plant.sample_counts(t[k])
            B[k] = counts * plant.lsb_T
        return B, t, over, temp

    bgB, bgT = [], []

    def background(t0: float) -> None:
        plant.set_magnet_pose_array(cfg.park_pose)
        plant.set_magnet_present(False)
        B, t, _, _ = burst(t0, plan.background_samples)
        plant.set_magnet_present(True)
        bgB.append(B)
        bgT.append(t)

    if "before" in plan.background:
        background(0.0)
    out = PlantRun(np.empty((C, S, N, 3)), np.empty((C, S)), np.empty((C, S, N), bool),
                   np.empty((C, S)), np.empty((C, 6)), np.empty((C, 4)), np.zeros((0, 1, N, 3)),
                   np.zeros((0, 1)), plant)
    for i, target in enumerate(plan.poses):
        pose = np.array(target, float)
        pose[:3] += rng.normal(scale=cfg.sim.robot_repeatability_m, size=3)
        plant.set_body_pose_array(robot_error.R @ body_rotation(pose[3:6]), robot_error.apply(pose[:3]))
        # what a perfect tracker reports through the file's registration
        p_trk, q_trk = plant.body_pose_tracker()
        out.pose_nominal[i] = cfg.registration.magnet_pose_from(p_trk, q_trk)
        out.body_quat[i] = matrix_to_quat(cfg.registration.tracker_to_array.R @ quat_to_matrix(q_trk))
        out.B[i], out.t[i], out.overflow[i], out.temperature[i] = burst(
            CADENCE_S * (i + 1) + plan.settle_s, S)
        if progress:
            progress(i + 1, C)
    if "after" in plan.background:
        background(CADENCE_S * (C + 1))
    if bgB:
        out.background_B, out.background_t = np.stack(bgB), np.stack(bgT)
    return out


def _tracked(rng, pose: np.ndarray, sigma_m: float, sigma_rad: float, n: int) -> np.ndarray:
    """The nominal pose seen through n tracker samples of the given noise, averaged."""
    from pirnet.pose import tangent_basis

    p = pose[:3] + rng.normal(scale=sigma_m / np.sqrt(n), size=3)
    e1, e2 = tangent_basis(pose[3:])
    d = rng.normal(scale=sigma_rad / np.sqrt(n), size=2)
    u = pose[3:] + d[0] * e1 + d[1] * e2
    return np.r_[p, u / np.linalg.norm(u)]


def _tracked_body(quat_wxyz: np.ndarray, axis_nominal: np.ndarray, axis_tracked: np.ndarray) -> np.ndarray:
    """The body's orientation as the same tracker sees it: turned by the rotation that takes
    the nominal axis to the tracked one (the orientation error is one, in the pose and in
    the body quaternion alike; a noise-free quaternion would let a model that takes its axis
    from the body — magnetization_tilt — undo the tracker's error)."""
    from pirnet.pose import matrix_to_quat, quat_to_matrix, rotvec_to_matrix

    c = np.cross(axis_nominal, axis_tracked)
    s, co = np.linalg.norm(c), float(np.dot(axis_nominal, axis_tracked))
    if s < 1e-15:
        return np.asarray(quat_wxyz, float)
    turn = rotvec_to_matrix(c / s * np.arctan2(s, co))
    return np.asarray(matrix_to_quat(turn @ quat_to_matrix(np.asarray(quat_wxyz, float))), float)


def simulate_dataset(out: str, cfg: BenchConfig, plan: Plan, *, ideal: bool = False,
                     seed: int | None = None, overwrite: bool = False,
                     progress: Callable[[int, int], None] | None = None, run: int = 0) -> str:
    if cfg.sim is None:
        raise ValueError("simulation needs a simulated bench config")
    effects = ideal_effects(cfg.sim.effects) if ideal else cfg.sim.effects
    if ideal:  # the file's registrations are the truth
        cfg = replace(cfg, sim=replace(cfg.sim, registration_error={}))
    seed = cfg.sim.seed if seed is None else seed
    run_no = int(run)
    run = plant_run(cfg, plan, effects, seed, progress, run=run_no)
    rng = np.random.default_rng(_run_seed(seed, 8, run_no))
    n_trk = 2 * cfg.collect.tracker_window
    # a tracker that does not record its scatter ([sim] record_pose_std = false): no
    # /configs/pose_std, the error is in the poses all the same
    record = cfg.sim.record_pose_std
    attrs = {"bench": f"{cfg.name} (calib simulate{', ideal' if ideal else ''})",
             "magnet_id": cfg.magnet_id, "array_id": cfg.array_id, "plan": plan.name,
             "sim_seed": seed, "sim_run": run_no, "sim_effects": ",".join(sorted(effects.enabled)),
             "registration": json.dumps(registration_values(cfg))}
    if record:
        attrs["pose_std_n_samples"] = n_trk
    with DatasetWriter(out, array=cfg.array, magnet=cfg.magnet, n_samples=plan.samples_per_config,
                       source="sim", attrs=attrs,
                       optional={"pose_std", "temperature"} if record else {"temperature"},
                       overwrite=overwrite, whole=True) as w:  # published whole: never a cut run
        w.add_config_dataset("overflow", (plan.samples_per_config, cfg.array.n), np.bool_)
        w.add_config_dataset("target_pose", (6,), np.float64)
        w.add_config_dataset("body_quat_wxyz", (4,), np.float64)
        w.add_config_dataset(TRACKER_FREE_POSE, (6,), np.float64)
        for k in range(run.background_B.shape[0]):
            w.write_background(run.background_B[k], run.background_t[k])
        std = np.r_[np.full(3, cfg.sim.tracker_noise_m), np.zeros(3)]
        for i in range(plan.n_configs):
            pose = _tracked(rng, run.pose_nominal[i], cfg.sim.tracker_noise_m,
                            cfg.sim.tracker_noise_rad, n_trk)
            w.append(pose, run.B[i], run.t[i], pose_std=std if record else None, temperature=run.temperature[i],
                     overflow=run.overflow[i], target_pose=plan.poses[i],
                     body_quat_wxyz=_tracked_body(run.body_quat[i], run.pose_nominal[i, 3:], pose[3:]),
                     **{TRACKER_FREE_POSE: run.pose_nominal[i]})
    return out
