"""Robust significance: the per-configuration normalised signed-rank test, and its false-
selection rate on noise-only simulations of both kinds of bench (ours: bursts of readings,
the tracker's scatter not recorded; the patch: single readings in the near field, the
tracker's error not declared)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses, load_plan
from calib.config.sim import EffectConfig
from calib.data.dataset import read_dataset
from calib.diagnosis.engine import diagnose
from calib.diagnosis.selftest import PATCH_BENCH, PATCH_PLAN
from calib.diagnosis.significance import P_SIGNIFICANT, signed_rank_p
from calib.sim.effects import FLOOR
from calib.sim.simulate import simulate_dataset

NOISE_ONLY = EffectConfig(set(FLOOR) | {"background"}, {})


def noise_only_run(kind: str, seed: int, tmp_path, small: bool = False) -> dict:
    """diagnosis.json of a noise-only simulation (sensor noise, the ADC, a background removed
    by its capture, the tracker's error undeclared) of one kind of bench; ``small``: our
    bench with 3 × 3 × 3 configurations of 20 readings instead of 4 × 4 × 4 of 50."""
    if kind == "patch":
        cfg, plan = load_bench(PATCH_BENCH), load_plan(PATCH_PLAN)
    else:  # our bench (50-reading bursts), its tracker not recording its scatter
        cfg = load_bench()
        cfg = replace(cfg, sim=replace(cfg.sim, record_pose_std=False))
        n = 3 if small else 4
        plan = Plan("noise-only", grid_plan_poses((-0.08, 0.08, n), (-0.08, 0.08, n), (0.06, 0.14, n), 1,
                                                  (30.0, 150.0), seed=seed),
                    samples_per_config=20 if small else 50, settle_s=0.1, background=("before", "after"), background_samples=50)
    cfg = replace(cfg, sim=replace(cfg.sim, effects=NOISE_ONLY, seed=seed))
    path = tmp_path / f"{kind}-{seed}.h5"
    simulate_dataset(str(path), cfg, plan, seed=seed, overwrite=True)
    return diagnose(read_dataset(str(path)), seed=seed).report


def test_signed_rank_is_not_swamped_by_a_few_configurations():
    rng = np.random.default_rng(0)
    # 60 configurations where the effect makes things slightly worse, 4 where it helps a lot:
    # the mean (and a t-test) says "better", the rank test does not
    u = np.r_[-0.02 + 0.01 * rng.standard_normal(60), [0.9, 0.95, 0.8, 0.99]]
    assert u.mean() > 0
    assert signed_rank_p(u) > 0.5
    # an effect that helps most configurations a little is found
    v = 0.05 + 0.05 * rng.standard_normal(64)
    assert signed_rank_p(v) < P_SIGNIFICANT
    # symmetric noise is not
    assert signed_rank_p(rng.standard_normal(64)) > P_SIGNIFICANT
    assert signed_rank_p(np.zeros(10)) == 1.0


def _spurious(rep: dict) -> list[str]:
    return rep["selected"] + (["unexplained"] if rep["unexplained"]["significant"] else [])


@pytest.mark.parametrize("kind", ["patch", "ours"])
def test_noise_only_selects_nothing_on_both_benches(kind, tmp_path):
    """Fast version of the false-selection rate: two seeds of each bench, no selection and no
    'unexplained' (the slow test runs 20)."""
    for seed in (101, 102):
        rep = noise_only_run(kind, seed, tmp_path, small=True)
        assert _spurious(rep) == [], (seed, rep["selected"], rep["unexplained"])
        assert rep["tracker_sigma_m"]["source"] == "estimated"
        assert rep["floor_parts_T"]["tracker_pose"] > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["patch", "ours"])
def test_false_selection_rate_in_20_noise_only_runs(kind, tmp_path):
    bad = {}
    for seed in range(20):
        s = _spurious(noise_only_run(kind, 1000 + seed, tmp_path))
        if s:
            bad[seed] = s
    assert len(bad) <= 1, bad
