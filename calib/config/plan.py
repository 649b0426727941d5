"""Collection plans (``procedures/plans/*.toml``): the target poses and how each burst is taken.

Every problem is reported as one line that names the file, the key and what is wrong:
``procedures/plans/x.toml: plan.grid.z_m: expected [lo, hi, n] with lo <= hi, got [0.14, 0.06, 4]``.
Values are SI (m, s); angles are degrees with ``_deg`` in the key name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.config.loader import PROCEDURES_DIR, load_toml

DEFAULT_PLAN = PROCEDURES_DIR / "plans" / "paper-288.toml"


@dataclass(frozen=True)
class Plan:
    """What to collect: the target poses (array frame) and how to take each burst."""

    name: str
    poses: np.ndarray  # (C, 6) target magnet poses, array frame
    samples_per_config: int = 50
    settle_s: float = 0.5
    background: tuple[str, ...] = ("before", "after")
    background_samples: int = 50
    source: str = ""
    description: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def n_configs(self) -> int:
        return self.poses.shape[0]


def fibonacci_directions(n: int, polar_deg: tuple[float, float] = (0.0, 180.0)) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere zone ``polar_deg`` (from +z)."""
    lo, hi = (math.radians(a) for a in polar_deg)
    c_hi, c_lo = math.cos(lo), math.cos(hi)
    k = np.arange(n) + 0.5
    cz = c_hi - (c_hi - c_lo) * k / n  # uniform in cos θ: equal area
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    s = np.sqrt(np.clip(1 - cz**2, 0, None))
    return np.stack([s * np.cos(phi), s * np.sin(phi), cz], axis=1)


def grid_plan_poses(x_m, y_m, z_m, axes_per_position: int, polar_deg=(0.0, 180.0),
                    seed: int = 0) -> np.ndarray:
    """Positions on a lateral × height grid, each visited with ``axes_per_position`` axes.

    The axes are a Fibonacci set (equal area on the allowed sphere zone) shuffled with the
    seed and dealt out in order, so every height layer and every position sees directions
    spread over the whole zone.
    """
    xs, ys, zs = (np.linspace(lo, hi, int(n)) for lo, hi, n in (x_m, y_m, z_m))
    gz, gx, gy = np.meshgrid(zs, xs, ys, indexing="ij")
    pos = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    pos = np.repeat(pos, axes_per_position, axis=0)
    dirs = fibonacci_directions(pos.shape[0], polar_deg)
    dirs = dirs[np.random.default_rng(seed).permutation(pos.shape[0])]
    return np.concatenate([pos, dirs], axis=1)


def load_plan(path: str | Path = DEFAULT_PLAN) -> Plan:
    root = load_toml(path)
    root.unknown({"plan"})
    t = root.table("plan")
    t.unknown({"name", "description", "samples_per_config", "settle_s", "background",
               "background_samples", "grid", "poses_m"})
    name = t.get("name", str, Path(path).stem)
    bg = t.data.get("background", ["before", "after"])
    if not isinstance(bg, list) or not all(b in ("before", "after") for b in bg):
        raise t.fail("background", f"expected a list of 'before'/'after', got {bg!r}")
    if ("grid" in t.data) == ("poses_m" in t.data):
        raise t.fail("grid", "give exactly one of [plan.grid] or plan.poses_m")
    if "grid" in t.data:
        g = t.table("grid")
        g.unknown({"x_m", "y_m", "z_m", "axes_per_position", "axis_polar_deg", "seed"})
        ranges = []
        for key in ("x_m", "y_m", "z_m"):
            v = g.vector(key, 3)
            if not v[0] <= v[1] or v[2] < 1 or v[2] != int(v[2]):
                raise g.fail(key, f"expected [lo, hi, n] with lo <= hi and whole n >= 1, got {v.tolist()}")
            ranges.append(v)
        if ranges[2][0] <= 0:
            raise g.fail("z_m", "heights must be above the array (z > 0)")
        polar = g.vector("axis_polar_deg", 2, [0.0, 180.0])
        if not 0 <= polar[0] <= polar[1] <= 180:
            raise g.fail("axis_polar_deg", f"expected 0 <= lo <= hi <= 180, got {polar.tolist()}")
        poses = grid_plan_poses(*ranges, g.get("axes_per_position", int, 1, lo=1),
                                tuple(polar), g.get("seed", int, 0))
    else:
        try:
            poses = np.asarray(t.data["poses_m"], dtype=float)
        except (TypeError, ValueError):
            raise t.fail("poses_m", "expected a list of [x, y, z, ux, uy, uz]") from None
        if poses.ndim != 2 or poses.shape[1] != 6 or not np.all(np.isfinite(poses)):
            raise t.fail("poses_m", "expected a list of [x, y, z, ux, uy, uz]")
        nrm = np.linalg.norm(poses[:, 3:], axis=1)
        if np.any(nrm == 0):
            raise t.fail("poses_m", f"pose {int(np.argmin(nrm))} has a zero axis")
        poses[:, 3:] /= nrm[:, None]
    return Plan(
        name=name,
        poses=poses,
        samples_per_config=t.get("samples_per_config", int, 50, lo=1),
        settle_s=t.get("settle_s", float, 0.5, lo=0.0),
        background=tuple(bg),
        background_samples=t.get("background_samples", int, 50, lo=1),
        source=str(path),
        description=t.get("description", str, ""),
    )
