"""Workspace files (``procedures/workspaces/*.toml``): the region a model is made for, by hand.

``[workspace]`` with ``x_m``, ``y_m``, ``z_m`` = ``[lo, hi]`` (metres, the array frame: the
magnet's positions the corpus covers and the network's input scaling is made for), and an
optional ``name`` / ``description``. ``calib pretrain --workspace FILE`` reads one;
``calib pretrain --like RUN.h5`` takes the workspace from the data instead
(:meth:`pirnet.workspace.Workspace.from_poses`).
"""

from __future__ import annotations

import os
from pathlib import Path

from calib.config.loader import PROCEDURES_DIR, load_toml_extending, numbers_text
from pirnet.workspace import Workspace

DEFAULT_WORKSPACE = PROCEDURES_DIR / "workspaces" / "paper.toml"


def load_workspace(path: str | os.PathLike) -> Workspace:
    """A workspace file → :class:`Workspace` (ProcedureError, one line naming the key)."""
    t = load_toml_extending(path)
    t.unknown({"workspace"})
    w = t.table("workspace")
    w.unknown({"name", "description", "x_m", "y_m", "z_m"})
    box = []
    for key in ("x_m", "y_m", "z_m"):
        lo, hi = w.vector(key, 2)
        if not lo < hi:
            raise w.fail(key, f"expected [lo, hi] with lo < hi, got {numbers_text([lo, hi])}")
        if abs(lo) > 10 or abs(hi) > 10:
            raise w.fail(key, f"expected metres (|value| ≤ 10), got {numbers_text([lo, hi])}")
        box.append((float(lo), float(hi)))
    name = w.get("name", str, Path(path).stem)
    return Workspace(*box, source=f"workspace file {path} ({name})")
