"""`calib pretrain`: the simulation corpus (paper §III-C1) and PIRNet's pretraining on it.

Corpus poses (:func:`corpus_poses`): a dense grid of 9 × 9 lateral positions over
x, y ∈ [−80, 80] mm (20 mm steps), 5 heights over z ∈ [60, 140] mm (20 mm steps), and at each
position the same 144 magnet axes (a Fibonacci set, equal-area over the whole sphere):
9 · 9 · 5 · 144 = 58 320 samples, the paper's count. The paper gives the count and the box,
not the layout; this one has the plan's lateral extent and the same axis density at every
position.

Two corpora, both computed through :mod:`pirnet.dipole` only:

* ``plain`` (the paper's): ``B_real = B_sim + n``, n Gaussian with the σ of *one reading*
  (fine-tuning pairs single readings with their configuration's pose, so this is the noise
  its targets carry): the bench's ``sensor_noise`` combined with the ADC's quantisation
  (LSB/√12), or, with ``--like DATASET``, the pooled within-burst σ of that dataset.
* ``randomized`` (domain randomisation): the corpus is dealt out in blocks, each block
  from its own randomly drawn plant truth (:class:`calib.sim.plant.Plant`, ``n_plants`` draws)
  with random effect sizes — each effect's size is its reference size (the bench's, or the
  catalog's defaults) times a factor drawn uniformly in [0.25, 1.75]. Only effects that
  survive background subtraction and are static are drawn: sensor gain, misalignment and
  placement, array pose, moment scale, magnetisation tilt, magnet offset. Offsets and the
  background field are removed by the background capture; temperature drift and moving
  iron are not static; the ferromagnetic bracket is a property of one bench, not of benches
  in general; the ring's finite size changes the field by no more than the noise at these
  distances (``calib bench effects``: "only finite_size" = "noise + ADC only"). The
  reading of a plant is its own noise-free reading with those effects
  (:meth:`Plant.readings_at`, batched over the block's poses):
  ``gain ⊙ R_trueᵀ · B_dipole(true magnet pose, true sensor positions, M · moment_factor)``.

* ``inventory`` (the shared prior, for every magnet of the array): the randomized corpus
  with a random *magnet* per block as well — rings and cylinders drawn over a
  :class:`pirnet.scaling.MagnetRange` (default: Ø3–15 mm, length 2–15 mm, inner/outer
  diameter 0–0.7, grades N35–N52, moment 0.02–1.5 A·m²; :func:`random_magnet`) — and the
  magnet's finite-size field (``finite_size`` on: magpylib, :mod:`pirnet.finite_magnet`) in
  every reading. B_sim is the point dipole of that magnet's nominal moment; the network reads
  the magnet's descriptor besides the pose (``NetConfig.n_descriptor``), so the finite-size
  part of the residual — up to ~1 % of the field at 60 mm for a Ø15 × 5 mm disc, 30× the
  noise, and ≪ the noise for the paper's ring — is a function of its inputs it can learn.
  ``inventory-plain``: the same with the finite-size field and the noise only. The
  checkpoint is a shared prior: :func:`pirnet.pirnet_model.check_compatible` accepts any
  magnet of the range, and a fine-tuning from it belongs to the dataset's magnet.

Note what the randomized corpus can and cannot teach: the network's inputs (B_sim and the
pose) do not depend on which plant made the reading, so the best it can learn is the
*mean* residual over plants — close to zero for zero-mean effects (gains, misalignments,
placement), a slight shrink of the field for the tilt (cos 5.5° ≈ 0.995). Whether its
features are a better starting point for fine-tuning than the plain corpus' is measured by
``calib study few-shot``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from calib.config.plan import fibonacci_directions
from calib.config.sim import EFFECTS, EffectConfig
from calib.data.files import atomic_path, sha256_file
from calib.errors import UserError
from calib.learning.checkpoint import save_checkpoint
from calib.sim.plant import Plant
from pirnet.dipole import dipole_field
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import VARIANTS, NetConfig, PIRNet, require_grid
from pirnet.pirnet_model import magnet_to_dict
from pirnet.scaling import MagnetRange, Scaling, kernel_fields
from pirnet.training import TrainConfig, TrainLog, field_set, fit_pirnet
from pirnet.workspace import Workspace

#: the corpus grid's counts; its box is the source's workspace (the paper's by default)
CORPUS_COUNTS = {"n_xy": 9, "n_z": 5, "n_axes": 144}
CORPUS_GRID = dict(CORPUS_COUNTS, x_m=Workspace().x_m, z_m=Workspace().z_m)  # the paper's
RANDOMIZED_EFFECTS = ("sensor_gain", "sensor_misalignment", "sensor_position", "array_pose",
                      "moment_scale", "magnetization_tilt", "magnet_offset")
SIZE_FACTOR = (0.25, 1.75)
CORPORA = ("plain", "randomized", "inventory", "inventory-plain")
INVENTORY_CORPORA = ("inventory", "inventory-plain")
#: grades an inventory magnet is drawn from (remanence 1.19–1.45 T, pirnet.geometry)
INVENTORY_GRADES = ("N35", "N38", "N40", "N42", "N45", "N48", "N50", "N52")


@dataclass
class Source:
    """What the corpus is made for: the array, the magnet, the noise, the effect sizes."""

    array: SensorArray
    magnet: MagnetSpec
    noise_T: float
    effects: EffectConfig = field(default_factory=EffectConfig)
    name: str = ""
    sha256: str | None = None  # of the bench config or dataset file it came from
    workspace: Workspace = field(default_factory=Workspace)  # the corpus' box and the scaling's
    noise_assumed: bool = False  # ``noise_T`` is a default, neither measured nor declared


def reading_sigma(effects: EffectConfig, lsb_T: float | None) -> float:
    """σ of one reading: white sensor noise ⊕ quantisation (LSB/√12)."""
    s = effects["sensor_noise"]["sigma_T"] if effects.on("sensor_noise") else 0.0
    q = (lsb_T or 0.0) / math.sqrt(12.0) if effects.on("adc") else 0.0
    return float(math.hypot(s, q))


def source_from_bench(path) -> Source:
    from calib.config.bench import load_bench

    cfg = load_bench(path)
    effects = cfg.sim.effects if cfg.sim is not None else EffectConfig()
    noise = reading_sigma(effects, cfg.array.lsb_T)
    assumed = noise == 0.0
    if assumed:
        noise = EFFECTS["sensor_noise"]["sigma_T"]
    return Source(cfg.array, cfg.magnet, noise, effects, f"bench {cfg.name} ({path})", sha256_file(path),
                  noise_assumed=assumed)


def source_from_dataset(*paths) -> Source:
    """The array, magnet, noise and workspace of one or several runs of one bench: the array
    (its survey) and magnet of the first; the σ of one reading pooled over every run that has
    bursts to measure it from (else the sensor's nominal σ, *assumed*); the workspace the box
    of every run's poses with a margin (:meth:`Workspace.from_poses`)."""
    from calib.data.dataset import read_dataset
    from calib.data.frames import prepare_readings

    if not paths:
        raise ValueError("source_from_dataset needs at least one dataset")
    dss = [read_dataset(str(p)) for p in paths]
    sig = [s for s in (prepare_readings(ds).sigma_T for ds in dss) if s is not None]
    measured = bool(sig)
    noise = (float(np.sqrt(np.mean(np.concatenate([np.ravel(s) for s in sig]) ** 2))) if measured
             else EFFECTS["sensor_noise"]["sigma_T"])
    names = ", ".join(str(p) for p in paths)
    ws = Workspace.from_poses(np.concatenate([ds.pose for ds in dss]), source=f"the poses of {names}")
    sha = sha256_file(paths[0]) if len(paths) == 1 else None
    return Source(dss[0].array, dss[0].magnet, noise, EffectConfig(), f"like dataset {names}", sha, ws, not measured)


def check_request(*, bench, like, corpus: str, variant: str, epochs: int | None) -> None:
    """``calib pretrain``'s options against each other, the corpora and the networks there are."""
    if bench is not None and like is not None:
        raise UserError("give either --bench or --like, not both")
    if corpus not in CORPORA:
        raise UserError(f"--corpus must be one of {', '.join(CORPORA)}, got {corpus!r}")
    if variant not in VARIANTS:
        raise UserError(f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    if epochs is not None and epochs < 1:
        raise UserError("--epochs must be at least 1")


def corpus_source(bench, like: Sequence | None, workspace: Workspace | None = None) -> Source:
    """What a corpus is for: the runs ``like`` (:func:`source_from_dataset`), else ``bench``
    (default: the simulated bench); ``workspace`` replaces theirs."""
    from calib.config.bench import DEFAULT_BENCH

    src = source_from_dataset(*like) if like else source_from_bench(bench or DEFAULT_BENCH)
    return src if workspace is None else replace(src, workspace=workspace)


def corpus_poses(n_xy: int = 9, n_z: int = 5, n_axes: int = 144, x_m=(-0.08, 0.08),
                 z_m=(0.06, 0.14), y_m=None) -> np.ndarray:
    """(n_xy² · n_z · n_axes, 6) poses: every grid position with every axis (``y_m``
    default: ``x_m``)."""
    xs = np.linspace(*x_m, n_xy)
    ys = np.linspace(*(x_m if y_m is None else y_m), n_xy)
    zs = np.linspace(*z_m, n_z)
    gx, gy, gz = np.meshgrid(xs, ys, zs, indexing="ij")
    pos = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    axes = fibonacci_directions(n_axes)
    P = np.repeat(pos, n_axes, axis=0)
    U = np.tile(axes, (pos.shape[0], 1))
    return np.concatenate([P, U], axis=1)


def dipole_sim(array: SensorArray, magnet: MagnetSpec, poses: np.ndarray) -> np.ndarray:
    return dipole_field(poses, array.positions, magnet.nominal_moment_Am2, array.rotations)


def random_effects(source: Source, rng: np.random.Generator, effects=RANDOMIZED_EFFECTS) -> EffectConfig:
    """``effects`` (default :data:`RANDOMIZED_EFFECTS`), each at its reference size (the
    source's) × U(0.25, 1.75)."""
    params = {}
    for name in effects:
        f = rng.uniform(*SIZE_FACTOR)
        params[name] = {k: (v * f if isinstance(v, float) else v)
                        for k, v in source.effects[name].items()}
    return EffectConfig(set(effects), params)


def random_plant(source: Source, rng: np.random.Generator, seed: int, magnet: MagnetSpec | None = None,
                 effects=RANDOMIZED_EFFECTS) -> Plant:
    """A plant truth drawn from ``seed`` with :func:`random_effects`, for ``magnet`` (default
    the source's)."""
    return Plant(source.array, magnet or source.magnet, random_effects(source, rng, effects), seed=seed)


def random_magnet(rng: np.random.Generator, magnet_range: MagnetRange | None = None,
                  max_draws: int = 10_000) -> MagnetSpec:
    """One magnet of ``magnet_range`` (default :class:`MagnetRange`): a cylinder or a ring
    (even odds, where the range has both), outer diameter, length and inner/outer ratio
    uniform over the range, a grade of :data:`INVENTORY_GRADES`; drawn again until its
    moment is inside the range too."""
    r = magnet_range or MagnetRange()
    shapes = [s for s in ("cylinder", "ring") if s in r.shapes]
    if "cylinder" in shapes and r.inner_ratio[0] > 0:
        shapes.remove("cylinder")
    if not shapes:
        raise ValueError(f"no ring or cylinder in the range ({r.describe()})")
    for _ in range(max_draws):
        shape = shapes[int(rng.integers(len(shapes)))]
        D = float(rng.uniform(*r.outer_diameter_m))
        L = float(rng.uniform(*r.length_m))
        rho = 0.0 if shape == "cylinder" else float(rng.uniform(max(r.inner_ratio[0], 0.05), r.inner_ratio[1]))
        grade = INVENTORY_GRADES[int(rng.integers(len(INVENTORY_GRADES)))]
        m = MagnetSpec(shape, D, rho * D, L, grade=grade)
        if not r.outside(m):
            return m
    raise ValueError(f"no magnet of {r.describe()} drawn in {max_draws} tries")


def magnet_label(m: MagnetSpec) -> str:
    """``ring-N45-10x5x10`` (outer × inner × length, mm)."""
    return (f"{m.shape}-{m.grade or 'custom'}-{m.outer_diameter_m * 1e3:.3g}x{m.inner_diameter_m * 1e3:.3g}"
            f"x{m.length_m * m.count * 1e3:.3g}")


@dataclass
class Corpus:
    pose: np.ndarray  # (M, 6)
    B_sim: np.ndarray  # (M, N, 3)
    B_real: np.ndarray  # (M, N, 3)
    kind: str
    noise_T: float
    plant_id: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    # inventory corpus: the magnets drawn (one per plant), and per sample its moment and descriptor
    magnets: list[MagnetSpec] = field(default_factory=list)
    moment: np.ndarray | None = None  # (M,) A·m²
    descriptor: np.ndarray | None = None  # (M, n) MagnetRange.descriptor
    magnet_range: MagnetRange | None = None
    magnet_id: np.ndarray | None = None  # (M,) index into ``magnets``


def make_corpus(source: Source, kind: str = "plain", *, seed: int = 0, size: int | None = None,
                n_plants: int = 72, magnet_range: MagnetRange | None = None,
                magnets: Sequence[MagnetSpec] | None = None, n_magnets: int = 72) -> Corpus:
    """The corpus for ``source`` (all 58 320 grid samples, or a random ``size`` of them).

    ``randomized``: ``n_plants`` plant truths, each serving 1/n_plants of the samples.
    ``inventory``: ``n_plants`` plant truths (the randomized corpus' effects) *crossed* with
    ``n_magnets`` magnets of ``magnet_range`` (default :class:`MagnetRange`): every sample
    draws its plant truth and its magnet independently, so the magnet descriptor the network
    reads says nothing about which plant made the reading (with one plant per magnet it would
    name the plant, and the network would learn each plant's gains and tilt as a function of
    the magnet's size). The magnets are drawn (:func:`random_magnet`), or ``magnets`` (a lab's
    own inventory, each inside the range). Every reading has the magnet's finite-size field.
    ``inventory-plain``: the same magnets with the finite-size field and the noise only (the
    plain corpus' domain)."""
    if kind not in CORPORA:
        raise ValueError(f"corpus must be one of {CORPORA}, got {kind!r}")
    inventory = kind in INVENTORY_CORPORA
    if not inventory and (magnets is not None or magnet_range is not None):
        raise ValueError(f"magnets and magnet_range are for the inventory corpus, not {kind!r}")
    require_grid(source.array)
    mr = (magnet_range or MagnetRange()) if inventory else None
    given = list(magnets or [])
    for m in given:
        why = mr.outside(m)
        if why:
            raise ValueError(f"magnet {magnet_label(m)} is outside the prior's range ({'; '.join(why)})")
    rng = np.random.default_rng([seed, 11])
    ws = source.workspace
    grid = dict(CORPUS_COUNTS, x_m=ws.x_m, y_m=ws.y_m, z_m=ws.z_m)
    poses = corpus_poses(**grid)
    n_full = poses.shape[0]
    if size is not None and size < n_full:
        poses = poses[np.sort(rng.choice(n_full, size=size, replace=False))]
    M = poses.shape[0]
    info = {"kind": kind, "grid": dict(grid, n_full=n_full), "n_samples": int(M),
            "noise_T": source.noise_T, "noise_assumed": source.noise_assumed, "seed": seed,
            "source": source.name, "source_sha256": source.sha256, "workspace": ws.to_dict()}
    if kind == "plain":
        B_sim = dipole_sim(source.array, source.magnet, poses)
        B_real = B_sim + rng.normal(scale=source.noise_T, size=B_sim.shape)
        return Corpus(poses, B_sim, B_real, kind, source.noise_T, None, info)
    n_plants = max(1, min(n_plants, M))
    plant_id = rng.permutation(np.arange(M) % n_plants)
    B_sim = np.empty((M, source.array.n, 3))
    clean = np.empty_like(B_sim)
    if kind == "randomized":
        for k in range(n_plants):
            sel = np.flatnonzero(plant_id == k)
            plant = random_plant(source, rng, seed=int(rng.integers(2**31)))
            B_sim[sel] = dipole_sim(source.array, source.magnet, poses[sel])
            clean[sel] = plant.readings_at(poses[sel])
        info.update({"n_plants": n_plants, "effects": list(RANDOMIZED_EFFECTS), "size_factor": list(SIZE_FACTOR)})
        B_real = clean + rng.normal(scale=source.noise_T, size=B_sim.shape)
        return Corpus(poses, B_sim, B_real, kind, source.noise_T, plant_id, info)
    # inventory: plant truths × magnets, drawn independently per sample
    effects = RANDOMIZED_EFFECTS if kind == "inventory" else ()
    truths = []  # (effect sizes, seed) of each plant: the same hidden truth whatever the magnet
    for _ in range(n_plants):
        s_k = int(rng.integers(2**31))
        truths.append((random_effects(source, rng, effects), s_k))
    drawn = given if given else [random_magnet(rng, mr) for _ in range(max(1, n_magnets))]
    magnet_id = rng.permutation(np.arange(M) % len(drawn))
    moment = np.array([m.nominal_moment_Am2 for m in drawn])[magnet_id]
    desc = np.array([mr.descriptor(m) for m in drawn])[magnet_id]
    for i, magnet in enumerate(drawn):
        sel_i = magnet_id == i
        if not sel_i.any():
            continue
        B_sim[sel_i] = dipole_sim(source.array, magnet, poses[sel_i])
        for k in np.unique(plant_id[sel_i]):
            sel = np.flatnonzero(sel_i & (plant_id == k))
            eff, s_k = truths[k]
            eff = EffectConfig(set(eff.enabled) | {"finite_size"}, eff.params)
            clean[sel] = Plant(source.array, magnet, eff, seed=s_k).readings_at(poses[sel])
    info.update({"n_plants": n_plants, "n_magnets": len(drawn), "effects": list(effects) + ["finite_size"],
                 "size_factor": list(SIZE_FACTOR), "magnet_range": mr.to_dict(), "covers": mr.describe(),
                 "magnets_given": bool(given),
                 "magnets": [dict(magnet_to_dict(m), label=magnet_label(m)) for m in drawn]})
    B_real = clean + rng.normal(scale=source.noise_T, size=B_sim.shape)
    return Corpus(poses, B_sim, B_real, kind, source.noise_T, plant_id, info, list(drawn), moment, desc, mr,
                  magnet_id)


def default_scaling(source: Source) -> Scaling:
    """The network's scaling for ``source``: positions mapped from its workspace to [−1, 1]."""
    ws = source.workspace
    return Scaling(grid_shape=require_grid(source.array), pos_center_m=ws.center_m,
                   pos_half_range_m=ws.half_range_m, noise_T=float(source.noise_T))


PRETRAIN_DEFAULTS = TrainConfig(epochs=6, batch_size=512, lr=2e-3, lambda_pdiv=0.1, patience=3,
                                max_time_s=540.0)


@dataclass
class Pretrained:
    net: PIRNet
    net_config: NetConfig
    scaling: Scaling
    log: TrainLog
    corpus_info: dict
    train_config: TrainConfig
    seconds: float


def pretrain(source: Source, *, corpus: str = "plain", variant: str = "full", epochs: int | None = None,
             seed: int = 0, corpus_size: int | None = None, train: TrainConfig | None = None,
             net_config: NetConfig | None = None, kernel_channels: bool = True, progress=None,
             status=None, magnet_range: MagnetRange | None = None, n_plants: int = 72,
             magnets: Sequence[MagnetSpec] | None = None, n_magnets: int = 72, max_time_s: float | None = None) -> Pretrained:
    """Build the corpus and train PIRNet on it (90 % of the samples; early stopping on 10 %).

    ``corpus="inventory"`` (or ``"inventory-plain"``): a shared prior over ``magnet_range`` (default
    :class:`MagnetRange`), ``n_plants`` plant truths crossed with ``n_magnets`` random magnets
    (or ``magnets``, see :func:`make_corpus`); the network gets the magnet descriptor (``NetConfig.n_descriptor``).
    ``max_time_s``: the training's wall-clock budget (default the train config's, 540 s)."""
    t0 = time.perf_counter()
    if status:
        status("building the corpus")
    inv = ({"magnet_range": magnet_range, "magnets": magnets, "n_magnets": n_magnets}
           if corpus in INVENTORY_CORPORA else {})
    cp = make_corpus(source, corpus, seed=seed, size=corpus_size, n_plants=n_plants, **inv)
    scaling = default_scaling(source)
    if cp.magnet_range is not None:
        scaling = replace(scaling, magnet_range=cp.magnet_range)
    cfg = net_config or NetConfig(grid_shape=scaling.grid_shape, variant=variant,
                                  kernel_channels=kernel_channels, n_descriptor=scaling.n_descriptor)
    if cfg.n_descriptor != scaling.n_descriptor:
        raise ValueError(f"a network of {cfg.n_descriptor} descriptor inputs for the {corpus} corpus "
                         f"({scaling.n_descriptor})")
    tc = train or PRETRAIN_DEFAULTS
    tc = replace(tc, seed=seed, epochs=epochs if epochs is not None else tc.epochs,
                 lambda_pdiv=0.0 if cfg.variant == "no-pdiv" else tc.lambda_pdiv,
                 max_time_s=max_time_s if max_time_s is not None else tc.max_time_s)
    rng = np.random.default_rng([seed, 12])
    M = cp.pose.shape[0]
    perm = rng.permutation(M)
    n_val = max(1, M // 10)
    val, tr = perm[:n_val], perm[n_val:]
    moment = cp.moment if cp.moment is not None else source.magnet.nominal_moment_Am2
    K = (kernel_fields(cp.pose, source.array.positions, moment, source.array.rotations)
         if cfg.kernel_channels else None)
    D = cp.descriptor
    train_set = field_set(scaling, cp.pose[tr], cp.B_sim[tr], cp.B_real[tr],
                          kernel=None if K is None else K[tr], descriptor=None if D is None else D[tr])
    val_set = field_set(scaling, cp.pose[val], cp.B_sim[val], cp.B_real[val],
                        kernel=None if K is None else K[val], descriptor=None if D is None else D[val])
    torch.manual_seed(seed)
    net = PIRNet(cfg)
    if status:
        status(f"training on {len(train_set)} samples")
    log = fit_pirnet(net, scaling, train_set, val_set, tc, pitch_m=source.array.pitch_m,
                     rotations=source.array.rotations, progress=progress)
    info = dict(cp.info, n_train=int(tr.size), n_val=int(n_val))
    return Pretrained(net, cfg, scaling, log, info, tc, time.perf_counter() - t0)


def save_pretrained(out, source: Source, pre: Pretrained) -> str:
    """Write the checkpoint atomically (its folder is made if needed); returns its path."""
    meta = {"stage": "pretrained", "variant": pre.net_config.variant, "corpus": pre.corpus_info,
            "workspace": source.workspace.to_dict(),
            "train_config": pre.train_config.to_dict(), "train_log": pre.log.to_dict(),
            "seconds": pre.seconds, "data_sha256": source.sha256}
    out = os.fspath(out)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with atomic_path(out) as tmp:
        save_checkpoint(tmp, pre.net, kind="pirnet", net_config=pre.net_config, scaling=pre.scaling,
                        array=source.array, magnet=source.magnet, meta=meta)
    return out
