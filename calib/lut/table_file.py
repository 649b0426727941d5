"""The table file (HDF5, schema ``pirnet-lut/1``), written and read here only.

Datasets ``dp`` (float32, grid shape × 3, m), ``q`` (float32, × 4, scalar-first), ``status``
(uint8; 255 = not built yet) and ``shard_done`` (uint8 per shard). The three table datasets
are *contiguous* and allocated when the file is made, so the reader memory-maps them
(:func:`read_table`) and a shard is one contiguous slab written in place. A build writes
``<out>.partial`` (made atomically as an empty table), marks each shard done after its slab is
flushed, and on completion publishes it as ``<out>`` (fsync + rename): an interrupted build
leaves a partial file that ``--resume`` continues, computing only the shards not marked done,
and the result is bit-identical to an uninterrupted build (each shard depends only on the
model and the grid)."""

from __future__ import annotations

import json
import math
import os
from datetime import UTC, datetime
from pathlib import Path

import h5py
import numpy as np

from calib.data.files import atomic_path
from calib.lut.grid import LUTError
from calib.lut.source import Source
from calib.provenance import software_versions
from pirnet import lm
from pirnet.lut import STATUS_NOT_COMPUTED, LookupTable, LUTGrid
from pirnet.pirnet_model import array_to_dict, magnet_to_dict

SCHEMA = "pirnet-lut/1"
DSETS = ("dp", "q", "status")  # the table's datasets, contiguous (memory-mapped by read_table)



def partial_path(out: str | os.PathLike) -> Path:
    """Where an unfinished build of ``out`` lives (resumable with ``--resume``)."""
    return Path(f"{os.fspath(out)}.partial")


def utc_now() -> str:
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def build_identity(grid: LUTGrid, src: Source, clip_T: float | None, options: lm.LMOptions, batch: int) -> dict:
    """The attributes a resumed build must match (everything an entry depends on, the network
    batch included: a float32 network's rounding can depend on its batch size)."""
    return {"grid": grid.to_json(), "model_fingerprint": src.spec["fingerprint"], "batch": int(batch),
            "clip_T": -1.0 if clip_T is None else float(clip_T),
            "lm_options": json.dumps({k: getattr(options, k) for k in options.__dataclass_fields__},
                                     sort_keys=True, default=str)}


def table_attrs(grid: LUTGrid, src: Source, identity: dict, grid_file: str) -> dict:
    return {"schema": SCHEMA, "complete": False, **identity, "grid_file": grid_file, "model_kind": src.kind,
            "base": src.base_label, "model_path": src.model_path, "model_sha256": src.model_sha256,
            "physics_path": src.physics_path, "physics_sha256": src.physics_sha256,
            "array": json.dumps(array_to_dict(src.array)), "array_id": src.array_id,
            "magnet": json.dumps(None if src.magnet is None else magnet_to_dict(src.magnet)),
            "moment_Am2": float(src.model.moment), "software": json.dumps(software_versions()),
            "registration_physics": json.dumps(src.registration) if src.registration else "",
            "build_started": utc_now(), "build_seconds": 0.0, "entries_distinct": grid.distinct_entries(),
            "shard": "one (z, x): every y and axis of one x at one height"}


def create_table_file(path: str | os.PathLike, grid: LUTGrid, attrs: dict, *, overwrite: bool = True) -> None:
    """An empty table file (every entry 'not computed', no shard done), made atomically: the
    three table datasets contiguous and allocated now, so that each sits at a fixed offset
    (memory-mappable) and a shard's slab is written in place."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with h5py.File(tmp, "w") as f:
            shape = grid.shape
            for name, extra, dtype, fill in (("dp", (3,), np.float32, np.nan), ("q", (4,), np.float32, np.nan),
                                             ("status", (), np.uint8, STATUS_NOT_COMPUTED)):
                dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
                dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
                f.create_dataset(name, shape=shape + extra, dtype=dtype, dcpl=dcpl, fillvalue=fill,
                                 fill_time="alloc")
            f.create_dataset("shard_done", shape=(grid.n_shards,), dtype=np.uint8, fillvalue=0, fill_time="alloc")
            f.attrs.update(attrs)


def open_partial(path: Path, identity: dict):
    try:
        f = h5py.File(path, "r+")
    except OSError as e:
        raise LUTError(f"{path}: cannot be resumed ({e}); delete it or pass --overwrite to start again") from None
    a = f.attrs
    if a.get("schema") != SCHEMA:
        f.close()
        raise LUTError(f"{path}: not a {SCHEMA} partial table; delete it or pass --overwrite")
    for k, v in identity.items():
        have = a.get(k)
        have = have.decode() if isinstance(have, bytes) else have
        if k == "batch":
            differ = have is None or int(have) != v
        elif k == "clip_T":
            differ = not math.isclose(float(have), float(v), rel_tol=1e-12, abs_tol=0.0)
        else:
            differ = have != v
        if differ:
            f.close()
            if k == "batch" and have is not None:
                raise LUTError(f"{path}: was started with --batch {int(have)}; resume with --batch {int(have)} "
                               "or pass --overwrite to start again")
            what = {"grid": "another grid", "model_fingerprint": "another model", "clip_T": "another full scale",
                    "lm_options": "other LM options", "batch": "an older version (no batch recorded)"}[k]
            raise LUTError(f"{path}: was started with {what}; pass --overwrite to start again")
    return f


def read_table(path, *, mmap: bool = True) -> LookupTable:
    """Open a table file. ``mmap``: the three arrays are memory-mapped from the file (the
    datasets are contiguous and uncompressed; pages are read on first touch), else read
    into memory. ValueError (one line) for a file that is not a complete table."""
    path = str(path)
    with h5py.File(path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        if attrs.get("schema") != SCHEMA:
            raise ValueError(f"{path}: not a {SCHEMA} table (schema {attrs.get('schema')!r})")
        if not bool(attrs.get("complete", False)):
            raise ValueError(f"{path}: an unfinished build (resume it with --resume)")
        grid = LUTGrid.from_dict(json.loads(attrs["grid"]))
        arrays: list[np.ndarray] = []
        for name in DSETS:
            d = f[name]
            off = d.id.get_offset()
            if mmap and d.chunks is None and d.compression is None and off is not None:
                arrays.append(np.memmap(path, dtype=d.dtype, mode="r", offset=off, shape=d.shape))
            else:
                a = np.empty(d.shape, dtype=d.dtype)
                d.read_direct(a)
                arrays.append(a)
    dp, q, status = arrays
    return LookupTable(grid, dp, q, status, attrs=attrs, path=path)
