"""Solver benchmark: our LM against scipy's MINPACK LM on the same frames, in the same run.

Frames are noise-only point-dipole readings over the paper's workspace (x, y ∈ [−80, 80] mm,
z ∈ [60, 140] mm, axes uniform on the whole sphere). The reference is
``scipy.optimize.least_squares(method="lm")`` with the same analytic Jacobian (chained to
the polar/azimuth parameterisation a 5-parameter unconstrained solver needs) and started
from the same closed-form seed, whose cost is *not* charged to scipy. Timings are ratios
within one run, since the machines are shared.

The result (``pirnet-solver-benchmark/1``, docs/outputs.md) names the bench file whose
array it used and that file's sha256.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np
from scipy.optimize import least_squares

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.data.files import sha256_file
from calib.machine import usable_cores
from pirnet import lm
from pirnet.dipole import dipole_field, dipole_field_and_jacobian
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec
from pirnet.pose import axis_to_angles
from pirnet.seed import SeedGrid

SCHEMA = "pirnet-solver-benchmark/1"


def workspace_frames(model: DipoleModel, n: int, sigma_T: float, seed: int):
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(-0.08, 0.08, n), rng.uniform(-0.08, 0.08, n),
                           rng.uniform(0.06, 0.14, n)])
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    gt = np.concatenate([pos, u], axis=1)
    B = model.field(gt) + rng.normal(scale=sigma_T, size=(n, model.array.n, 3))
    return gt, B


def scipy_solve(model: DipoleModel, b: np.ndarray, sigma_T: float, start: np.ndarray):
    """Reference: MINPACK LM over (x, y, z, θ, φ) with the analytic dipole Jacobian."""
    pos_arr, rot, m = model.array.positions, model.array.rotations, model.moment
    th0, ph0 = axis_to_angles(start[3:6])
    p0 = np.r_[start[:3], th0, ph0]
    target = b.ravel() / sigma_T

    def pose_of(p):  # plain math here: pose.angles_to_axis's dispatch would be charged to scipy
        st = np.sin(p[3])
        return np.array([p[0], p[1], p[2], st * np.cos(p[4]), st * np.sin(p[4]), np.cos(p[3])])

    def fun(p):
        return dipole_field(pose_of(p), pos_arr, m, rot).ravel() / sigma_T - target

    def jac(p):
        _, J = dipole_field_and_jacobian(pose_of(p), pos_arr, m, rot)
        J = J.reshape(-1, 6) / sigma_T
        th, ph = p[3], p[4]
        du = np.array([[np.cos(th) * np.cos(ph), -np.sin(th) * np.sin(ph)],
                       [np.cos(th) * np.sin(ph), np.sin(th) * np.cos(ph)],
                       [-np.sin(th), 0.0]])
        return np.column_stack([J[:, :3], J[:, 3:] @ du])

    r = least_squares(fun, p0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return pose_of(r.x), r


def benchmark_solver(n_single: int = 300, n_batch: int = 20000, sigma_T: float = 2e-7,
                     seed: int = 0, bench: str | os.PathLike = DEFAULT_BENCH) -> dict:
    """Our LM against scipy's on the array of ``bench`` (the paper's ring magnet), one dict."""
    cfg = load_bench(bench)
    inputs = {"bench": cfg.name, "bench_file": os.fspath(bench), "bench_sha256": sha256_file(bench)}
    model = DipoleModel(cfg.array, MagnetSpec.paper_ring().nominal_moment_Am2)
    gt, B = workspace_frames(model, max(n_single, n_batch), sigma_T, seed)
    lm.solve(model, B[:32], noise_T=sigma_T)  # compile / warm up
    lm.solve(model, B[0], noise_T=sigma_T)

    # single frame: ours (seed + LM, cold) vs scipy (LM from our seed, seed not charged)
    ours_t, sci_t, sci_err = [], [], []
    seeds = SeedGrid.default(model.array, model.moment).states(
        B[:n_single].reshape(n_single, -1), np.full((n_single, 3 * model.array.n), 1 / sigma_T),
        1, False, False)
    for i in range(n_single):
        t0 = time.perf_counter()
        lm.solve(model, B[i], noise_T=sigma_T)
        t1 = time.perf_counter()
        est, _ = scipy_solve(model, B[i], sigma_T, seeds[i, 0])
        t2 = time.perf_counter()
        ours_t.append(t1 - t0)
        sci_t.append(t2 - t1)
        sci_err.append(np.linalg.norm(est[:3] - gt[i, :3]))
    ours_ms = float(np.median(ours_t) * 1e3)
    sci_ms = float(np.median(sci_t) * 1e3)

    # batched throughput: best of three runs over the same frames
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        res = lm.solve(model, B[:n_batch], noise_T=sigma_T)
        best = min(best, time.perf_counter() - t0)
    err = np.linalg.norm(res.pose[:, :3] - gt[:n_batch, :3], axis=1)
    d = res.pose[:, :3] - gt[:n_batch, :3]
    with np.errstate(invalid="ignore"):
        m2 = np.einsum("pi,pij,pj->p", d, np.linalg.inv(res.pos_cov), d)
    success = res.converged & (m2 < 25.0)  # within 5σ of the truth: the right basin
    sci_err = np.asarray(sci_err)
    return {
        "schema": SCHEMA,
        "benchmark": "solver",
        **inputs,
        "seed": seed,
        "frames_single": n_single,
        "frames_batch": n_batch,
        "sensor_noise_T": sigma_T,
        "ours_ms_per_frame": ours_ms,
        "ours_ms_p95": float(np.percentile(ours_t, 95) * 1e3),
        "scipy_ms_per_frame": sci_ms,
        "speedup": sci_ms / ours_ms,
        "batched_solves_per_s": n_batch / best,
        "pos_err_over_crlb": float(np.median(err) / np.median(res.pos_std_m)),
        "scipy_pos_err_over_crlb": float(np.median(sci_err) / np.median(res.pos_std_m[:n_single])),
        "median_pos_err_mm": float(np.median(err) * 1e3),
        "median_crlb_mm": float(np.median(res.pos_std_m) * 1e3),
        "cold_start_success": float(success.mean()),
        "converged_fraction": float(res.converged.mean()),
        "median_iterations": float(np.median(res.iterations)),
        "machine": f"{platform.processor() or platform.machine()}, {usable_cores()} cores",
    }
