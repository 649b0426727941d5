"""The versions a result depends on: the one provenance record of checkpoints, tables and
reports."""

from __future__ import annotations

import platform

import numpy as np


def package_version() -> str:
    """This toolkit's version (``pirnet-calib``), or "unknown" when it is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pirnet-calib")
    except PackageNotFoundError:  # pragma: no cover - not installed
        return "unknown (not installed)"


def software_versions() -> dict:
    """The versions a result depends on: the one provenance record of checkpoints, tables and
    reports."""
    import h5py
    import numba
    import torch

    return {"pirnet-calib": package_version(), "python": platform.python_version(), "numpy": np.__version__,
            "torch": torch.__version__, "h5py": h5py.__version__, "numba": numba.__version__}
