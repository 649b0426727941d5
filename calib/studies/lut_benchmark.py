"""`calib benchmark lut`: the table's build rate, query latency and accuracy against the LM it
corrects, on a stand-in model (a perturbed PIRNet) and a synthetic table (docs/lut.md)."""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from calib.data.frames import SATURATION_MARGIN
from calib.lut.build import build_lut
from calib.lut.executors import import_ray, in_workers, on_ray, ray_connect
from calib.lut.grid import COARSE_GRID, PAPER_GRID, LUTError, load_grid
from calib.lut.source import model_spec
from calib.lut.table_file import SCHEMA, create_table_file, read_table
from calib.machine import torch_threads, usable_cores
from pirnet import lm
from pirnet.augmented import Physics
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.lut import DEFAULT_BATCH, STATUS_OK, Axis, LUTGrid, ShardResult, compute_shard
from pirnet.pirnet_model import PIRNetModel


def perturbed_pirnet(array: SensorArray, magnet: MagnetSpec, *, rel: float = 0.03, seed: int = 0,
                     small: bool = False, dtype: str = "float32") -> PIRNetModel:
    """A PIRNetModel whose head is random (not zero), scaled so that ΔB's RMS is ``rel`` of the
    dipole field's over the paper's workspace: a stand-in for a fine-tuned model."""
    import torch

    from pirnet.dipole import dipole_field
    from pirnet.network import NetConfig, PIRNet
    from pirnet.scaling import Scaling

    kw = dict(channels=16, stem_channels=8, blocks=1, mlp_hidden=16, kernel_channels=False) if small else {}
    cfg = NetConfig(grid_shape=array.grid_shape, zero_head=False, **kw)
    torch.manual_seed(seed)
    net = PIRNet(cfg)
    rng = np.random.default_rng(seed)
    P = np.column_stack([rng.uniform(-0.08, 0.08, (256, 2)), rng.uniform(0.06, 0.14, 256),
                         _unit(rng.normal(size=(256, 3)))])
    m = PIRNetModel(array, magnet.nominal_moment_Am2, net, Scaling(grid_shape=array.grid_shape), dtype=torch.float64)
    ratio = np.sqrt((m.delta(P) ** 2).mean() / (dipole_field(P, array.positions, m.moment, array.rotations) ** 2).mean())
    with torch.no_grad():
        net.head.weight.mul_(rel / ratio)
        net.head.bias.mul_(rel / ratio)
    return PIRNetModel(array, magnet.nominal_moment_Am2, net, Scaling(grid_shape=array.grid_shape),
                       dtype=getattr(torch, dtype))


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def gain_physics(array: SensorArray, magnet: MagnetSpec, *, gain: float = 0.02, moment: float = 0.03,
                 seed: int = 0) -> Physics:
    """A Physics with per-sensor gains (σ ``gain``) and a moment scale: a realistic mismatch."""
    rng = np.random.default_rng(seed)
    return Physics(array, magnet, {"sensor_gain": rng.normal(0.0, gain, 3 * array.n),
                                   "moment_scale": np.array([moment])})


def _synthetic_table(path: Path, grid: LUTGrid, seed: int = 0) -> None:
    """A table file of ``grid`` holding smooth made-up corrections (~1 mm, ~1°): the size and
    layout of a real one, for load and query timings without a half-hour build."""
    rng = np.random.default_rng(seed)
    create_table_file(path, grid, {"schema": SCHEMA, "complete": False, "grid": grid.to_json(),
                                   "model_kind": "synthetic"})
    import h5py

    from pirnet.pose import rotvec_to_quat

    a = rng.normal(size=(3, 3)) * 0.01
    w = rng.normal(size=3) * 0.01
    with h5py.File(path, "r+") as f:
        for s in range(grid.n_shards):
            poses, index = grid.shard_poses(s)
            dp = 1e-3 * np.sin(poses[:, :3] @ a * 100.0 + poses[:, 3:6])
            q = rotvec_to_quat(0.017 * np.cos(poses[:, 3:6] * 2.0 + w))
            iz, ix = grid.shard_index(s)
            f["dp"][iz, ix] = dp.astype(np.float32)[index]
            f["q"][iz, ix] = q.astype(np.float32)[index]
            f["status"][iz, ix] = np.zeros(index.shape, np.uint8)
            f["shard_done"][s] = 1
        f.attrs["complete"] = True


def _box_poses(rng, n: int, lo, hi) -> np.ndarray:
    p = rng.uniform(lo, hi, size=(n, 3))
    return np.column_stack([p, _unit(rng.normal(size=(n, 3)))])


def _summary(err: np.ndarray) -> dict:
    return {"mean": float(np.mean(err)), "p95": float(np.percentile(err, 95)), "max": float(np.max(err))}


def _median_single(fn, frames: np.ndarray, repeat: int = 1) -> float:
    ts = []
    for f in frames:
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn(f)
        ts.append((time.perf_counter() - t0) / repeat)
    return float(np.median(ts))


def benchmark_lut(*, work: str | os.PathLike | None = None, shards: int = 2, ray: bool = True,
                  accuracy_poses: int = 300, query_frames: int = 2000, single_frames: int = 200,
                  seed: int = 0, bench: str | os.PathLike | None = None,
                  grid: str | os.PathLike = PAPER_GRID, warmup_grid: str | os.PathLike = COARSE_GRID,
                  accuracy: bool = True) -> dict:
    """The PIRNet-LUT's numbers on a simulated bench (default: the default bench) and a grid
    (default: the paper's, whose name the keys ``paper_grid…`` keep), in one dict, schema
    ``pirnet-lut-benchmark/1`` with the files read and their sha256 (docs/outputs.md); every
    time a ratio against a reference measured in the same run:

    * ``build``: entries/s over the first ``shards`` shards of the paper grid with a
      paper-size PIRNet whose head is random (ΔB 3 % of the field), in-process with one torch
      thread and with one per core (interleaved, best of two passes), in one worker process per
      core (``calib lut --workers``: their start timed apart) and on a local Ray (same shards;
      tables compared), and the extrapolated paper-grid build times; float32 rounding of Δp
      against Δp;
    * ``load``: a paper-size table file (made-up corrections: the size and layout of a real
      one) opened memory-mapped and read into memory;
    * ``query``: cost per frame of the compiled direct and inverse lookup, batched (a thread
      per frame) and single-frame (the plain loop), against the dipole LM on the same frames;
    * ``accuracy`` (unless ``accuracy=False``): held-out poses of two models (sensor gains +
      moment scale; a small PIRNet with a random head) on a table at the grid's angular
      resolution over a sub-box: position and axis error of the uncorrected LM, the direct and
      the inverse lookup (noise-free readings).
    """
    import torch

    from calib.config.bench import DEFAULT_BENCH, load_bench
    from calib.data.files import sha256_file
    from pirnet.metrics import orientation_error_deg, position_error

    bench = DEFAULT_BENCH if bench is None else bench
    cfg = load_bench(bench)
    array, magnet = cfg.array, cfg.magnet
    paper, warmup = load_grid(grid), load_grid(warmup_grid)
    res: dict[str, Any] = {"schema": "pirnet-lut-benchmark/1", "bench": cfg.name, "bench_file": os.fspath(bench),
                           "bench_sha256": sha256_file(bench), "grid": paper.name, "grid_file": os.fspath(grid),
                           "grid_sha256": sha256_file(grid), "warmup_grid_file": os.fspath(warmup_grid),
                           "warmup_grid_sha256": sha256_file(warmup_grid), "seed": seed,
                           "torch_threads": torch.get_num_threads()}
    tmp = Path(tempfile.mkdtemp(prefix="lut-bench-", dir=None if work is None else os.fspath(work)))
    rng = np.random.default_rng(seed)
    res["paper_grid"] = {"entries": paper.n_entries, "distinct_entries": paper.distinct_entries(),
                         "shards": paper.n_shards, "table_MB": paper.n_entries * 29 / 1e6}
    clip_T = SATURATION_MARGIN * array.full_scale_T if array.full_scale_T else None
    dip = DipoleModel(array, magnet.nominal_moment_Am2)
    try:
        # ---- build throughput: the same shards in-process at 1 and at every core's torch
        # threads (interleaved, best of the two passes each), then on Ray
        model = perturbed_pirnet(array, magnet)
        sub = list(range(shards))
        model.field(paper.shard_poses(0)[0][:64])  # warm torch
        cores = usable_cores()
        n_dist = paper.distinct_entries() // paper.n_shards * len(sub)
        per_thread: dict[int, float] = {}
        tables: dict[int, list[ShardResult]] = {}
        for _ in range(2):
            for th in sorted({1, cores}):
                with torch_threads(th):
                    t0 = time.perf_counter()
                    tables[th] = [compute_shard(model, paper, s, clip_T=clip_T) for s in sub]
                    per_thread[th] = min(per_thread.get(th, math.inf), time.perf_counter() - t0)
        inproc = tables[1]
        t_in = min(per_thread.values())  # the better thread count (1 on a busy machine: docs/lut.md)
        build: dict[str, Any] = {"shards": len(sub), "distinct_entries": n_dist, "batch": DEFAULT_BATCH,
                                 "cores": cores, "not_converged": int(sum(int((r.status != STATUS_OK).sum())
                                                                          for r in inproc))}
        for th, s in per_thread.items():
            build[f"in_process_{th}_threads_s"] = s
            build[f"in_process_{th}_threads_entries_per_s"] = n_dist / s
            build[f"paper_grid_in_process_{th}_threads_min"] = paper.distinct_entries() * s / n_dist / 60.0
        build["threads_speedup"] = per_thread[1] / per_thread[cores]
        build["threads_identical"] = all(np.array_equal(a.dp, b.dp) and np.array_equal(a.q, b.q)
                                         for a, b in zip(tables[1], tables[cores]))
        from pirnet.lut import compute_entries

        e = compute_entries(model, paper.shard_poses(0)[0][:2000], clip_T=clip_T)
        build["dp_median_mm"] = float(np.median(np.linalg.norm(e.dp, axis=1)) * 1e3)
        build["dp_float32_rounding_max_mm"] = float(np.abs(e.dp.astype(np.float32) - e.dp).max() * 1e3)
        build["q_float32_rounding_max_deg"] = float(np.degrees(np.abs(e.q.astype(np.float32) - e.q).max() * 2))
        # worker processes of this machine (calib lut --workers) on the same shards: each
        # shard's own seconds (ShardResult.seconds, in its worker) give the rate once the
        # workers run; the rest of the wall time is the pool's start (spawn, import torch,
        # rebuild the model), paid once per build
        spec = model_spec(model)
        t0 = time.perf_counter()
        wres = sorted(in_workers(spec, paper, sub, DEFAULT_BATCH, clip_T, cores), key=lambda r: r.shard)
        t_w = time.perf_counter() - t0
        per_entry = sum(r.seconds for r in wres) / n_dist  # one worker's seconds per entry
        t_start = max(t_w - per_entry * n_dist / cores, 0.0)
        build.update({"workers": cores, "workers_s": t_w, "workers_start_s": t_start,
                      "workers_entries_per_s": cores / per_entry, "workers_speed_vs_in_process": t_in / t_w,
                      "paper_grid_workers_min": (t_start + paper.distinct_entries() * per_entry / cores) / 60.0,
                      "workers_identical": all(np.array_equal(a.dp, b.dp) and np.array_equal(a.q, b.q)
                                               and np.array_equal(a.status, b.status) for a, b in zip(inproc, wres))})
        if ray:
            try:
                rmod = import_ray()
            except LUTError as err:
                build["ray"] = str(err)
            else:
                spec = model_spec(model)
                t0 = time.perf_counter()
                started = ray_connect(rmod, "auto")
                build["ray_init_s"] = time.perf_counter() - t0
                try:
                    n_cpu = int(rmod.cluster_resources().get("CPU", 1))
                    t0 = time.perf_counter()  # start the workers and build the model in each
                    list(on_ray(spec, paper, [paper.n_shards - 1] * n_cpu, 64, clip_T, "auto"))
                    build["ray_worker_start_s"] = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    rays = sorted(on_ray(spec, paper, sub, DEFAULT_BATCH, clip_T, "auto"), key=lambda r: r.shard)
                    t_ray = time.perf_counter() - t0
                finally:
                    if started:
                        rmod.shutdown()
                build.update({"ray_cpus": n_cpu, "ray_s": t_ray, "ray_entries_per_s": n_dist / t_ray,
                              "ray_speed_vs_in_process": t_in / t_ray,  # the faster in-process
                              "paper_grid_ray_min": paper.distinct_entries() * t_ray / n_dist / 60.0,
                              "ray_identical": all(np.array_equal(a.dp, b.dp) and np.array_equal(a.q, b.q)
                                                   and np.array_equal(a.status, b.status)
                                                   for a, b in zip(inproc, rays))})
        else:
            build["ray"] = "not timed (calib benchmark lut --ray times it)"
        res["build"] = build

        # ---- load and query on a paper-size file
        qp = _box_poses(rng, query_frames, (-0.07, -0.07, 0.07), (0.07, 0.07, 0.13))
        B = dip.field(qp)
        lm.solve(dip, B[:20])
        lm_batch = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            est = lm.solve(dip, B).pose
            lm_batch = min(lm_batch, (time.perf_counter() - t0) / len(qp))
        lm_single = _median_single(lambda b: lm.solve(dip, b), B[:single_frames])
        # the compiled query's kernels, loaded (or compiled) on a small file of the same kind
        warm = tmp / "warm.h5"
        _synthetic_table(warm, warmup, seed)
        Tw = read_table(warm)
        for inverse in (False, True):
            Tw.correct(qp[0], inverse=inverse)
            Tw.correct(qp[:64], inverse=inverse)
        del Tw
        path = tmp / "paper-synthetic.h5"
        t0 = time.perf_counter()
        _synthetic_table(path, paper, seed)
        write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        T = read_table(path)
        t_mmap = time.perf_counter() - t0
        t0 = time.perf_counter()
        T.correct(qp)  # the first queries touch the pages they need
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        Tm = read_table(path, mmap=False)
        t_read = time.perf_counter() - t0
        del Tm
        res["load"] = {"file_MB": path.stat().st_size / 1e6, "write_s": write_s, "mmap_s": t_mmap,
                       "read_into_memory_s": t_read, "first_batch_query_s": first}

        def batched(fn) -> float:  # best of 3, per frame
            best = math.inf
            for _ in range(3):
                t0 = time.perf_counter()
                fn()
                best = min(best, time.perf_counter() - t0)
            return best / len(qp)

        direct_b = batched(lambda: T.correct(est))
        inverse_b = batched(lambda: T.correct(est, inverse=True))
        direct_1 = _median_single(lambda p: T.correct(p), est[:single_frames], 20)
        inverse_1 = _median_single(lambda p: T.correct(p, inverse=True), est[:single_frames], 20)
        res["query"] = {"frames": len(qp), "compiled": True, "lm_batch_ms": lm_batch * 1e3,
                        "lm_single_ms": lm_single * 1e3,
                        "direct_batch_ms": direct_b * 1e3, "inverse_batch_ms": inverse_b * 1e3,
                        "direct_single_ms": direct_1 * 1e3, "inverse_single_ms": inverse_1 * 1e3,
                        "direct_batch_vs_lm_batch": direct_b / lm_batch,
                        "inverse_batch_vs_lm_batch": inverse_b / lm_batch,
                        "direct_single_vs_lm_single": direct_1 / lm_single,
                        "inverse_single_vs_lm_single": inverse_1 / lm_single,
                        "single_adds_at_most_0_1_ms": bool(max(direct_1, inverse_1) <= 1e-4)}
        T = None  # the mapped file is released before its folder goes

        # ---- accuracy: the grid's angles (the paper's resolution) over a sub-box, held-out poses inside it
        if not accuracy:
            return res
        box = LUTGrid(Axis.count(-0.015, 0.015, 7), Axis.count(-0.015, 0.015, 7), Axis.count(0.085, 0.105, 5),
                      paper.polar, paper.azimuth, name="accuracy sub-box")
        acc: dict[str, Any] = {"grid": {"x_m": [-0.015, 0.015, 7], "y_m": [-0.015, 0.015, 7],
                                        "z_m": [0.085, 0.105, 5],
                                        **{f"{k}_deg": [round(math.degrees(a.start), 9),
                                                        round(math.degrees(a.stop), 9), a.n]
                                           for k, a in (("polar", box.polar), ("azimuth", box.azimuth))},
                                        "entries": box.n_entries}}
        held = _box_poses(rng, accuracy_poses, (-0.01, -0.01, 0.09), (0.01, 0.01, 0.10))
        for name, m in (("physics", gain_physics(array, magnet, seed=seed)),
                        ("pirnet_small", perturbed_pirnet(array, magnet, small=True, seed=seed))):
            out = tmp / f"acc-{name}.h5"
            t0 = time.perf_counter()
            b = build_lut(m, None, box, out, overwrite=True)
            Bh = np.asarray(m.field(held))
            r = lm.solve(dip, Bh, valid=None if clip_T is None else np.abs(Bh) < clip_T)
            T = read_table(out)
            row = {"build_s": time.perf_counter() - t0, "not_converged": b.not_converged}
            for label, (pz, fl) in (("lm", (r.pose, np.zeros(len(held), np.uint8))),
                                    ("direct", T.correct(r.pose)), ("inverse", T.correct(r.pose, inverse=True))):
                row[label] = {"pos_err_mm": _summary(position_error(pz, held) * 1e3),
                              "ori_err_deg": _summary(orientation_error_deg(pz, held)), "flagged": int((fl != 0).sum())}
            row["inverse_vs_direct_pos"] = row["inverse"]["pos_err_mm"]["mean"] / row["direct"]["pos_err_mm"]["mean"]
            row["direct_vs_lm_pos"] = row["direct"]["pos_err_mm"]["mean"] / row["lm"]["pos_err_mm"]["mean"]
            acc[name] = row
            T = None  # the mapped file is released before its folder goes
        res["accuracy"] = acc
    finally:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return res
