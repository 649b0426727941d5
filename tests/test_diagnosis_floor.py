"""The noise floor with the tracker's error: where it comes from (file, bench, option or
estimated), the maximum-likelihood estimator, the full-covariance χ², and the report's words."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses, load_plan
from calib.config.sim import EffectConfig
from calib.data.dataset import read_dataset
from calib.diagnosis.data import estimate_tracker_sigma, prepare
from calib.diagnosis.engine import diagnose
from calib.diagnosis.selftest import PATCH_BENCH, PATCH_PLAN, tracker_sigma_true, truth_residual_rms
from calib.diagnosis.text import floor_sentence, verdict_lines
from calib.sim.effects import FLOOR
from calib.sim.simulate import simulate_dataset
from pirnet.augmented import Physics

runner = CliRunner()


def _cfg(kind: str, effects: dict, seed: int, tracker_m: float | None = None):
    """A bench of ``kind`` ("patch" or "ours", the latter with its tracker's scatter not
    recorded) with only the floor, a background and ``effects`` on."""
    cfg = load_bench(PATCH_BENCH) if kind == "patch" else load_bench()
    sim = replace(cfg.sim, record_pose_std=False, seed=seed,
                  effects=EffectConfig(set(FLOOR) | {"background"} | set(effects), effects))
    if tracker_m is not None:
        sim = replace(sim, tracker_noise_m=tracker_m * np.sqrt(2 * cfg.collect.tracker_window))
    return replace(cfg, sim=sim)


def _plan(kind: str) -> Plan:
    if kind == "patch":
        return load_plan(PATCH_PLAN)
    return Plan("floor", grid_plan_poses((-0.08, 0.08, 4), (-0.08, 0.08, 4), (0.06, 0.14, 3), 1, (30.0, 150.0),
                                         seed=5),
                samples_per_config=20, settle_s=0.1, background=("before",), background_samples=50)


def _simulate(tmp_path, kind, effects, seed, tracker_m=None):
    cfg = _cfg(kind, effects, seed, tracker_m)
    path = tmp_path / f"{kind}-{seed}.h5"
    simulate_dataset(str(path), cfg, _plan(kind), seed=seed, overwrite=True)
    return cfg, read_dataset(str(path))


def _dipole_residual(d):
    ds = d.ds
    base = Physics(ds.array, ds.magnet, {}, ds.array.full_scale_T, d.ctx.body_R is not None,
                   background_reading=ds.background_mean())
    return base.predict(d.pose, d.ctx) - d.B


@pytest.mark.parametrize("kind,tracker_m", [("patch", 2.1e-4), ("patch", 1.0e-4), ("ours", 1.6e-5), ("ours", 4e-5)])
def test_estimator_recovers_a_known_tracker_error(kind, tracker_m, tmp_path):
    cfg, ds = _simulate(tmp_path, kind, {}, seed=7, tracker_m=tracker_m)
    assert ds.pose_std is None
    d = prepare(ds)
    assert d.tracker_source == "estimated" and not d.sigma_pose.any()
    s = estimate_tracker_sigma(_dipole_residual(d), d)
    assert s == pytest.approx(tracker_sigma_true(cfg), rel=0.3)
    # with the estimate in the floor, the full-covariance χ² per reading is ~1 (on our bench
    # 1.15 even without a tracker error: the measured burst floor is a few per cent low)
    d2 = d.with_tracker_sigma(s)
    chi, k = d2.chi2_full(_dipole_residual(d2))
    assert chi.sum() / k.sum() == pytest.approx(1.0, abs=0.2)
    # and without it, it is not (the tracker dominates the floor near the array)
    chi0, _ = d.chi2_full(_dipole_residual(d))
    assert chi0.sum() / k.sum() > 1.4


def test_estimator_sees_no_tracker_error_where_there_is_none(tmp_path):
    _, ds = _simulate(tmp_path, "patch", {}, seed=8, tracker_m=0.0)
    d = prepare(ds)
    s = estimate_tracker_sigma(_dipole_residual(d), d)
    assert s < 2e-5  # < 0.02 mm: a tenth of the patch bench's


def test_full_covariance_chi2_is_the_direct_one():
    rng = np.random.default_rng(3)
    from calib.diagnosis.data import DiagnosisData

    C, N = 4, 5
    J = rng.normal(size=(C, N, 3, 3)) * 1e-2
    sn = np.abs(rng.normal(size=(C, N, 3))) * 1e-7 + 1e-7
    r = rng.normal(size=(C, N, 3)) * 1e-6
    w = np.ones((C, N, 3))
    w[0, 1] = 0.0  # a reading not used
    d = DiagnosisData(None, r, w, sn, sn, 0 * sn, np.zeros((C, 6)), None, [], J_pos=J, count=(w > 0).astype(int))
    d = d.with_tracker_sigma(2e-4)
    chi, k = d.chi2_full(r)
    for c in range(C):
        m = (w[c] > 0).reshape(-1)
        G = d.pose_G[c].reshape(N * 3, 3)[m]
        cov = np.diag(sn[c].reshape(-1)[m] ** 2) + G @ G.T
        rc = r[c].reshape(-1)[m]
        assert chi[c] == pytest.approx(rc @ np.linalg.solve(cov, rc), rel=1e-8)
        assert k[c] == m.sum()
    # the weights carry the tracker's term: σ² = σ²_noise + σ_t² Σ J²
    assert np.allclose(d.sigma**2, sn**2 + (2e-4) ** 2 * np.sum(J**2, axis=-1))
    assert np.all(d.w[w > 0] == 1.0 / d.sigma[w > 0]) and np.all(d.w[w == 0] == 0)


@pytest.mark.parametrize("kind", ["patch", "ours"])
def test_diagnosis_with_a_field_effect_recovers_the_tracker_error_and_finds_the_effect(kind, tmp_path):
    """2 % per-sensor gain and an undeclared tracker error: the gain is selected (not taken
    for tracker error), the tracker's error is recovered within 30 % (not taken for a field
    effect), the held-out residual is within 1.3× of what the true physics leaves, and the
    remainder is the tracker's, not 'unexplained'."""
    cfg, ds = _simulate(tmp_path, kind, {"sensor_gain": {"sigma": 0.02}}, seed=11)
    res = diagnose(ds)
    rep = res.report
    assert rep["selected"][:1] == ["sensor_gain"], rep["selected"]
    tr = rep["tracker_sigma_m"]
    assert tr["source"] == "estimated"
    assert tr["value"] == pytest.approx(tracker_sigma_true(cfg), rel=0.3)
    assert rep["final"]["heldout_rms_after_T"] <= 1.3 * truth_residual_rms(cfg, 11, res.data)
    assert not rep["unexplained"]["significant"]
    parts = rep["floor_parts_T"]
    assert parts["tracker_pose"] > (parts["sensor_noise"] if kind == "patch" else 0.3 * parts["sensor_noise"])


def test_tracker_error_from_the_option_the_bench_or_the_file(tmp_path):
    _, ds = _simulate(tmp_path, "patch", {}, seed=12)
    path = ds.path
    out = tmp_path / "opt"
    res = runner.invoke(app, ["diagnose", str(path), "--out", str(out), "--tracker-sigma-mm", "0.2"])
    assert res.exit_code == 0, res.output
    rep = json.loads((out / "diagnosis.json").read_text())
    assert rep["tracker_sigma_m"]["source"] == "option"
    assert rep["tracker_sigma_m"]["value"] == pytest.approx(2e-4)
    assert rep["tracker_sigma_m"]["estimates"] == []
    assert rep["floor_parts_T"]["tracker_pose"] > rep["floor_parts_T"]["sensor_noise"]
    # the bench file's [tracker] sigma_m
    bench = tmp_path / "bench.toml"
    bench.write_text(f'extends = "{PATCH_BENCH}"\n[tracker]\nsigma_m = 1.5e-4\n')
    d = prepare(ds, tracker_sigma_m=load_bench(bench).tracker_sigma_m, tracker_source="bench")
    assert d.tracker_source == "bench" and d.tracker_sigma_m == pytest.approx(1.5e-4)
    assert d.floor_rms() > prepare(ds).floor_rms()
    from calib.config.loader import ProcedureError
    from calib.diagnosis.run import tracker_error

    assert tracker_error(None, bench) == {"tracker_sigma_m": 1.5e-4, "tracker_source": "bench"}
    assert tracker_error(3e-4, bench)["tracker_source"] == "option"
    with pytest.raises(ProcedureError, match="sigma_m: missing"):
        tracker_error(None, PATCH_BENCH)
    # out of its declared range: one line, exit 2
    res = runner.invoke(app, ["diagnose", str(path), "--out", str(out), "--tracker-sigma-mm", "-1"])
    assert res.exit_code == 2
    # a file with pose_std: its own, per configuration
    cfg = load_bench()
    plan = replace(_plan("ours"), poses=_plan("ours").poses[:12], samples_per_config=5)
    simulate_dataset(str(tmp_path / "ps.h5"), replace(cfg, sim=replace(cfg.sim, effects=EffectConfig(set(FLOOR), {}))),
                     plan, overwrite=True)
    d = prepare(read_dataset(str(tmp_path / "ps.h5")))
    assert d.tracker_source == "file" and d.tracker_sigma_m is None and d.sigma_pose.any()


def test_the_report_says_measured_only_when_measured_and_never_contradicts_itself():
    from calib.diagnosis.data import BURSTS, TO_MEASURE_NOISE, NoiseSource, assumed_noise
    from pirnet.geometry import SensorArray

    assumed = assumed_noise(SensorArray.grid(2, 2, 0.02, sensor_model="QMC5883L")).to_json()
    test = {"family": 0, "correction": "holm", "level": 1e-4, "ratio_above": 1.2}
    rep = {"floor_parts_T": {"sensor_noise": 3.5e-7, "tracker_pose": 0.0}, "noise_floor_T": 3.5e-7,
           "noise_source": assumed, "tracker_sigma_m": {"value": None, "source": "file"}, "selected": [],
           "unexplained": {"significant": True, "status": "unexplained", "pooled_significant": True,
                           "ratio_to_floor": 123.89, "p": 1e-9, "regions": [], "region_test": test}}
    s = floor_sentence(rep)
    assert "assumed: the QMC5883L's typical noise" in s and TO_MEASURE_NOISE in s
    assert "measured" not in s.replace(TO_MEASURE_NOISE, "").replace("nothing measured or declared it", "")
    verdict, left = verdict_lines(rep)
    assert "within the noise floor" not in verdict and "124× the noise floor" in verdict
    assert "still significant" in left
    rep["noise_source"] = NoiseSource("bursts", 2.5e-7, BURSTS).to_json()
    rep["tracker_sigma_m"] = {"value": 2.1e-4, "source": "estimated"}
    rep["floor_parts_T"]["tracker_pose"] = 2e-6
    rep["unexplained"] = {"significant": False, "status": "at_floor", "pooled_significant": False,
                          "ratio_to_floor": 0.97, "p": 0.3, "regions": [], "region_test": test}
    assert "measured from the scatter" in floor_sentence(rep) and "estimated from the data" in floor_sentence(rep)
    assert "0.21 mm per axis" in floor_sentence(rep)
    verdict, left = verdict_lines(rep)
    assert "within the noise floor" in verdict and "not significant" in left and "tracker" in left


def test_the_simulated_body_orientation_carries_the_trackers_error(tmp_path):
    """The recorded body quaternion and the recorded axis are one tracker measurement: a
    model that takes the axis from the body (magnetization_tilt) cannot undo the tracker's
    orientation error."""
    from pirnet.pose import quat_to_matrix

    cfg, ds = _simulate(tmp_path, "patch", {}, seed=13)
    axis_from_body = quat_to_matrix(ds.extras["body_quat_wxyz"])[:, :, 2]
    assert np.allclose(axis_from_body, ds.pose[:, 3:], atol=1e-9)
    # and the tracker's orientation error is there: the recorded axes are not the targets'
    target = ds.extras["target_pose"][:, 3:]
    ang = np.arccos(np.clip(np.sum(target * ds.pose[:, 3:], axis=1), -1, 1))
    assert 0.2 * cfg.sim.tracker_noise_rad < np.median(ang) < 5 * cfg.sim.tracker_noise_rad
