"""`calib lut`: build a magnet's PIRNet-LUT (paper §II-C) — grid files, the table file,
shards, resume, and the in-process and Ray executors. The entries and the query are
:mod:`pirnet.lut`; the file layout and the flags are documented in ``docs/lut.md``.

The table file (HDF5, schema ``pirnet-lut/1``): datasets ``dp`` (float32, grid shape × 3, m),
``q`` (float32, × 4, scalar-first), ``status`` (uint8; 255 = not built yet) and
``shard_done`` (uint8 per shard). The three table datasets are *contiguous* and allocated
when the file is made, so the loader memory-maps them (``LookupTable.load``) and a shard is
one contiguous slab written in place. A build writes ``<out>.partial`` (made atomically as
an empty table), marks each shard done after its slab is flushed, and on completion
publishes the partial file as ``<out>`` (fsync + rename): an interrupted build leaves a
partial file that ``--resume`` continues, computing only the shards not marked done, and
the result is bit-identical to an uninterrupted build (each shard depends only on the model
and the grid).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calib.config.loader import PROCEDURES_DIR, ProcedureError, load_toml_extending
from calib.data.files import OutputError, atomic_path, check_output, publish, sha256_file
from calib.data.frames import SATURATION_MARGIN
from calib.errors import CalibError
from pirnet import lm
from pirnet.augmented import Physics
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.lut import (
    BUILD_OPTIONS,
    DEFAULT_BATCH,
    DSETS,
    SCHEMA,
    STATUS_NOT_COMPUTED,
    STATUS_OK,
    Axis,
    LookupTable,
    LUTGrid,
    ShardResult,
    compute_shard,
)
from pirnet.pirnet_model import (
    CheckpointError,
    PIRNetModel,
    array_from_dict,
    array_to_dict,
    load_checkpoint,
    magnet_from_dict,
    magnet_to_dict,
    software_versions,
)

PAPER_GRID = PROCEDURES_DIR / "lut" / "paper.toml"
COARSE_GRID = PROCEDURES_DIR / "lut" / "coarse.toml"
#: ``--grid auto[:STEP_MM[,STEP_DEG]]``: a grid over the model's workspace (docs/lut.md)
AUTO_GRID, AUTO_STEP_MM, AUTO_STEP_DEG = "auto", 10.0, 10.0
RAY_HINT = "pip install -e '.[cluster]'"

Progress = Callable[[int, int], None]  # (entries done, entries in the table)


class LUTError(CalibError):
    """A table that cannot be built or resumed as asked; one line."""


# --------------------------------------------------------------------------------------
# grid files

_GRID_KEYS = {"name", "description", "x_m", "y_m", "z_m", "polar_deg", "azimuth_deg"}


def is_auto_grid(grid) -> bool:
    """``grid`` names the automatic grid (``auto`` or ``auto:STEP_MM[,STEP_DEG]``), not a file."""
    return isinstance(grid, (str, os.PathLike)) and os.fspath(grid).split(":")[0] == AUTO_GRID \
        and not os.path.exists(os.fspath(grid))


def parse_auto_grid(spec: str | os.PathLike) -> tuple[float, float]:
    """``auto[:STEP_MM[,STEP_DEG]]`` → (position step m, angle step rad); ProcedureError (one
    line naming --grid) for anything else."""
    text = os.fspath(spec)
    head, _, rest = text.partition(":")
    parts = [p for p in rest.split(",")] if rest else []
    try:
        mm = float(parts[0]) if parts else AUTO_STEP_MM
        deg = float(parts[1]) if len(parts) > 1 else AUTO_STEP_DEG
        if head != AUTO_GRID or len(parts) > 2 or not (0.5 <= mm <= 100.0 and 1.0 <= deg <= 90.0):
            raise ValueError
    except ValueError:
        raise ProcedureError(f"--grid {text}: expected a grid file or auto[:STEP_MM[,STEP_DEG]] with a step of "
                             "0.5–100 mm and 1–90°") from None
    return mm * 1e-3, math.radians(deg)


def grid_for_workspace(ws, step_m: float, step_rad: float, name: str = "auto") -> LUTGrid:
    """The model's workspace (:class:`pirnet.workspace.Workspace`) at positions no further
    apart than ``step_m`` (both ends included) and axes at ``step_rad`` in polar angle (both
    poles) and azimuth (periodic)."""
    def span(lo, hi):
        return Axis.count(lo, hi, max(2, int(math.ceil((hi - lo) / step_m - 1e-9)) + 1))

    n_pol = max(2, int(round(math.pi / step_rad)) + 1)
    n_az = max(2, int(round(2 * math.pi / step_rad)))
    return LUTGrid(span(*ws.x_m), span(*ws.y_m), span(*ws.z_m), Axis.count(0.0, math.pi, n_pol),
                   Axis.count(0.0, 2 * math.pi * (n_az - 1) / n_az, n_az, periodic_turn=True), name=name)


def load_grid(path: str | os.PathLike) -> LUTGrid:
    """A grid file (``[lut]`` table, the collection plans' convention: ``x_m = [lo, hi, n]``
    in metres, ``polar_deg`` / ``azimuth_deg = [lo, hi, n]`` in degrees; see
    procedures/lut/paper.toml) → :class:`LUTGrid` in m and rad; ProcedureError (one line)
    for anything wrong."""
    t = load_toml_extending(path).table("lut")
    t.unknown(_GRID_KEYS)

    def axis(key: str) -> Axis:
        lo, hi, n = t.vector(key, 3)
        if n != int(n) or n < 2 or not lo < hi:
            raise t.fail(key, f"expected [lo, hi, n] with lo < hi and whole n >= 2, got {[lo, hi, n]}")
        if key == "polar_deg" and not (0.0 <= lo and hi <= 180.0):
            raise t.fail(key, f"expected [lo, hi, n] within [0, 180], got {[lo, hi, n]}")
        if key == "azimuth_deg" and not (0.0 <= lo and hi < 360.0):
            raise t.fail(key, f"expected [lo, hi, n] within [0, 360), got {[lo, hi, n]}")
        scale = math.pi / 180.0 if key.endswith("_deg") else 1.0
        try:
            return Axis.count(lo * scale, hi * scale, int(n), periodic_turn=key == "azimuth_deg")
        except ValueError as e:
            raise t.fail(key, str(e)) from None

    try:
        return LUTGrid(axis("x_m"), axis("y_m"), axis("z_m"), axis("polar_deg"), axis("azimuth_deg"),
                       name=t.get("name", str, Path(path).stem))
    except ValueError as e:
        raise ProcedureError(f"{path}: {e}") from None


# --------------------------------------------------------------------------------------
# the model, in a form that travels (to a Ray worker)


def _torch_bytes(obj) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _physics_spec(p: Physics) -> dict:
    return {"physics": p.for_localization().to_json(), "array": array_to_dict(p.array),
            "magnet": magnet_to_dict(p.magnet)}


def _physics_from_spec(d: dict) -> Physics:
    return Physics.from_json(d["physics"], array_from_dict(d["array"]), magnet_from_dict(d["magnet"]))


def model_spec(model) -> dict:
    """A picklable description of a PIRNetModel or Physics that :func:`model_from_spec`
    rebuilds to the same numbers (its weights, scaling, base, dtype), with a fingerprint."""
    if isinstance(model, Physics):
        spec = {"kind": "physics", **_physics_spec(model)}
        blob = json.dumps(spec, sort_keys=True).encode()
    elif isinstance(model, PIRNetModel):
        net = model.net
        cfg = getattr(net, "cfg", None)
        if cfg is None:
            raise LUTError("this PIRNet model's network carries no configuration; build from its checkpoint")
        state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        base = model.base
        if isinstance(base, DipoleModel):
            base_spec = None
        elif isinstance(base, Physics):
            base_spec = _physics_spec(base)
        else:
            raise LUTError(f"a PIRNet model over a {type(base).__name__} base cannot be sent to workers")
        spec = {"kind": "pirnet", "array": array_to_dict(model.array), "moment": float(model.moment),
                "net_config": cfg.to_dict(), "scaling": model.scaling.to_dict(),
                "dtype": str(model.dtype).replace("torch.", ""), "base": base_spec,
                "state": _torch_bytes(state)}
        blob = json.dumps({k: v for k, v in spec.items() if k != "state"}, sort_keys=True).encode() + spec["state"]
    else:
        raise LUTError(f"cannot build a table of a {type(model).__name__}: give a PIRNet model or a physics")
    spec["fingerprint"] = hashlib.sha256(blob).hexdigest()
    return spec


def model_from_spec(spec: dict):
    if spec["kind"] == "physics":
        return _physics_from_spec(spec)
    import torch

    from pirnet.network import NetConfig, build
    from pirnet.training import Scaling

    net = build(NetConfig.from_dict(spec["net_config"]), "pirnet")
    net.load_state_dict(torch.load(io.BytesIO(spec["state"]), map_location="cpu", weights_only=True))
    base = None if spec["base"] is None else _physics_from_spec(spec["base"])
    return PIRNetModel(array_from_dict(spec["array"]), spec["moment"], net.eval(),
                       Scaling.from_dict(spec["scaling"]), base=base, dtype=getattr(torch, spec["dtype"]))


@dataclass
class Source:
    """What a table is built from: the model, its travelling spec, and provenance."""

    model: Any
    spec: dict
    kind: str  # "pirnet" or "physics"
    array: SensorArray
    magnet: MagnetSpec | None
    model_path: str = ""
    model_sha256: str = ""
    physics_path: str = ""
    physics_sha256: str = ""
    notes: list[str] = field(default_factory=list)
    # the diagnosed physics *with* its registration effects (magnet offset, magnetic axis),
    # stored in the table so that a query's poses are scored as the model was fitted
    registration: dict | None = None
    array_id: str = ""  # the array the model was fitted on, when its data named one
    workspace: Any = None  # pirnet.workspace.Workspace of a checkpoint (None: a physics has none)

    @property
    def base_label(self) -> str:
        if self.kind == "physics":
            return "the diagnosed physics"
        return "PIRNet on " + ("the diagnosed physics" if isinstance(self.model.base, Physics) else "the point dipole")


def physics_from_file(path: str | os.PathLike, array: SensorArray | None = None,
                      magnet: MagnetSpec | None = None):
    """A physics.json as the model of a table: for the array and magnet given, or (alone) for
    the sensors and magnet its fingerprint records. Returns the :class:`PhysicsTransfer`."""
    from calib.diagnosis.files import fingerprint_parts, read_physics, read_physics_document

    if array is None or magnet is None:
        array, magnet = fingerprint_parts(read_physics_document(path), path)
    return read_physics(path, array, magnet)


def resolve_source(model=None, physics=None, *, dtype: str = "float32") -> Source:
    """The model of a table from a checkpoint path (or PIRNetModel) and/or a physics.json path
    (or Physics). A checkpoint fine-tuned on a diagnosis carries its physics as its base; a
    ``physics`` given with it must be that one. ``physics`` alone: the diagnosed physics itself.
    A checkpoint is run with a ``dtype`` network (float32: ΔB rounded to ~1e-7 of itself)."""
    import torch

    if isinstance(model, Physics) and physics is None:  # a physics object given as the model
        model, physics = None, model
    if model is None and physics is None:
        raise LUTError("give a model (--model), a physics (--physics) or both")
    if model is None:
        if isinstance(physics, Physics):
            phys = physics.for_localization()
            return Source(phys, model_spec(phys), "physics", phys.array, phys.magnet)
        tr = physics_from_file(physics)
        phys = tr.physics.for_localization()
        return Source(phys, model_spec(phys), "physics", phys.array, phys.magnet, physics_path=str(physics),
                      physics_sha256=sha256_file(physics), notes=list(tr.notes), registration=tr.physics.to_json())
    if isinstance(model, PIRNetModel):
        if physics is not None:
            raise LUTError("a PIRNet model object carries its base already; give physics only with a checkpoint path")
        return Source(model, model_spec(model), "pirnet", model.array, None)
    ck = load_checkpoint(model)
    if ck.kind != "pirnet":
        raise CheckpointError(f"{model}: a {ck.kind} model is not a forward model; the table needs a PIRNet")
    if getattr(ck, "shared_prior", None) is not None:
        raise CheckpointError(f"{model}: a shared prior for a range of magnets; fine-tune it for one magnet "
                              "(calib finetune) and build that checkpoint's table")
    notes: list[str] = []
    kw = {"dtype": getattr(torch, dtype)}
    ph_path = ph_sha = ""
    if physics is not None:
        stored = ck.meta.get("physics")
        if not stored:
            raise LUTError(f"{model} was fine-tuned on the point dipole (it stores no physics); --physics {physics} "
                           "would add its correction to another base: leave --physics out")
        tr = physics_from_file(physics, ck.array, ck.magnet)
        given = tr.physics.for_localization()
        ref = Physics.from_json(stored, ck.array, ck.magnet).for_localization()
        same = set(given.params) == set(ref.params) and all(
            np.allclose(given.params[k], ref.params[k], rtol=1e-9, atol=0.0) for k in ref.params)
        if not same:
            raise LUTError(f"{physics} is not the physics {model} was fine-tuned on ({', '.join(ref.effects) or 'none'}); "
                           "leave --physics out to use the checkpoint's own")
        notes += tr.notes
        ph_path, ph_sha = str(physics), sha256_file(physics)
    pm = PIRNetModel.from_checkpoint(ck, **kw)
    return Source(pm, model_spec(pm), "pirnet", ck.array, ck.magnet, model_path=str(model),
                  model_sha256=sha256_file(model), physics_path=ph_path, physics_sha256=ph_sha, notes=notes,
                  registration=ck.meta.get("physics") or None, array_id=ck.meta.get("array_id") or "",
                  workspace=ck.workspace)


# --------------------------------------------------------------------------------------
# the table file


def partial_path(out: str | os.PathLike) -> Path:
    """Where an unfinished build of ``out`` lives (resumable with ``--resume``)."""
    return Path(f"{os.fspath(out)}.partial")


def _now() -> str:
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _identity(grid: LUTGrid, src: Source, clip_T: float | None, options: lm.LMOptions, batch: int) -> dict:
    """The attributes a resumed build must match (everything an entry depends on, the network
    batch included: a float32 network's rounding can depend on its batch size)."""
    return {"grid": grid.to_json(), "model_fingerprint": src.spec["fingerprint"], "batch": int(batch),
            "clip_T": -1.0 if clip_T is None else float(clip_T),
            "lm_options": json.dumps({k: getattr(options, k) for k in options.__dataclass_fields__},
                                     sort_keys=True, default=str)}


def _table_attrs(grid: LUTGrid, src: Source, identity: dict, grid_file: str) -> dict:
    return {"schema": SCHEMA, "complete": False, **identity, "grid_file": grid_file, "model_kind": src.kind,
            "base": src.base_label, "model_path": src.model_path, "model_sha256": src.model_sha256,
            "physics_path": src.physics_path, "physics_sha256": src.physics_sha256,
            "array": json.dumps(array_to_dict(src.array)), "array_id": src.array_id,
            "magnet": json.dumps(None if src.magnet is None else magnet_to_dict(src.magnet)),
            "moment_Am2": float(src.model.moment), "software": json.dumps(software_versions()),
            "registration_physics": json.dumps(src.registration) if src.registration else "",
            "build_started": _now(), "build_seconds": 0.0, "entries_distinct": grid.distinct_entries(),
            "shard": "one (z, x): every y and axis of one x at one height"}


def create_table_file(path: str | os.PathLike, grid: LUTGrid, attrs: dict, *, overwrite: bool = True) -> None:
    """An empty table file (every entry 'not computed', no shard done), made atomically: the
    three table datasets contiguous and allocated now, so that each sits at a fixed offset
    (memory-mappable) and a shard's slab is written in place."""
    import h5py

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


def _open_partial(path: Path, identity: dict):
    import h5py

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


# --------------------------------------------------------------------------------------
# executors


def _inprocess(model, grid: LUTGrid, todo: list[int], batch, clip_T) -> Iterator[ShardResult]:
    for s in todo:
        yield compute_shard(model, grid, s, batch=batch, clip_T=clip_T)


_WORKER_MODELS: dict[str, Any] = {}


def _ray_shard(spec: dict, grid_json: str, shard: int, batch, clip_T) -> ShardResult:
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


def _ray_connect(ray, address: str) -> bool:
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


def _ray(spec: dict, grid: LUTGrid, todo: list[int], batch, clip_T, address: str) -> Iterator[ShardResult]:
    ray = import_ray()
    started = _ray_connect(ray, address)
    pending: dict = {}
    try:
        task = ray.remote(num_cpus=1)(_ray_shard)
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
              clip: bool = True, make_folder: bool = False) -> LUTBuild:
    """Build (or with ``resume`` continue) the table of ``model`` (checkpoint path or
    PIRNetModel) and/or ``physics`` (physics.json path or Physics) on ``grid`` (a grid file
    or LUTGrid) into ``out``. ``ray``: None (shards in this process), "auto" (attach to or
    start a local Ray) or a cluster address. ``progress(done, total)`` in entries after each
    shard; an exception it raises (KeyboardInterrupt) stops the build, leaving
    ``<out>.partial``. ``batch``: poses per model call (default :data:`pirnet.lut.DEFAULT_BATCH`;
    a resume must use the batch the build started with). ``clip``:
    readings at or above the array's full scale (× SATURATION_MARGIN) are left out of the
    fit, as the runtime does. Existing ``out`` refused unless ``overwrite``, before any work;
    ``make_folder``: a missing folder of ``out`` is made once the inputs are checked."""
    out = Path(out)
    if not (make_folder and not out.parent.is_dir()):
        check_output(out, overwrite=overwrite, option="--out")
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
    ident = _identity(g, src, clip_T, BUILD_OPTIONS, batch)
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
        create_table_file(part, g, _table_attrs(g, src, ident, grid_file), overwrite=True)
    t0 = time.perf_counter()
    f = _open_partial(part, ident)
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
        it = (_inprocess(src.model, g, todo, batch, clip_T) if ray is None
              else _ray(src.spec, g, todo, batch, clip_T, ray))
        dsets = {k: f[k] for k in DSETS}
        for res in it:
            iz, ix = g.shard_index(res.shard)
            dsets["dp"][iz, ix] = res.dp
            dsets["q"][iz, ix] = res.q
            dsets["status"][iz, ix] = res.status
            f.flush()  # the slab is on disk before its shard is marked done
            f["shard_done"][res.shard] = 1
            f.attrs["build_seconds"] = float(f.attrs["build_seconds"]) + res.seconds
            f.flush()
            computed += 1
            entries += distinct_per
            if progress is not None:
                progress((resumed + computed) * per, total)
        status = f["status"][...]
        if (status == STATUS_NOT_COMPUTED).any():  # pragma: no cover - every shard was marked done
            raise LUTError(f"{part}: shards marked done hold entries never computed; pass --overwrite")
        bad = int((status != STATUS_OK).sum())
        f.attrs["complete"] = True
        f.attrs["build_finished"] = _now()
        f.attrs["executor"] = "in-process" if ray is None else f"ray ({ray})"
        f.attrs["entries_not_converged"] = bad
    finally:
        f.close()
    publish(part, out, overwrite=overwrite)
    return LUTBuild(out, g, "in-process" if ray is None else f"ray ({ray})", g.n_shards, computed, resumed,
                    entries, time.perf_counter() - t0, bad, src, notes)


# --------------------------------------------------------------------------------------
# the benchmark


def perturbed_pirnet(array: SensorArray, magnet: MagnetSpec, *, rel: float = 0.03, seed: int = 0,
                     small: bool = False, dtype: str = "float32") -> PIRNetModel:
    """A PIRNetModel whose head is random (not zero), scaled so that ΔB's RMS is ``rel`` of the
    dipole field's over the paper's workspace: a stand-in for a fine-tuned model."""
    import torch

    from pirnet.dipole import dipole_field
    from pirnet.network import NetConfig, PIRNet
    from pirnet.training import Scaling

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
      thread and with one per core (interleaved, best of two passes), and on a local Ray (same
      shards; tables compared), and the extrapolated paper-grid build times; float32 rounding
      of Δp against Δp;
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
        threads0 = torch.get_num_threads()
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n_dist = paper.distinct_entries() // paper.n_shards * len(sub)
        per_thread: dict[int, float] = {}
        tables: dict[int, list[ShardResult]] = {}
        try:
            for _ in range(2):
                for th in sorted({1, cores}):
                    torch.set_num_threads(th)
                    t0 = time.perf_counter()
                    tables[th] = [compute_shard(model, paper, s, clip_T=clip_T) for s in sub]
                    per_thread[th] = min(per_thread.get(th, math.inf), time.perf_counter() - t0)
        finally:
            torch.set_num_threads(threads0)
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
        if ray:
            try:
                rmod = import_ray()
            except LUTError as err:
                build["ray"] = str(err)
            else:
                spec = model_spec(model)
                t0 = time.perf_counter()
                started = _ray_connect(rmod, "auto")
                build["ray_init_s"] = time.perf_counter() - t0
                try:
                    n_cpu = int(rmod.cluster_resources().get("CPU", 1))
                    t0 = time.perf_counter()  # start the workers and build the model in each
                    list(_ray(spec, paper, [paper.n_shards - 1] * n_cpu, 64, clip_T, "auto"))
                    build["ray_worker_start_s"] = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    rays = sorted(_ray(spec, paper, sub, DEFAULT_BATCH, clip_T, "auto"), key=lambda r: r.shard)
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
        Tw = LookupTable.load(warm)
        for inverse in (False, True):
            Tw.correct(qp[0], inverse=inverse)
            Tw.correct(qp[:64], inverse=inverse)
        del Tw
        path = tmp / "paper-synthetic.h5"
        t0 = time.perf_counter()
        _synthetic_table(path, paper, seed)
        write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        T = LookupTable.load(path)
        t_mmap = time.perf_counter() - t0
        t0 = time.perf_counter()
        T.correct(qp)  # the first queries touch the pages they need
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        Tm = LookupTable.load(path, mmap=False)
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
            T = LookupTable.load(out)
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

