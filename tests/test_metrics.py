"""Tests for pirnet.metrics."""

from __future__ import annotations

import functools
import json
import math
import time

import numpy as np
import pytest
from helpers import unit

from pirnet import metrics as M


@pytest.fixture
def rng():
    return np.random.default_rng(2024)


# --------------------------------------------------------------------------------------
# pose errors
# --------------------------------------------------------------------------------------


def test_position_error_known_values():
    est = np.array([[3.0, 4.0, 0.0, 0, 0, 1], [0.0, 0.0, 0.01, 1, 0, 0], [1.0, 2.0, 3.0, 0, 1, 0]])
    gt = np.array([[0.0, 0.0, 0.0, 0, 0, 1], [0.0, 0.0, 0.0, 0, 0, 1], [1.0, 2.0, 3.0, 0, 0, 1]])
    np.testing.assert_allclose(M.position_error(est, gt), [5.0, 0.01, 0.0])
    # positions-only inputs, and mixing poses with positions
    np.testing.assert_allclose(M.position_error(est[:, :3], gt), [5.0, 0.01, 0.0])
    assert M.position_error(est, gt).shape == (3,)


def test_orientation_error_known_values():
    z = [0, 0, 0, 0.0, 0.0, 1.0]
    est = np.array([z, [0, 0, 0, 1.0, 0, 0], [0, 0, 0, 0, 0, -1.0], [0, 0, 0, 0, 1.0, 1.0]])
    gt = np.array([z, z, z, z])
    np.testing.assert_allclose(M.orientation_error_deg(est, gt), [0.0, 90.0, 180.0, 45.0], atol=1e-12)
    # axes-only inputs
    np.testing.assert_allclose(M.orientation_error_deg(est[:, 3:], gt[:, 3:]), [0.0, 90.0, 180.0, 45.0], atol=1e-12)


def test_orientation_error_equals_arccos_and_is_robust(rng):
    u = unit(rng.normal(size=(500, 3)))
    v = unit(rng.normal(size=(500, 3)))
    ref = np.degrees(np.arccos(np.clip(np.sum(u * v, axis=1), -1, 1)))
    np.testing.assert_allclose(M.orientation_error_deg(u, v), ref, atol=1e-6)
    # a 1e-9 rad error: arccos(dot) returns 0 in float64, the robust form does not
    ang = 1e-9
    w = np.array([math.sin(ang), 0.0, math.cos(ang)])
    assert M.orientation_error_deg(w, [0.0, 0.0, 1.0]) == pytest.approx(math.degrees(ang), rel=1e-6)


# --------------------------------------------------------------------------------------
# summaries
# --------------------------------------------------------------------------------------


def test_summarize_against_numpy(rng):
    x = rng.gamma(2.0, size=1001)
    s = M.summarize(x)
    assert s["mean"] == pytest.approx(np.mean(x), rel=1e-14)
    assert s["std"] == pytest.approx(np.std(x, ddof=0), rel=1e-14)
    assert s["std"] != pytest.approx(np.std(x, ddof=1), rel=1e-6)  # population, not sample
    assert s["median"] == pytest.approx(np.median(x), rel=1e-14)
    assert s["p95"] == pytest.approx(np.percentile(x, 95), rel=1e-14)
    assert s["max"] == np.max(x)
    assert s["n"] == 1001 and s["n_nan"] == 0
    json.dumps(s)  # plain Python numbers


def test_summarize_known_values_and_nans():
    s = M.summarize([1.0, 2.0, np.nan, 3.0, 4.0, np.nan])
    assert s["n"] == 4 and s["n_nan"] == 2
    assert s["mean"] == 2.5
    assert s["std"] == pytest.approx(math.sqrt(1.25))
    assert s["median"] == 2.5
    assert s["p95"] == pytest.approx(3.85)  # linear interpolation: 1 + 0.95 * 3
    assert s["max"] == 4.0
    empty = M.summarize([np.nan, np.nan])
    assert empty["n"] == 0 and empty["n_nan"] == 2
    assert all(math.isnan(empty[k]) for k in ("mean", "std", "median", "p95", "max"))
    two_d = M.summarize(np.arange(6.0).reshape(2, 3))
    assert two_d["n"] == 6 and two_d["max"] == 5.0


def test_pose_error_summary_mm_and_deg():
    gt = np.zeros((4, 6))
    gt[:, 5] = 1.0
    est = gt.copy()
    est[:, 0] = [0.001, 0.002, 0.003, 0.004]  # 1..4 mm
    est[1, 3:] = [1.0, 0.0, 0.0]  # 90 deg
    out = M.pose_error_summary(est, gt)
    assert set(out) == {"pos_err_mm", "ori_err_deg"}
    assert out["pos_err_mm"]["mean"] == pytest.approx(2.5)
    assert out["pos_err_mm"]["max"] == pytest.approx(4.0)
    assert out["ori_err_deg"]["max"] == pytest.approx(90.0)
    assert out["ori_err_deg"]["mean"] == pytest.approx(22.5)
    json.dumps(out)


# --------------------------------------------------------------------------------------
# trajectories
# --------------------------------------------------------------------------------------


def test_track_length_known_polyline():
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12], [3, 4, 12]], dtype=float)
    assert M.track_length(p) == pytest.approx(17.0)
    poses = np.hstack([p, np.tile([0.0, 0.0, 1.0], (4, 1))])
    assert M.track_length(poses) == pytest.approx(17.0)  # axis columns ignored
    assert M.track_length(p[:1]) == 0.0
    t = np.linspace(0, 2 * math.pi, 20001)
    circle = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], axis=1) * 0.05
    assert M.track_length(circle) == pytest.approx(2 * math.pi * 0.05, rel=1e-8)


def frechet_bruteforce(a, b):
    """Reference: the recursive definition of Eiter & Mannila, memoised."""
    a, b = np.asarray(a, float), np.asarray(b, float)

    @functools.cache
    def c(i, j):
        d = float(np.linalg.norm(a[i] - b[j]))
        if i == 0 and j == 0:
            return d
        if i == 0:
            return max(c(0, j - 1), d)
        if j == 0:
            return max(c(i - 1, 0), d)
        return max(min(c(i - 1, j), c(i - 1, j - 1), c(i, j - 1)), d)

    return c(len(a) - 1, len(b) - 1)


@pytest.mark.parametrize("shape", [(1, 1), (1, 6), (6, 1), (2, 2), (5, 9), (12, 7), (15, 15)])
def test_frechet_matches_bruteforce(rng, shape):
    for _ in range(5):
        a = rng.normal(size=(shape[0], 3))
        b = rng.normal(size=(shape[1], 3))
        ref = frechet_bruteforce(a, b)
        assert M.frechet_distance(a, b) == pytest.approx(ref, rel=1e-13)
        assert M.frechet_distance(b, a) == pytest.approx(ref, rel=1e-13)  # symmetric


def test_frechet_analytic_cases(rng):
    t = np.linspace(0.0, 0.3, 101)
    line = np.stack([t, 0.5 * t, np.zeros_like(t)], axis=1)
    length = M.track_length(line)
    # parallel straight lines offset by d
    d = 0.0123
    offset = unit([1.0, -2.0, 5.0]) * d  # perpendicular to the line
    assert abs(np.dot(offset, line[-1])) < 1e-15
    assert M.frechet_distance(line, line + offset) == pytest.approx(d, rel=1e-12)
    # a curve against itself
    walk = np.cumsum(rng.normal(size=(300, 3)), axis=0)
    assert M.frechet_distance(walk, walk) == 0.0
    # reversal of a line -> its length
    assert M.frechet_distance(line, line[::-1]) == pytest.approx(length, rel=1e-12)
    # translation invariance, and bounded below by the endpoint distances
    shift = np.array([1.0, 2.0, 3.0])
    b = walk + rng.normal(size=walk.shape)
    f = M.frechet_distance(walk, b)
    assert M.frechet_distance(walk + shift, b + shift) == pytest.approx(f, rel=1e-12)
    assert f >= np.linalg.norm(walk[0] - b[0]) and f >= np.linalg.norm(walk[-1] - b[-1])


def test_frechet_matches_similaritymeasures(rng):
    sm = pytest.importorskip("similaritymeasures")
    a = np.cumsum(rng.normal(size=(80, 3)), axis=0)
    b = np.cumsum(rng.normal(size=(110, 3)), axis=0)
    assert M.frechet_distance(a, b) == pytest.approx(sm.frechet_dist(a, b), rel=1e-13)


def test_frechet_long_curves_fast(rng):
    """Long curves: no recursion, O(T+U) memory, well under a second at 3000 x 3000."""
    a = np.cumsum(rng.normal(size=(3000, 3)), axis=0) * 1e-3
    c = np.array([1e-4, -2e-4, 3e-4])
    t0 = time.perf_counter()
    f = M.frechet_distance(a, a + c)  # same sampling, rigid shift -> |c|
    assert time.perf_counter() - t0 < 3.0
    assert f == pytest.approx(np.linalg.norm(c), rel=1e-9)
