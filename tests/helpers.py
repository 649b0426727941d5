"""Test data written once: unit vectors, random axes, poses and rotations.

Imported as ``from helpers import ...`` (pytest puts this folder on ``sys.path``, as for
``fake_rtde``). ``rng`` is a ``numpy.random.Generator`` or a seed for one. Poses are
(x, y, z, ux, uy, uz) in the array frame, metres; each test module states the workspace its
poses are drawn from.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def unit(v) -> np.ndarray:
    """``v`` scaled to unit length along its last axis."""
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_axes(rng, n: int) -> np.ndarray:
    """(n, 3) unit axes, uniform on the sphere."""
    return unit(np.random.default_rng(rng).normal(size=(n, 3)))


def random_poses(rng, n: int, *, xy=(-0.08, 0.08), z=(0.06, 0.14)) -> np.ndarray:
    """(n, 6) poses: x and y uniform in ``xy``, z uniform in ``z`` (m), axes uniform on the
    sphere. Drawn in that order (all x, all y, all z, then the axes)."""
    rng = np.random.default_rng(rng)
    pos = np.column_stack([rng.uniform(*xy, n), rng.uniform(*xy, n), rng.uniform(*z, n)])
    return np.column_stack([pos, random_axes(rng, n)])


def random_rotations(rng, n: int | None = None) -> np.ndarray:
    """(n, 3, 3) rotation matrices uniform over SO(3); one (3, 3) matrix when ``n`` is None."""
    return Rotation.random(n, random_state=np.random.default_rng(rng)).as_matrix()


def _browser_or_none():
    from calib.reports.browser import BrowserError, find_browser

    try:
        return find_browser()
    except BrowserError:  # CALIB_BROWSER names nothing runnable
        return None


def needs_browser(test):
    """Skip ``test`` (with the reason) where no headless Chromium is installed; CI installs
    Debian's ``chromium`` (.ci/run), so there these tests run."""
    import pytest

    return pytest.mark.skipif(_browser_or_none() is None,
                              reason="no headless Chromium (apt-get install chromium, or set CALIB_BROWSER)")(test)


def line_trajectory(name: str) -> str:
    """A 2 s line trajectory file's text (100 Hz sensor, 50 Hz tracker): a stream short
    enough to simulate and replay in a test."""
    return f"""[trajectory]
name = "{name}"
kind = "line"
duration_s = 2.0
sensor_rate_hz = 100.0
tracker_rate_hz = 50.0
ramp_s = 0.3

[trajectory.line]
start_m = [-0.030, -0.020, 0.090]
end_m = [0.030, 0.020, 0.110]
passes = 2

[trajectory.axis]
law = "fixed"
axis = [0.0, 1.0, 0.0]
"""


def stop_collect_at(monkeypatch, k: int):
    """``calib collect`` interrupted by a Ctrl-C once ``k`` configurations are written (its
    progress callback raises KeyboardInterrupt after reporting the k-th); returns the real
    ``collect``, to put back for a resume."""
    import calib.bench.collect as collect_mod

    real = collect_mod.collect

    def interrupted(*a, progress=None, **kw):
        def step(done, total, info):
            progress(done, total, info)
            if done == k:
                raise KeyboardInterrupt

        return real(*a, progress=step, **kw)

    monkeypatch.setattr(collect_mod, "collect", interrupted)
    return real


def ctrl_c_after(entries: int):
    """A progress callback for ``build_lut`` that acts as a Ctrl-C once ``entries`` table
    entries are reported done."""

    def stop(done, total):
        if done >= entries:
            raise KeyboardInterrupt

    return stop
