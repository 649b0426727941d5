"""Where a table's shards are computed: in this process, or as Ray tasks on a local instance or
a cluster (``--ray``); both give the same shards bit for bit."""

from __future__ import annotations

import json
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


def ray_shard(spec: dict, grid_json: str, shard: int, batch, clip_T) -> ShardResult:
    """A shard as a Ray task: the model rebuilt once per worker process, one thread."""
    import numba
    import torch

    torch.set_num_threads(1)
    numba.set_num_threads(1)
    model = _WORKER_MODELS.get(spec["fingerprint"])
    if model is None:
        _WORKER_MODELS.clear()
        model = _WORKER_MODELS[spec["fingerprint"]] = model_from_spec(spec)
    return compute_shard(model, LUTGrid.from_dict(json.loads(grid_json)), shard, batch=batch, clip_T=clip_T)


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
