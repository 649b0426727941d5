"""`calib lut`'s entry: :func:`build_lut` — the grid, the source, the table file, its shards
computed by an executor (resumable), and the result (:class:`LUTBuild`)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.data.files import OutputError, check_output, publish
from calib.data.frames import SATURATION_MARGIN
from calib.lut.executors import import_ray, in_process, in_workers, on_ray
from calib.lut.grid import COARSE_GRID, LUTError, grid_for_workspace, is_auto_grid, load_grid, parse_auto_grid
from calib.lut.source import Source, resolve_source
from calib.lut.table_file import (
    DSETS,
    build_identity,
    create_table_file,
    open_partial,
    partial_path,
    table_attrs,
    utc_now,
)
from calib.machine import usable_cores
from pirnet.lut import BUILD_OPTIONS, DEFAULT_BATCH, STATUS_NOT_COMPUTED, STATUS_OK, LUTGrid

Progress = Callable[[int, int], None]  # (entries done, entries in the table)

#: ``workers="auto"``: one worker process per usable core when at least this many distinct
#: entries are left to compute (~30 s on one core), else the build stays in this process (a
#: worker takes a few seconds to start: import torch, rebuild the model)
AUTO_WORKERS_MIN_ENTRIES = 200_000




@dataclass
class LUTBuild:
    out: Path
    grid: LUTGrid
    executor: str
    shards: int
    shards_computed: int  # this run
    shards_resumed: int  # already done in the partial file
    entries_computed: int  # distinct entries computed this run (poles once)
    seconds: float  # this run's wall time
    not_converged: int  # entries of the whole table whose LM did not converge
    source: Source
    notes: list[str] = field(default_factory=list)

    @property
    def entries_per_s(self) -> float:
        return self.entries_computed / self.seconds if self.seconds > 0 else float("nan")

    def describe(self) -> str:
        """What was built, in one line: entries, the grid's shape, the base, the shards computed
        here and resumed, the time, the executor, the entries that did not converge."""
        g = self.grid
        return (f"{g.n_entries} entries ({' × '.join(map(str, g.shape))}), {self.source.base_label}; "
                f"{self.shards_computed} of {self.shards} shards computed here"
                + (f" ({self.shards_resumed} resumed)" if self.shards_resumed else "")
                + f" in {self.seconds:.0f} s ({self.executor})"
                + (f"; {self.not_converged} entries did not converge (flagged in queries)" if self.not_converged else ""))


def default_table_path(source) -> Path:
    """Where a table built from ``source`` (a checkpoint or a physics file) goes by default:
    luts/<its name>.h5 (luts/table.h5 without one)."""
    return Path("luts") / f"{Path(source).stem if source is not None else 'table'}.h5"


def table_to_build(grid, out, checkpoint, *, overwrite: bool) -> Path:
    """The table ``calib finetune --lut-grid`` builds from ``checkpoint`` once it is trained,
    checked before the training: the grid read, ``out`` (default :func:`default_table_path`)
    free to write where its folder exists. The table's path."""
    parse_auto_grid(grid) if is_auto_grid(grid) else load_grid(grid)
    out = out or default_table_path(checkpoint)
    if out.parent.is_dir():
        check_output(out, overwrite=overwrite, option="--lut-out")
    return out


def build_lut(model=None, physics=None, grid: str | os.PathLike | LUTGrid = COARSE_GRID,
              out: str | os.PathLike = "luts/table.h5", *, resume: bool = False, overwrite: bool = False,
              ray: str | None = None, progress: Progress | None = None, batch: int | None = None,
              clip: bool = True, make_folder: bool = False, workers: int | str = 1) -> LUTBuild:
    """Build (or with ``resume`` continue) the table of ``model`` (checkpoint path or
    PIRNetModel) and/or ``physics`` (physics.json path or Physics) on ``grid`` (a grid file
    or LUTGrid) into ``out``. ``ray``: None (shards in this process), "auto" (attach to or
    start a local Ray) or a cluster address. ``progress(done, total)`` in entries after each
    shard; an exception it raises (KeyboardInterrupt) stops the build, leaving
    ``<out>.partial``. ``batch``: poses per model call (default :data:`pirnet.lut.DEFAULT_BATCH`;
    a resume must use the batch the build started with). ``clip``:
    readings at or above the array's full scale (× SATURATION_MARGIN) are left out of the
    fit, as the runtime does. Existing ``out`` refused unless ``overwrite``, before any work;
    ``make_folder``: a missing folder of ``out`` is made once the inputs are checked.
    ``workers``: the shards in that many processes of this machine (one thread each), or
    "auto" (one per usable core for a table of at least :data:`AUTO_WORKERS_MIN_ENTRIES`
    entries left; else in this process); 1: in this process."""
    out = Path(out)
    if resume and overwrite:
        raise LUTError("--resume continues <out>.partial and --overwrite starts the table again: give one of them")
    if workers != "auto" and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise LUTError(f"--workers must be a whole number ≥ 1 or 'auto', got {workers!r}")
    if ray is not None and workers not in (1, "auto"):
        raise LUTError("--ray runs the shards on Ray's workers and --workers on this machine's processes: "
                       "give one of them")
    check_output(out, overwrite=overwrite, option="--out", new_folder=make_folder)
    if ray is not None:
        import_ray()
    auto = is_auto_grid(grid)
    if auto:
        steps = parse_auto_grid(grid)
    g = grid if isinstance(grid, LUTGrid) or auto else load_grid(grid)
    src = resolve_source(model, physics)
    if auto:
        if src.workspace is None:
            raise LUTError(f"--grid {grid}: the grid comes from a model's workspace; a physics alone records none "
                           "(give --model, or a grid file)")
        g = grid_for_workspace(src.workspace, *steps, name=os.fspath(grid))
    grid_file = "" if isinstance(grid, LUTGrid) else (
        f"{os.fspath(grid)} (the model's workspace: {src.workspace.describe()})" if auto else str(grid))
    fs = src.array.full_scale_T
    clip_T = SATURATION_MARGIN * fs if clip and fs else None
    batch = DEFAULT_BATCH if batch is None else max(1, int(batch))
    ident = build_identity(g, src, clip_T, BUILD_OPTIONS, batch)
    if make_folder:
        out.parent.mkdir(parents=True, exist_ok=True)
    part = partial_path(out)
    notes = list(src.notes)
    if src.workspace is not None:  # a fixed grid may reach where the model was never made for
        gx, gy, gz = np.meshgrid(g.x.values, g.y.values, g.z.values, indexing="ij")
        inside = src.workspace.contains(np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1))
        if not inside.all():
            notes.append(f"{int((~inside).sum())} of {inside.size} grid positions lie outside the workspace of the "
                         f"model ({src.workspace.describe()}, from {src.workspace.source}): its entries there "
                         "extrapolate; --grid auto lays the table over the workspace")
    if part.exists() and not resume and not overwrite:
        raise OutputError(f"{part}: an unfinished build of {out} exists; pass --resume to continue it or "
                          "--overwrite to start again")
    if not part.exists() or not resume:
        if resume:
            notes.append(f"no unfinished build at {part}: building from the start")
        create_table_file(part, g, table_attrs(g, src, ident, grid_file), overwrite=True)
    t0 = time.perf_counter()
    f = open_partial(part, ident)
    computed = entries = 0
    try:
        done = np.asarray(f["shard_done"][...], dtype=bool)
        todo = [int(s) for s in np.flatnonzero(~done)]
        resumed = g.n_shards - len(todo)
        per = g.shard_entries
        distinct_per = g.distinct_entries() // g.n_shards
        total = g.n_entries
        if progress is not None:
            progress(resumed * per, total)
        n_workers = 1 if ray is not None else _workers(workers, len(todo) * distinct_per)
        if ray is not None:
            executor, it = f"ray ({ray})", on_ray(src.spec, g, todo, batch, clip_T, ray)
        elif n_workers > 1:
            executor, it = f"{n_workers} worker processes", in_workers(src.spec, g, todo, batch, clip_T, n_workers)
        else:
            executor, it = "in-process", in_process(src.model, g, todo, batch, clip_T)
        dsets = {k: f[k] for k in DSETS}
        for res in it:
            iz, ix = g.shard_index(res.shard)
            dsets["dp"][iz, ix] = res.dp
            dsets["q"][iz, ix] = res.q
            dsets["status"][iz, ix] = res.status
            _sync(f)  # the slab is on disk before its shard is marked done (a power cut too)
            f["shard_done"][res.shard] = 1
            f.attrs["build_seconds"] = float(f.attrs["build_seconds"]) + res.seconds
            _sync(f)
            computed += 1
            entries += distinct_per
            if progress is not None:
                progress((resumed + computed) * per, total)
        status = f["status"][...]
        if (status == STATUS_NOT_COMPUTED).any():  # pragma: no cover - every shard was marked done
            raise LUTError(f"{part}: shards marked done hold entries never computed; pass --overwrite")
        bad = int((status != STATUS_OK).sum())
        f.attrs["complete"] = True
        f.attrs["build_finished"] = utc_now()
        f.attrs["executor"] = executor
        f.attrs["entries_not_converged"] = bad
    finally:
        f.close()
    publish(part, out, overwrite=overwrite)
    return LUTBuild(out, g, executor, g.n_shards, computed, resumed, entries, time.perf_counter() - t0, bad, src,
                    notes)


def parse_workers(text: str) -> int | str:
    """``--workers`` as typed: 'auto' or a whole number from 1 to 64."""
    t = str(text).strip().lower()
    if t == "auto":
        return "auto"
    if not t.isdigit() or not 1 <= int(t) <= 64:
        raise LUTError(f"--workers {text}: give a whole number from 1 to 64, or 'auto'")
    return int(t)


def _workers(workers: int | str, entries_left: int) -> int:
    """How many worker processes ``workers`` means for a build with ``entries_left`` entries."""
    if workers == "auto":
        return min(usable_cores(), 64) if entries_left >= AUTO_WORKERS_MIN_ENTRIES else 1
    return int(workers)


# --------------------------------------------------------------------------------------
# the benchmark


def _sync(f) -> None:
    """An open table file flushed and on disk (what a shard marked done promises)."""
    f.flush()
    os.fsync(f.id.get_vfd_handle())
