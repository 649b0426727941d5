"""calib diagnose: the augmented physics, the fitting, and blind checks on withheld effects."""

import json
import re

import numpy as np
import pytest
from helpers import random_poses
from typer.testing import CliRunner

from calib.cli import app
from calib.diagnosis.data import DiagnosisData
from calib.diagnosis.files import PhysicsFileError, load_physics
from calib.diagnosis.fit import column_space, jacobian, max_canonical_correlation
from calib.diagnosis.selftest import run_self_test
from pirnet.augmented import Context, Physics
from pirnet.dipole import dipole_field, dipole_field_and_jacobian
from pirnet.geometry import MagnetSpec, SensorArray

ARR = SensorArray.grid(3, 3, 0.05, full_scale_T=8e-4)
RING = MagnetSpec.paper_ring()
runner = CliRunner()


WORKSPACE = {"xy": (-0.05, 0.05), "z": (0.06, 0.12)}  # over the 3 × 3 array, 5 cm pitch


def test_no_effects_is_the_dipole_and_effects_do_what_they_say():
    P = random_poses(0, 20, **WORKSPACE)
    ref = dipole_field(P, ARR.positions, RING.nominal_moment_Am2)
    phys = Physics(ARR, RING, {})
    np.testing.assert_allclose(phys.predict(P), ref, rtol=1e-13)
    g = np.random.default_rng(1).normal(scale=0.02, size=(9, 3))
    np.testing.assert_allclose(Physics(ARR, RING, {"sensor_gain": g.ravel()}).predict(P), ref * (1 + g), rtol=1e-12)
    o = np.random.default_rng(2).normal(scale=1e-6, size=(9, 3))
    np.testing.assert_allclose(Physics(ARR, RING, {"sensor_offset": o.ravel()}).predict(P), ref + o, rtol=1e-12)
    np.testing.assert_allclose(Physics(ARR, RING, {"moment_scale": np.array([0.03])}).predict(P), 1.03 * ref,
                               rtol=1e-12)
    t = np.array([1e-3, -2e-3, 5e-4])
    shifted = Physics(ARR, RING, {"array_pose": np.r_[t, 0, 0, 0]}).predict(P)
    np.testing.assert_allclose(shifted, dipole_field(P, ARR.positions + t, RING.nominal_moment_Am2), rtol=1e-12)
    # the axial magnet offset moves the magnetic centre along the axis
    off = Physics(ARR, RING, {"magnet_offset": np.array([1e-3])}, roll_known=False).predict(P)
    Q = P.copy()
    Q[:, :3] += 1e-3 * P[:, 3:]
    np.testing.assert_allclose(off, dipole_field(Q, ARR.positions, RING.nominal_moment_Am2), rtol=1e-12)


def test_tilt_needs_the_roll_and_rotates_the_axis_in_the_body_frame():
    P = random_poses(0, 5, **WORKSPACE)
    from pirnet.pose import axis_to_quat

    ctx = Context.from_quats(axis_to_quat(P[:, 3:]))
    phys = Physics(ARR, RING, {"magnetization_tilt": np.array([np.tan(np.radians(3.0)), 0.0])})
    mp = phys.magnet_pose(P, ctx)
    ang = np.degrees(np.arccos(np.clip(np.sum(mp[:, 3:] * P[:, 3:], axis=1), -1, 1)))
    np.testing.assert_allclose(ang, 3.0, atol=1e-9)
    assert "magnetization_tilt" not in phys.for_localization().params


def test_pose_jacobian_of_the_augmented_model_matches_the_dipole():
    P = random_poses(0, 6, **WORKSPACE)
    _, J = dipole_field_and_jacobian(P, ARR.positions, RING.nominal_moment_Am2)
    _, Ja = Physics(ARR, RING, {}).field_and_jacobian(P)
    assert np.max(np.abs(Ja - J)) < 1e-6 * np.max(np.abs(J))


def _data(P, B):
    w = np.ones_like(B) / 1e-7
    return DiagnosisData(None, B, w, 1e-7 * np.ones_like(B), 1e-7 * np.ones_like(B), np.zeros_like(B),
                         P, Context(), [(np.arange(len(P)), np.arange(len(P)))])


class _DS:
    def __init__(self):
        self.array, self.magnet = ARR, RING


def test_structured_jacobian_equals_plain_finite_differences():
    P = random_poses(0, 8, **WORKSPACE)
    d = _data(P, dipole_field(P, ARR.positions, RING.nominal_moment_Am2))
    d.ds = _DS()
    phys = Physics(ARR, RING, {"sensor_position": np.zeros(27)})
    J = jacobian(phys, "sensor_position", d, np.arange(8))
    h = 1e-6
    for k in (0, 4, 13, 26):
        x = np.zeros(27)
        x[k] = h
        fd = (Physics(ARR, RING, {"sensor_position": x}).predict(P)
              - Physics(ARR, RING, {"sensor_position": -x}).predict(P)) / (2 * h) / 1e-7
        np.testing.assert_allclose(J[:, k], fd.ravel(), rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_declared_confounds_are_collinear():
    P = random_poses(0, 40, **WORKSPACE)
    d = _data(P, dipole_field(P, ARR.positions, RING.nominal_moment_Am2))
    d.ds = _DS()
    base = Physics(ARR, RING, {})
    idx = np.arange(40)
    sp = {e: column_space(base, e, d, idx) for e in ("moment_scale", "sensor_gain", "background",
                                                     "sensor_offset", "magnet_offset")}
    assert max_canonical_correlation(sp["moment_scale"], sp["sensor_gain"]) > 0.999
    assert max_canonical_correlation(sp["background"], sp["sensor_offset"]) > 0.999
    assert max_canonical_correlation(sp["moment_scale"], sp["magnet_offset"]) < 0.9


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    """A realistic simulated run (the default bench) and a second one, held out, from the same
    bench (same hidden truth) with another plan."""
    from dataclasses import replace

    from calib.config.bench import load_bench
    from calib.config.plan import grid_plan_poses, load_plan
    from calib.sim.simulate import simulate_dataset

    tmp = tmp_path_factory.mktemp("diag")
    cfg = load_bench()
    plan = replace(load_plan(), samples_per_config=10,
                   poses=grid_plan_poses((-0.08, 0.08, 4), (-0.08, 0.08, 4), (0.06, 0.14, 4), 1,
                                         (30, 150), seed=3))
    other = replace(plan, poses=grid_plan_poses((-0.07, 0.07, 4), (-0.07, 0.07, 4), (0.065, 0.135, 3), 1,
                                                (30, 150), seed=9))
    a, b = tmp / "run.h5", tmp / "test.h5"
    simulate_dataset(str(a), cfg, plan)
    simulate_dataset(str(b), cfg, other)
    out = tmp / "diag"
    res = runner.invoke(app, ["diagnose", str(a), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return a, b, out


def test_diagnose_writes_the_documented_files(bench_run):
    _, _, out = bench_run
    d = json.loads((out / "diagnosis.json").read_text())
    assert d["schema"] == "pirnet-diagnosis/1"
    for key in ("noise_floor_T", "selected", "effects", "final", "unexplained", "where"):
        assert key in d
    names = [e["name"] for e in d["effects"]]
    assert len(names) == 13 and "ferromagnetic" in names
    for e in d["effects"]:
        assert {"name", "significant", "explained_fraction", "heldout_rms_before_T", "heldout_rms_after_T",
                "params", "confounded_with"} <= set(e)
    for k in ("heldout_rms_before_T", "heldout_rms_after_T"):
        assert d["final"][k] > 0
    for k in ("pose_error_before_mm", "pose_error_after_mm"):
        assert {"mean", "std"} <= set(d["final"][k])
    assert {"significant", "ratio_to_floor", "where", "p", "attributed_T"} <= set(d["unexplained"])
    # the file records the tracker's scatter: the floor takes it from there, per configuration
    assert d["tracker_sigma_m"]["source"] == "file" and d["tracker_sigma_m"]["value"] is None
    assert d["floor_parts_T"]["tracker_pose"] > 0
    assert all(0.0 <= e["p"] <= 1.0 for e in d["effects"] if e["applicable"])
    assert {"per_sensor_rms_T", "per_axis_rms_T", "by_height"} <= set(d["where"])
    assert len(d["where"]["per_sensor_rms_T"]) == 25
    # the default bench's dominant effects are found, and the gap closes to near the floor
    assert "magnetization_tilt" in d["selected"]
    assert {"sensor_gain", "sensor_misalignment"} & set(d["selected"])
    assert d["final"]["heldout_rms_after_T"] < 0.1 * d["final"]["heldout_rms_before_T"]
    assert d["final"]["pose_error_after_mm"]["mean"] < 0.5 * d["final"]["pose_error_before_mm"]["mean"]
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3
    assert not re.search(r"(src|href)=['\"]https?://", html)  # self-contained


def test_physics_localizes_held_out_data_better(bench_run, tmp_path):
    _, test, out = bench_run
    plain, aug = tmp_path / "plain.json", tmp_path / "aug.json"
    assert runner.invoke(app, ["localize", str(test), "--json", str(plain)]).exit_code == 0
    res = runner.invoke(app, ["localize", str(test), "--physics", str(out / "physics.json"), "--json", str(aug)])
    assert res.exit_code == 0, res.output
    p, a = json.loads(plain.read_text()), json.loads(aug.read_text())
    assert a["pos_err_mm"]["mean"] < 0.5 * p["pos_err_mm"]["mean"]
    assert a["ori_err_deg"]["mean"] < 0.5 * p["ori_err_deg"]["mean"]


def test_physics_from_another_array_is_refused(bench_run, tmp_path):
    run, _, out = bench_run
    other = SensorArray.grid(4, 4, 0.04)
    with pytest.raises(PhysicsFileError, match="another sensor array"):
        load_physics(out / "physics.json", other, RING)
    # the diagnosis records what a transfer to another run needs (tests/test_physics_transfer.py)
    from calib.data.dataset import read_dataset
    from calib.diagnosis.files import physics_for_dataset
    from pirnet.augmented import EFFECT_KINDS

    doc = json.loads((out / "physics.json").read_text())
    ds = read_dataset(str(run))
    assert (doc["array_id"], doc["magnet_id"], doc["n_sensors"]) == (ds.attrs["array_id"], ds.attrs["magnet_id"], 25)
    assert doc["effect_kinds"] == {e: EFFECT_KINDS[e] for e in doc["effects"]}
    assert physics_for_dataset(out / "physics.json", ds).dropped == []
    # another magnet: its effects are not applied (a note says so), the sensors' still are
    ds.attrs["magnet_id"] = "capsule-1"
    tr = physics_for_dataset(out / "physics.json", ds)
    assert "magnetization_tilt" in tr.dropped and len(tr.notes) == 1
    assert set(tr.physics.params) == {e for e in doc["effects"] if EFFECT_KINDS[e] != "magnet"} != set()
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PhysicsFileError, match="not a JSON file"):
        load_physics(bad, other, RING)


@pytest.mark.parametrize("case", ["noise only", "sensor_gain", "magnetization_tilt",
                                  "outside the catalog: cross-axis non-linearity",
                                  "patch: noise only", "patch: sensor_gain"])
def test_self_test_cases(case):
    (row,) = run_self_test(quick=True, only=[case])
    assert row["passed"], row


@pytest.mark.slow
def test_full_self_test_passes():
    rows = run_self_test(quick=False)
    failed = [r for r in rows if not r["passed"]]
    assert not failed, failed
