"""Where a table's shards are computed: in this process, in worker processes of this machine
(``--workers``), or as Ray tasks on a local instance or a cluster (``--ray``); all give the
same shards bit for bit (one torch and one numba thread per worker, as the in-process build
runs with ``--threads 1``)."""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator
from typing import Any

from calib.lut.grid import LUTError
from calib.lut.source import model_from_spec
from pirnet.lut import LUTGrid, ShardResult, compute_shard

RAY_HINT = "pip install -e '.[cluster]'"


# --------------------------------------------------------------------------------------
# executors


def in_process(model, grid: LUTGrid, todo: list[int], batch, clip_T) -> Iterator[ShardResult]:
    for s in todo:
        yield compute_shard(model, grid, s, batch=batch, clip_T=clip_T)


_WORKER_MODELS: dict[str, Any] = {}


def _worker_model(spec: dict):
    """The model of ``spec`` in a worker process, rebuilt once per process, on one torch and
    one numba thread (a worker is one core's share)."""
    import numba
    import torch

    torch.set_num_threads(1)
    numba.set_num_threads(1)
    model = _WORKER_MODELS.get(spec["fingerprint"])
    if model is None:
        _WORKER_MODELS.clear()
        model = _WORKER_MODELS[spec["fingerprint"]] = model_from_spec(spec)
    return model


def ray_shard(spec: dict, grid_json: str, shard: int, batch, clip_T) -> ShardResult:
    """A shard as a Ray task."""
    return compute_shard(_worker_model(spec), LUTGrid.from_dict(json.loads(grid_json)), shard, batch=batch,
                         clip_T=clip_T)


_POOL_JOB: dict[str, Any] = {}


def _pool_start(spec: dict, grid_json: str, batch, clip_T) -> None:
    """A worker process's start: Ctrl-C is the parent's to handle (it ends the pool), the model
    and the grid made once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _POOL_JOB.update(model=_worker_model(spec), grid=LUTGrid.from_dict(json.loads(grid_json)), batch=batch,
                     clip_T=clip_T)


def _pool_shard(shard: int) -> ShardResult:
    j = _POOL_JOB
    return compute_shard(j["model"], j["grid"], shard, batch=j["batch"], clip_T=j["clip_T"])


def in_workers(spec: dict, grid: LUTGrid, todo: list[int], batch, clip_T, workers: int) -> Iterator[ShardResult]:
    """The shards in ``workers`` processes of this machine (spawned, so that no torch or
    OpenMP state is inherited), yielded as each finishes. When the consumer stops (an error,
    a Ctrl-C in its progress), the workers are terminated: their unfinished shards are
    simply not done, as in the other executors."""
    import multiprocessing as mp

    pool = mp.get_context("spawn").Pool(workers, initializer=_pool_start,
                                        initargs=(spec, grid.to_json(), batch, clip_T))
    try:
        yield from pool.imap_unordered(_pool_shard, todo, chunksize=1)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def import_ray():
    try:
        import ray
    except ImportError:
        raise LUTError(f"--ray needs Ray, which is not installed: {RAY_HINT}") from None
    return ray


def ray_connect(ray, address: str) -> bool:
    """Attach to (or for "auto" with no cluster, start) Ray; True when this call did."""
    if ray.is_initialized():
        return False
    kw = {"include_dashboard": False, "logging_level": "warning", "log_to_driver": False}
    if address == "auto":
        try:
            ray.init(address="auto", **kw)
        except ConnectionError:  # no cluster running: a local one
            ray.init(**kw)
    else:
        try:
            ray.init(address=address, **kw)
        except ConnectionError as e:
            raise LUTError(f"--ray {address}: cannot reach a Ray cluster there ({e})") from None
    return True


def on_ray(spec: dict, grid: LUTGrid, todo: list[int], batch, clip_T, address: str) -> Iterator[ShardResult]:
    ray = import_ray()
    started = ray_connect(ray, address)
    pending: dict = {}
    try:
        task = ray.remote(num_cpus=1)(ray_shard)
        spec_ref = ray.put(spec)
        gj = grid.to_json()
        window = 2 * max(1, int(ray.cluster_resources().get("CPU", 1)))
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < window:
                s = queue.pop(0)
                pending[task.remote(spec_ref, gj, s, batch, clip_T)] = s
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                yield ray.get(ref)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------------------
# the build
