"""Per-frame cost of LM on each forward model, measured in one run (ratios against the dipole LM).

On one dataset's burst means (prepared by :func:`calib.data.frames.prepare_frames`, as
``calib localize`` does): the dipole LM, LM on the diagnosed physics (the compiled effective
dipole, :meth:`pirnet.augmented.Physics.compiled_core`) and PIRNet-in-the-Loop (passes over
the linearised ΔB, :func:`pirnet.lm._compiled`) — each timed single frame cold (seeds + LM),
single frame warm-started at the previous frame of a trajectory (consecutive frames 0.5 mm
and 0.5° apart, readings from that model), and batched over every frame. The iteration
statistics of the multi-start acceptance rule before (absolute χ² only) and after (relative)
come from the same frames. Timings are medians; the machine is shared, so read the ratios.
"""

from __future__ import annotations

import platform
import time

import numpy as np
import torch

from calib.data.dataset import read_dataset
from calib.data.frames import prepare_frames
from pirnet import lm
from pirnet.forward import DipoleModel
from pirnet.metrics import orientation_error_deg, position_error
from pirnet.network import NetConfig, build
from pirnet.pirnet_model import PIRNetModel
from pirnet.scaling import Scaling

SCHEMA = "pirnet-models-benchmark/1"

#: the acceptance rule before issue 11: a start is accepted only below the χ² threshold
ABSOLUTE_ONLY = lm.LMOptions(residual_accept=0.0, agree_rtol=0.0)
#: passes that linearise the remainder every time (no value or chord passes)
RELINEARISE = lm.LMOptions(chord_radius=0.0)


def test_network(array, moment: float, delta_rel: float = 0.03, seed: int = 0, base=None,
                 dtype=torch.float32, inference: str = "fused") -> PIRNetModel:
    """A freshly built PIRNet whose head is randomised and scaled so that ΔB is ``delta_rel``
    of the field (RMS) on the workspace: a stand-in for a fine-tuned checkpoint."""
    torch.manual_seed(seed)
    net = build(NetConfig(zero_head=False))
    m = PIRNetModel(array, moment, net, Scaling(), base=base, dtype=dtype)
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-0.06, 0.06, 64), rng.uniform(-0.06, 0.06, 64), rng.uniform(0.07, 0.12, 64),
                         rng.normal(size=(64, 3))])
    p[:, 3:] /= np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    f = delta_rel / np.sqrt((m.delta(p) ** 2).mean() / (m.base.field(p) ** 2).mean())
    with torch.no_grad():
        net.head.weight.mul_(f)
        net.head.bias.mul_(f)
    return PIRNetModel(array, moment, net, Scaling(), base=base, dtype=dtype, inference=inference)


def _trajectory(start: np.ndarray, n: int, step_m: float = 0.5e-3, step_rad: float = np.radians(0.5)):
    out = np.empty((n, 6))
    out[:, :3] = start[:3] + np.arange(n)[:, None] * step_m * np.array([0.6, 0.8, 0.0])
    ang = np.arange(n) * step_rad
    u0 = start[3:] / np.linalg.norm(start[3:])
    e = np.cross(u0, [0.0, 0.0, 1.0] if abs(u0[2]) < 0.9 else [1.0, 0.0, 0.0])
    e /= np.linalg.norm(e)
    out[:, 3:] = np.cos(ang)[:, None] * u0 + np.sin(ang)[:, None] * e
    return out


def _time_model(model, fr, n_single: int, sigma: float, rng, repeats: int = 3,
                options: lm.LMOptions = lm.LMOptions(), threads: int = 1) -> dict:
    P = fr.B.shape[0]
    nz = None if fr.noise_T is None else fr.noise_T
    solve = lambda *a, **k: lm.solve(model, *a, options=options, **k)  # noqa: E731
    solve(fr.B[:20], noise_T=None if nz is None else nz[:20], valid=fr.valid[:20])  # warm-up
    solve(fr.B[0], noise_T=None if nz is None else nz[0], valid=fr.valid[0])
    best, res = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = solve(fr.B, noise_T=nz, valid=fr.valid)
        best = min(best, time.perf_counter() - t0)
    idx = np.linspace(0, P - 1, min(P, n_single)).astype(int)
    torch.set_num_threads(threads)  # a numba-parallel (batched) solve resets it: shared OpenMP runtime
    cold = []
    for i in idx:
        t0 = time.perf_counter()
        solve(fr.B[i], noise_T=None if nz is None else nz[i], valid=fr.valid[i])
        cold.append(time.perf_counter() - t0)
    # consecutive frames of a trajectory, each warm-started at the previous solution
    traj = _trajectory(res.pose[0], n_single + 1)
    Bt = model.field(traj) + rng.normal(size=(n_single + 1, model.array.n, 3)) * sigma
    prev = solve(Bt[0], noise_T=sigma).pose[0]
    warm, werr, wit = [], [], []
    for i in range(1, n_single + 1):
        t0 = time.perf_counter()
        r = solve(Bt[i], noise_T=sigma, x0=prev)
        warm.append(time.perf_counter() - t0)
        prev = r.pose[0]
        werr.append(float(position_error(r.pose, traj[i:i + 1])[0]))
        wit.append(int(r.iterations[0]))
    return {"batched_ms_per_frame": best / P * 1e3, "single_cold_ms": float(np.median(cold) * 1e3),
            "single_cold_ms_p95": float(np.percentile(cold, 95) * 1e3),
            "single_warm_ms": float(np.median(warm) * 1e3),
            "median_iterations": float(np.median(res.iterations)),
            "warm_median_iterations": float(np.median(wit)),
            "converged_fraction": float(res.converged.mean()),
            "warm_max_pos_err_mm": float(np.max(werr) * 1e3),
            "pos_err_mm_mean": float(position_error(res.pose, fr.gt).mean() * 1e3),
            "ori_err_deg_mean": float(orientation_error_deg(res.pose, fr.gt).mean())}


def benchmark_models(dataset: str, physics: str | None = None, *, n_single: int = 60, torch_threads: int = 1,
                     delta_rel: float = 0.03, seed: int = 0) -> dict:
    """Dipole LM, physics LM (``physics``: a physics.json, e.g. from ``calib diagnose``) and
    PIRNet-in-the-Loop (a test network with ΔB = ``delta_rel`` of the field, float32, on the
    dipole and — with ``physics`` — on the physics) per frame, in one run; JSON-able.
    ``loop_relinearise``: the loop with a linearisation at every pass (the reference for
    the value and chord passes, :class:`pirnet.lm.LMOptions`)."""
    torch.set_num_threads(torch_threads)
    ds = read_dataset(dataset)
    fr = prepare_frames(ds)
    rng = np.random.default_rng(seed)
    sigma = float(np.median(fr.noise_T)) if fr.noise_T is not None else 1e-7
    dip = DipoleModel.for_magnet(ds.array, ds.magnet)
    models = {"lm": dip}
    phys = None
    if physics is not None:
        from calib.diagnosis.files import physics_for_dataset

        phys = physics_for_dataset(physics, ds).physics.for_localization()
        models["physics"] = phys
    models["loop"] = test_network(ds.array, ds.magnet.nominal_moment_Am2, delta_rel, seed)
    # the same network through eager torch: the reference of the fused inference (pirnet.inference)
    loop = models["loop"]
    models["loop_eager"] = PIRNetModel(ds.array, loop.moment, loop.net, loop.scaling, dtype=loop.dtype, inference="eager")
    if phys is not None:
        models["loop_physics"] = test_network(ds.array, ds.magnet.nominal_moment_Am2, delta_rel, seed, base=phys)
    out = {name: _time_model(m, fr, n_single, sigma, rng, threads=torch_threads) for name, m in models.items()}
    # the loop with a linearisation at every pass (no value or chord passes): the reference
    out["loop_relinearise"] = _time_model(models["loop"], fr, n_single, sigma, rng, options=RELINEARISE,
                                          threads=torch_threads)
    ref = out["lm"]
    for r in out.values():
        for k in ("batched_ms_per_frame", "single_cold_ms", "single_warm_ms"):
            r[k.replace("_ms", "").replace("_per_frame", "") + "_over_lm"] = r[k] / ref[k]
    lo, lr, le = out["loop"], out["loop_relinearise"], out["loop_eager"]
    for k in ("batched_ms_per_frame", "single_cold_ms", "single_warm_ms"):
        lo[k.replace("_ms", "").replace("_per_frame", "") + "_over_relinearise"] = lo[k] / lr[k]
        lo[k.replace("_ms", "").replace("_per_frame", "") + "_over_eager"] = lo[k] / le[k]
    lo["pos_err_mm_mean_minus_eager"] = lo["pos_err_mm_mean"] - le["pos_err_mm_mean"]
    # the acceptance rule, before and after, on the same frames
    old = lm.solve(dip, fr.B, noise_T=fr.noise_T, valid=fr.valid, options=ABSOLUTE_ONLY)
    new = lm.solve(dip, fr.B, noise_T=fr.noise_T, valid=fr.valid)
    acceptance = {tag: {"median_iterations": float(np.median(r.iterations)),
                        "pos_err_mm_mean": float(position_error(r.pose, fr.gt).mean() * 1e3),
                        "ori_err_deg_mean": float(orientation_error_deg(r.pose, fr.gt).mean())}
                  for tag, r in (("absolute_chi2", old), ("relative", new))}
    return {"schema": SCHEMA, "benchmark": "models", "dataset": str(dataset), "physics": physics,
            "frames": int(fr.B.shape[0]), "torch_threads": torch_threads, "delta_rel": delta_rel,
            "methods": out, "acceptance": acceptance,
            "machine": f"{platform.processor() or platform.machine()}"}
