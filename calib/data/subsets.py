"""`calib select`: few-shot subsets of a dataset's configurations (paper §III-C3, §IV-C).

A subset is chosen *by configuration*: a configuration's 50 readings all go to training or
all to validation, never both (they share one pose and one systematic residual; splitting
them would validate on the training inputs). ``fraction`` is the share of the dataset's
configurations that is "collected": ``round(fraction · C)`` of them (5 % of 288 → 14, the
paper's count), of which ``val_fraction`` (20 %, at least one) are held out for early
stopping and the rest train.

Strategies:

* ``random``: a seeded random draw.
* ``spread``: farthest-point sampling in a normalised pose space — the position scaled by
  the dataset's extent to [−1, 1] per axis, and the unit axis (so 1 in normalised position
  weighs like a 60° turn of the axis) — from a seeded random first configuration. It
  covers the workspace and the axis directions evenly; the validation configurations are
  taken at evenly spaced ranks of the sampling order, so they are spread too.

The JSON file (``pirnet-subset/1``) records the dataset path and sha256, the strategy,
fraction, validation share and seed, and the sorted train and validation indices.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass

import numpy as np

from calib.data.files import is_stdout, json_text, read_json_document, sha256_file, write_json
from calib.errors import CalibError

SCHEMA = "pirnet-subset/1"
STRATEGIES = ("random", "spread")


class SubsetError(CalibError, ValueError):
    """A subset request or file that cannot be used (one line)."""


@dataclass
class Subset:
    train: list[int]
    val: list[int]
    n_configs: int
    strategy: str
    fraction: float
    seed: int
    val_fraction: float = 0.2
    dataset: str | None = None
    dataset_sha256: str | None = None

    @property
    def configs(self) -> list[int]:
        return sorted(self.train + self.val)

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, **asdict(self)}


def normalized_poses(poses: np.ndarray) -> np.ndarray:
    """(C, 6): positions to [−1, 1] over the dataset's extent per axis, the axis unchanged."""
    p = np.asarray(poses, float)
    lo, hi = p[:, :3].min(0), p[:, :3].max(0)
    half = np.where(hi > lo, (hi - lo) / 2, 1.0)
    return np.concatenate([(p[:, :3] - (lo + hi) / 2) / half, p[:, 3:6]], axis=1)


def farthest_point_order(X: np.ndarray, n: int, start: int) -> np.ndarray:
    """Indices of ``n`` points of X by greedy farthest-point sampling from ``start``."""
    order = [int(start)]
    d = np.linalg.norm(X - X[start], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(d))
        order.append(k)
        d = np.minimum(d, np.linalg.norm(X - X[k], axis=1))
    return np.asarray(order)


def counts(n_configs: int, fraction: float, val_fraction: float) -> tuple[int, int]:
    """(n_train, n_val) for a fraction of ``n_configs``."""
    if not 0.0 < fraction <= 1.0:
        raise SubsetError(f"--fraction must be in (0, 1] (a share of the configurations), got {fraction:g}")
    if not 0.0 <= val_fraction < 1.0:
        raise SubsetError(f"--val-fraction must be in [0, 1) (a share of the chosen configurations), got {val_fraction:g}")
    n = int(round(fraction * n_configs))
    if n < 2:
        raise SubsetError(f"--fraction {fraction:g} of {n_configs} configurations is {n}: at least 2 are "
                          "needed (one to train on, one to validate)")
    n_val = max(1, int(round(val_fraction * n))) if val_fraction > 0 else 0
    return n - n_val, n_val


def select(poses: np.ndarray, fraction: float, strategy: str = "spread", seed: int = 0,
           val_fraction: float = 0.2) -> tuple[list[int], list[int]]:
    """(train, val) configuration indices, sorted, disjoint."""
    if strategy not in STRATEGIES:
        raise SubsetError(f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    C = int(np.asarray(poses).shape[0])
    n_train, n_val = counts(C, fraction, val_fraction)
    n = n_train + n_val
    rng = np.random.default_rng([seed, 21])
    if strategy == "random":
        chosen = rng.permutation(C)[:n]
        val, train = chosen[:n_val], chosen[n_val:]
    else:
        order = farthest_point_order(normalized_poses(poses), n, int(rng.integers(C)))
        ranks = np.unique(np.round(np.linspace(1, n - 1, n_val)).astype(int)) if n_val else np.zeros(0, int)
        ranks = ranks[:n_val]
        mask = np.zeros(n, bool)
        mask[ranks] = True
        val, train = order[mask], order[~mask]
    return sorted(int(i) for i in train), sorted(int(i) for i in val)


def select_dataset(path: str | os.PathLike, fraction: float, strategy: str = "spread", seed: int = 0,
                   val_fraction: float = 0.2, poses: np.ndarray | None = None) -> Subset:
    """A subset of the configurations of the dataset file at ``path``."""
    if poses is None:
        from calib.data.dataset import read_dataset

        poses = read_dataset(str(path)).pose
    train, val = select(poses, fraction, strategy, seed, val_fraction)
    return Subset(train, val, int(len(poses)), strategy, float(fraction), int(seed), float(val_fraction),
                  os.fspath(path), sha256_file(path))


def write_subset(path: str | os.PathLike, sub: Subset, *, overwrite: bool = True) -> str:
    """Write the subset's ``pirnet-subset/1`` JSON atomically (an existing file is replaced
    only with ``overwrite``), or to standard output for ``-``; returns where it went, in words."""
    if is_stdout(path):
        sys.stdout.write(json_text(sub.to_dict()))
        sys.stdout.flush()
        return "standard output"
    write_json(path, sub.to_dict(), overwrite=overwrite)
    return os.fspath(path)


def read_subset(path: str | os.PathLike) -> Subset:
    d = read_json_document(path, SCHEMA, SubsetError, said=f"subset file {path}")
    try:
        sub = Subset(**{k: v for k, v in d.items() if k != "schema"})
    except TypeError as e:
        raise SubsetError(f"{path}: {e}") from None
    bad = [i for i in sub.train + sub.val if not (isinstance(i, int) and 0 <= i < sub.n_configs)]
    if bad:
        raise SubsetError(f"{path}: configuration index {bad[0]} outside 0..{sub.n_configs - 1}")
    both = set(sub.train) & set(sub.val)
    if both:
        raise SubsetError(f"{path}: configuration {min(both)} is in both train and val")
    if not sub.train:
        raise SubsetError(f"{path}: no training configurations")
    return sub


def check_subset_matches(sub: Subset, data_path: str | os.PathLike, n_configs: int, where: str = "") -> None:
    """Refuse a subset made for another dataset (other sha256 or configuration count)."""
    name = where or "subset"
    if sub.n_configs != n_configs:
        raise SubsetError(f"{name}: made for a dataset of {sub.n_configs} configurations, "
                          f"{data_path} has {n_configs}")
    if sub.dataset_sha256 and sub.dataset_sha256 != sha256_file(data_path):
        raise SubsetError(f"{name}: made for {sub.dataset} (sha256 {sub.dataset_sha256[:12]}…), not for "
                          f"{data_path}")
