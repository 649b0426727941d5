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
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from pirnet.dipole import dipole_field
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import NetConfig, PIRNet, require_grid
from pirnet.pirnet_model import save_checkpoint
from pirnet.training import Scaling, TrainConfig, TrainLog, field_set, fit_pirnet, kernel_fields

from calib.data.files import atomic_path, sha256_file
from calib.sim.plant import EFFECTS, EffectConfig, Plant
from calib.config.plan import fibonacci_directions

CORPUS_GRID = {"n_xy": 9, "n_z": 5, "n_axes": 144, "x_m": (-0.08, 0.08), "z_m": (0.06, 0.14)}
RANDOMIZED_EFFECTS = ("sensor_gain", "sensor_misalignment", "sensor_position", "array_pose",
                      "moment_scale", "magnetization_tilt", "magnet_offset")
SIZE_FACTOR = (0.25, 1.75)
CORPORA = ("plain", "randomized")


@dataclass
class Source:
    """What the corpus is made for: the array, the magnet, the noise, the effect sizes."""

    array: SensorArray
    magnet: MagnetSpec
    noise_T: float
    effects: EffectConfig = field(default_factory=EffectConfig)
    name: str = ""
    sha256: str | None = None  # of the bench config or dataset file it came from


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
    if noise == 0.0:
        noise = EFFECTS["sensor_noise"]["sigma_T"]
    return Source(cfg.array, cfg.magnet, noise, effects, f"bench {cfg.name} ({path})", sha256_file(path))


def source_from_dataset(path) -> Source:
    from calib.data.dataset import read_dataset
    from calib.data.frames import prepare_readings

    ds = read_dataset(str(path))
    sig = prepare_readings(ds).sigma_T  # σ of one reading, as every command measures it
    noise = float(np.sqrt(np.mean(sig ** 2))) if sig is not None else EFFECTS["sensor_noise"]["sigma_T"]
    return Source(ds.array, ds.magnet, noise, EffectConfig(), f"like dataset {path}", sha256_file(path))


def corpus_poses(n_xy: int = 9, n_z: int = 5, n_axes: int = 144, x_m=(-0.08, 0.08),
                 z_m=(0.06, 0.14)) -> np.ndarray:
    """(n_xy² · n_z · n_axes, 6) poses: every grid position with every axis."""
    xs = np.linspace(*x_m, n_xy)
    zs = np.linspace(*z_m, n_z)
    gx, gy, gz = np.meshgrid(xs, xs, zs, indexing="ij")
    pos = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    axes = fibonacci_directions(n_axes)
    P = np.repeat(pos, n_axes, axis=0)
    U = np.tile(axes, (pos.shape[0], 1))
    return np.concatenate([P, U], axis=1)


def dipole_sim(array: SensorArray, magnet: MagnetSpec, poses: np.ndarray) -> np.ndarray:
    return dipole_field(poses, array.positions, magnet.nominal_moment_Am2, array.rotations)


def random_plant(source: Source, rng: np.random.Generator, seed: int) -> Plant:
    params = {}
    for name in RANDOMIZED_EFFECTS:
        f = rng.uniform(*SIZE_FACTOR)
        params[name] = {k: (v * f if isinstance(v, float) else v)
                        for k, v in source.effects[name].items()}
    eff = EffectConfig(set(RANDOMIZED_EFFECTS), params)
    return Plant(source.array, source.magnet, eff, seed=seed)


@dataclass
class Corpus:
    pose: np.ndarray  # (M, 6)
    B_sim: np.ndarray  # (M, N, 3)
    B_real: np.ndarray  # (M, N, 3)
    kind: str
    noise_T: float
    plant_id: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def make_corpus(source: Source, kind: str = "plain", *, seed: int = 0, size: int | None = None,
                n_plants: int = 72) -> Corpus:
    """The corpus for ``source`` (all 58 320 grid samples, or a random ``size`` of them)."""
    if kind not in CORPORA:
        raise ValueError(f"corpus must be one of {CORPORA}, got {kind!r}")
    require_grid(source.array)
    rng = np.random.default_rng([seed, 11])
    poses = corpus_poses(**CORPUS_GRID)
    n_full = poses.shape[0]
    if size is not None and size < n_full:
        poses = poses[np.sort(rng.choice(n_full, size=size, replace=False))]
    B_sim = dipole_sim(source.array, source.magnet, poses)
    info = {"kind": kind, "grid": dict(CORPUS_GRID, n_full=n_full), "n_samples": int(poses.shape[0]),
            "noise_T": source.noise_T, "seed": seed, "source": source.name,
            "source_sha256": source.sha256}
    plant_id = None
    if kind == "plain":
        clean = B_sim
    else:
        n_plants = max(1, min(n_plants, poses.shape[0]))
        plant_id = rng.permutation(np.arange(poses.shape[0]) % n_plants)
        clean = np.empty_like(B_sim)
        for k in range(n_plants):
            sel = np.flatnonzero(plant_id == k)
            plant = random_plant(source, rng, seed=int(rng.integers(2**31)))
            clean[sel] = plant.readings_at(poses[sel])
        info.update({"n_plants": n_plants, "effects": list(RANDOMIZED_EFFECTS),
                     "size_factor": list(SIZE_FACTOR)})
    B_real = clean + rng.normal(scale=source.noise_T, size=B_sim.shape)
    return Corpus(poses, B_sim, B_real, kind, source.noise_T, plant_id, info)


def default_scaling(source: Source) -> Scaling:
    lo, hi = CORPUS_GRID["x_m"]
    zlo, zhi = CORPUS_GRID["z_m"]
    return Scaling(grid_shape=require_grid(source.array),
                   pos_center_m=(0.0, 0.0, (zlo + zhi) / 2),
                   pos_half_range_m=((hi - lo) / 2, (hi - lo) / 2, (zhi - zlo) / 2),
                   noise_T=float(source.noise_T))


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
             status=None) -> Pretrained:
    """Build the corpus and train PIRNet on it (90 % of the samples; early stopping on 10 %)."""
    t0 = time.perf_counter()
    if status:
        status("building the corpus")
    cp = make_corpus(source, corpus, seed=seed, size=corpus_size)
    scaling = default_scaling(source)
    cfg = net_config or NetConfig(grid_shape=scaling.grid_shape, variant=variant,
                                  kernel_channels=kernel_channels)
    tc = train or PRETRAIN_DEFAULTS
    tc = replace(tc, seed=seed, epochs=epochs if epochs is not None else tc.epochs,
                 lambda_pdiv=0.0 if cfg.variant == "no-pdiv" else tc.lambda_pdiv)
    rng = np.random.default_rng([seed, 12])
    M = cp.pose.shape[0]
    perm = rng.permutation(M)
    n_val = max(1, M // 10)
    val, tr = perm[:n_val], perm[n_val:]
    K = (kernel_fields(cp.pose, source.array.positions, source.magnet.nominal_moment_Am2,
                       source.array.rotations) if cfg.kernel_channels else None)
    train_set = field_set(scaling, cp.pose[tr], cp.B_sim[tr], cp.B_real[tr],
                          kernel=None if K is None else K[tr])
    val_set = field_set(scaling, cp.pose[val], cp.B_sim[val], cp.B_real[val],
                        kernel=None if K is None else K[val])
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
            "train_config": pre.train_config.to_dict(), "train_log": pre.log.to_dict(),
            "seconds": pre.seconds, "data_sha256": source.sha256}
    out = os.fspath(out)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with atomic_path(out) as tmp:
        save_checkpoint(tmp, pre.net, kind="pirnet", net_config=pre.net_config, scaling=pre.scaling,
                        array=source.array, magnet=source.magnet, meta=meta)
    return out
