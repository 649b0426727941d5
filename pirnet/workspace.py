"""The workspace a learned model knows: where the magnet may be for its answers to hold.

A network is trained on poses in some region (the pretraining corpus' grid, then the bench's
configurations) and its input scaling is set by that region. Outside it the residual is an
extrapolation nobody checked. A :class:`Workspace` is that region as an axis-aligned box of
magnet positions in the array frame (m); every PIRNet checkpoint records one
(``meta["workspace"]``; a checkpoint written before has the box of its scaling), the corpus
and the scaling are made from it, and the commands that use a model count and flag the frames
outside it.

A workspace comes from data (:meth:`Workspace.from_poses`: the poses' range with a margin of
:data:`MARGIN_FRACTION` of each side, at least :data:`MIN_MARGIN_M`), from a file
(``procedures/workspaces/*.toml``, :func:`calib.config.workspace.load_workspace`), or is the
paper's default box (x, y ∈ [−80, 80] mm, z ∈ [60, 140] mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MARGIN_FRACTION = 0.1  # of each side of the data's box
MIN_MARGIN_M = 0.005
MIN_HALF_SIDE_M = 0.005  # a side of one value (a plan at one height) still has a thickness


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box of magnet positions (array frame, m) and where it came from."""

    x_m: tuple[float, float] = (-0.08, 0.08)
    y_m: tuple[float, float] = (-0.08, 0.08)
    z_m: tuple[float, float] = (0.06, 0.14)
    source: str = "the paper's corpus box"

    def __post_init__(self) -> None:
        for k in ("x_m", "y_m", "z_m"):
            lo, hi = (float(v) for v in getattr(self, k))
            if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
                raise ValueError(f"workspace {k} must be (low, high) with high > low, got {(lo, hi)}")
            object.__setattr__(self, k, (lo, hi))

    @classmethod
    def from_poses(cls, poses: np.ndarray, source: str = "the data", *, margin_fraction: float = MARGIN_FRACTION,
                   min_margin_m: float = MIN_MARGIN_M) -> Workspace:
        """The box of ``poses``' positions (P, ≥3) with a margin on every side."""
        p = np.asarray(poses, float)[:, :3]
        p = p[np.isfinite(p).all(axis=1)]
        if p.shape[0] == 0:
            raise ValueError("no finite pose to take a workspace from")
        lo, hi = p.min(axis=0), p.max(axis=0)
        m = np.maximum(margin_fraction * (hi - lo), min_margin_m)
        c, h = (lo + hi) / 2, np.maximum((hi - lo) / 2 + m, MIN_HALF_SIDE_M)
        x, y, z = ((float(c[i] - h[i]), float(c[i] + h[i])) for i in range(3))
        return cls(x, y, z, source=source)

    @classmethod
    def from_scaling(cls, scaling) -> Workspace:
        """The box a scaling was made for (centre ± half range): a checkpoint's workspace when
        it records none."""
        c, h = np.asarray(scaling.pos_center_m, float), np.asarray(scaling.pos_half_range_m, float)
        x, y, z = ((float(c[i] - h[i]), float(c[i] + h[i])) for i in range(3))
        return cls(x, y, z, source="the model's input scaling")

    @property
    def center_m(self) -> tuple[float, float, float]:
        (x0, x1), (y0, y1), (z0, z1) = self.x_m, self.y_m, self.z_m
        return (x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2

    @property
    def half_range_m(self) -> tuple[float, float, float]:
        (x0, x1), (y0, y1), (z0, z1) = self.x_m, self.y_m, self.z_m
        return (x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2

    def contains(self, poses: np.ndarray, tol_m: float = 1e-9) -> np.ndarray:
        """(P,) bool: whether each pose's position lies inside the box."""
        p = np.asarray(poses, float).reshape(-1, np.asarray(poses).shape[-1])[:, :3]
        lo = np.array([self.x_m[0], self.y_m[0], self.z_m[0]]) - tol_m
        hi = np.array([self.x_m[1], self.y_m[1], self.z_m[1]]) + tol_m
        return np.all((p >= lo) & (p <= hi), axis=1)

    def describe(self) -> str:
        f = lambda r: f"[{r[0] * 1e3:.0f}, {r[1] * 1e3:.0f}]"  # noqa: E731
        return f"x {f(self.x_m)}, y {f(self.y_m)}, z {f(self.z_m)} mm"

    def to_dict(self) -> dict:
        return {"x_m": list(self.x_m), "y_m": list(self.y_m), "z_m": list(self.z_m), "source": self.source}

    @classmethod
    def from_dict(cls, d: dict) -> Workspace:
        return cls(tuple(d["x_m"]), tuple(d["y_m"]), tuple(d["z_m"]), str(d.get("source", "")))


def outside_note(ws: Workspace, poses: np.ndarray, name: str, what: str) -> str | None:
    """One line when some of ``poses`` lie outside ``ws`` (None: every one inside)."""
    inside = ws.contains(poses)
    n = int((~inside).sum())
    if n == 0:
        return None
    return (f"{n} of {inside.size} configurations of {what} lie outside the workspace of {name} "
            f"({ws.describe()}, from {ws.source}): the model extrapolates there")


__all__ = ["Workspace", "outside_note", "MARGIN_FRACTION", "MIN_MARGIN_M"]
