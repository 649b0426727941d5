"""The simulated plant: each effect does what it says, and nothing else."""

import math

import magpylib as magpy
import numpy as np
import pytest

from calib.config.bench import load_bench
from calib.config.sim import EFFECTS, EffectConfig
from calib.sim.plant import Plant
from pirnet.dipole import dipole_field
from pirnet.geometry import MagnetSpec, SensorArray

ARR = SensorArray.grid(5, 5, 0.04, full_scale_T=8e-4, lsb_T=1e-4 / 3000)
RING = MagnetSpec.paper_ring()
POSE = np.array([0.01, -0.02, 0.09, 0.6, 0.0, 0.8])


def plant(*effects, seed=5, **params):
    return Plant(ARR, RING, EffectConfig(set(effects), params), seed=seed)


def test_no_effects_is_the_point_dipole_exactly():
    p = plant()
    p.set_magnet_pose_array(POSE)
    ref = dipole_field(POSE, ARR.positions, RING.nominal_moment_Am2)
    np.testing.assert_allclose(p.ideal_reading(0.0), ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(p.true_magnet_pose(), POSE, atol=1e-15)


def test_finite_size_is_magpylib_ring_and_tends_to_the_dipole():
    p = plant("finite_size")
    p.set_magnet_pose_array(POSE)
    near = p.ideal_reading(0.0)
    ring = magpy.magnet.CylinderSegment(polarization=(0, 0, RING.remanence),
                                        dimension=(0.0025, 0.005, 0.010, 0, 360))
    from scipy.spatial.transform import Rotation

    from pirnet.pose import axis_to_quat, quat_to_matrix

    ring.rotate(Rotation.from_matrix(quat_to_matrix(axis_to_quat(POSE[3:]))), anchor=(0, 0, 0))
    ring.move(POSE[:3])
    np.testing.assert_allclose(near, ring.getB(ARR.positions), rtol=1e-10, atol=1e-15)
    far = POSE.copy()
    far[2] = 0.6
    p.set_magnet_pose_array(far)
    d = dipole_field(far, ARR.positions, RING.nominal_moment_Am2)
    assert np.max(np.abs(p.ideal_reading(0.0) - d)) < 2e-3 * np.max(np.abs(d))


def test_sensor_model_gain_misalignment_offset():
    p = plant("sensor_gain", "sensor_misalignment", "sensor_offset", sensor_gain={"sigma": 0.05})
    p.set_magnet_pose_array(POSE)
    B = dipole_field(POSE, ARR.positions, RING.nominal_moment_Am2)
    local = np.einsum("nji,nj->ni", p.true_rotations, B)
    np.testing.assert_allclose(p.ideal_reading(0.0), p.gain * local + p.offset, rtol=1e-12)
    assert 0.02 < np.std(p.gain) < 0.08
    ang = [math.degrees(math.acos((np.trace(R) - 1) / 2)) for R in p.true_rotations]
    assert 0.5 < np.median(ang) < 4.0  # σ 1° per axis → |angle| ~ 1.5°


def test_magnetization_tilt_has_the_configured_angle():
    p = plant("magnetization_tilt", magnetization_tilt={"angle_deg": 4.0})
    p.set_magnet_pose_array(POSE)
    true = p.true_magnet_pose()
    ang = math.degrees(math.acos(np.clip(true[3:] @ POSE[3:], -1, 1)))
    assert ang == pytest.approx(4.0, abs=1e-9)
    np.testing.assert_allclose(true[:3], POSE[:3])


def test_moment_scale_and_temperature_drift_scale_the_field():
    p = plant("moment_scale", "temperature_drift", moment_scale={"sigma": 0.05},
              temperature_drift={"rate_C_per_h": 10.0})
    p.set_magnet_pose_array(POSE)
    ref = dipole_field(POSE, ARR.positions, RING.nominal_moment_Am2)
    np.testing.assert_allclose(p.ideal_reading(0.0), p.moment_factor * ref, rtol=1e-12)
    one_hour = p.ideal_reading(3600.0)
    np.testing.assert_allclose(one_hour, p.moment_factor * ref * (1 - 0.0012 * 10.0), rtol=1e-12)
    assert p.temperature_C(3600.0) == pytest.approx(23.0 + 10.0)


def test_ferromagnetic_is_an_induced_dipole_proportional_to_volume():
    a = plant("ferromagnetic", ferromagnetic={"volume_m3": 2e-6})
    b = plant("ferromagnetic", ferromagnetic={"volume_m3": 4e-6})
    base = plant()
    for p in (a, b, base):
        p.set_magnet_pose_array(POSE)
    da = a.ideal_reading(0.0) - base.ideal_reading(0.0)
    db = b.ideal_reading(0.0) - base.ideal_reading(0.0)
    assert np.max(np.abs(da)) > 1e-9
    np.testing.assert_allclose(db, 2 * da, rtol=1e-9)
    # largest on the sensors nearest the object (x = +0.14 m side)
    near = np.argsort(np.linalg.norm(ARR.positions - [0.14, -0.03, 0], axis=1))[:3]
    assert np.linalg.norm(da[near], axis=1).min() > np.median(np.linalg.norm(da, axis=1))


def test_adc_quantizes_saturates_and_flags_overflow():
    p = plant("adc")
    close = np.array([0.0, 0.0, 0.025, 0.0, 0.0, 1.0])  # far beyond ±8 G on the centre sensor
    p.set_magnet_pose_array(close)
    counts, over, _ = p.sample_counts(0.0)
    ideal = p.ideal_reading(0.0)
    fs = 8e-4 / (1e-4 / 3000)
    assert over[12] and np.abs(counts[12]).max() == fs
    ok = ~np.any(np.abs(ideal / (1e-4 / 3000)) > fs, axis=1)
    assert not over[ok].any()
    np.testing.assert_array_equal(counts[ok], np.rint(ideal[ok] / (1e-4 / 3000)).astype(np.int16))


def test_noise_has_the_configured_sigma_and_background_needs_no_magnet():
    p = plant("sensor_noise", "background")
    p.set_magnet_pose_array(POSE)
    p.set_magnet_present(False)
    s = np.array([p.sample_tesla(0.01 * k)[0] for k in range(400)])
    assert s.std(axis=0).mean() == pytest.approx(2.5e-7, rel=0.1)
    np.testing.assert_allclose(s.mean(axis=0), np.broadcast_to(p.background_T, (25, 3)), atol=1e-7)


def test_truth_is_reproducible_and_independent_of_other_effects():
    a = plant("sensor_gain", seed=9)
    b = plant("sensor_gain", seed=9)
    c = plant("sensor_gain", "moment_scale", "array_pose", seed=9)
    np.testing.assert_array_equal(a.gain, b.gain)
    np.testing.assert_array_equal(a.gain, c.gain)
    assert not np.array_equal(a.gain, plant("sensor_gain", seed=10).gain)


def test_default_bench_turns_on_the_realistic_effects():
    cfg = load_bench()
    on = cfg.sim.effects.enabled
    assert {"finite_size", "sensor_gain", "array_pose", "magnetization_tilt", "adc"} <= on
    assert "moving_ferromagnetic" not in on
    assert set(cfg.sim.effects.params) == set(EFFECTS)


def test_batched_readings_are_the_per_pose_readings_with_every_static_effect():
    on = {"finite_size", "moment_scale", "magnetization_tilt", "magnet_offset", "sensor_offset", "sensor_gain",
          "sensor_misalignment", "sensor_position", "array_pose", "background", "temperature_drift",
          "ferromagnetic", "saturation", "cross_axis_nonlinearity"}
    p = plant(*on, seed=3)
    rng = np.random.default_rng(4)
    poses = np.column_stack([rng.uniform(-0.06, 0.06, (5, 2)), rng.uniform(0.05, 0.12, 5), rng.normal(size=(5, 3))])
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    p.set_magnet_pose_array(POSE)
    one_by_one = []
    for q in poses:
        p.set_magnet_pose_array(q)
        one_by_one.append(p.ideal_reading(900.0))
    p.set_magnet_pose_array(POSE)
    before = p.ideal_reading(900.0)
    batched = p.readings_at(poses, 900.0)
    np.testing.assert_allclose(batched, np.array(one_by_one), rtol=1e-12, atol=1e-20)
    np.testing.assert_array_equal(p.ideal_reading(900.0), before)  # the plant's own pose is untouched
    assert np.max(np.abs(batched - dipole_field(poses, ARR.positions, RING.nominal_moment_Am2))) > 1e-6


def test_tracker_registration_is_a_transform():
    from pirnet.pose import quat_to_matrix
    from pirnet.rigid import Transform

    reg = Transform.from_rotvec([0.1, -0.3, 1.2], [0.2, -0.1, -0.8])
    p = Plant(ARR, RING, EffectConfig(set()), tracker_to_array=reg)
    p.set_magnet_pose_array(POSE)
    pos_tr, q_tr = p.body_pose_tracker()
    np.testing.assert_allclose(reg.apply(pos_tr), POSE[:3], atol=1e-15)
    np.testing.assert_allclose((reg.R @ quat_to_matrix(q_tr))[:, 2], POSE[3:], atol=1e-14)
    with pytest.raises(TypeError, match="Transform"):
        Plant(ARR, RING, tracker_to_array=(np.eye(3), np.zeros(3)))


def test_effects_study_scores_each_effect_under_its_catalog_name():
    from calib.config.plan import Plan, grid_plan_poses
    from calib.sim.effects_study import effect_contributions

    cfg = load_bench()
    plan = Plan("tiny", grid_plan_poses((-0.06, 0.06, 2), (-0.06, 0.06, 2), (0.07, 0.11, 2), 1, (30.0, 150.0), seed=2),
                samples_per_config=4, settle_s=0.1, background=("before", "after"), background_samples=8)
    rows = {r["scenario"]: r for r in effect_contributions(cfg, plan)}
    others = sorted(cfg.sim.effects.enabled - {"sensor_noise", "adc"})
    assert list(rows) == (["all effects", "noise + ADC only"] + [f"only {e}" for e in others]
                          + [f"all but {e}" for e in others])
    assert {"only moment_scale", "only ferromagnetic", "only background", "only temperature_drift"} <= set(rows)
    # the tilt is what the dipole model cannot see: it reappears as the orientation error
    assert rows["only magnetization_tilt"]["ori_err_deg"]["mean"] == pytest.approx(5.5, abs=0.3)
    assert rows["noise + ADC only"]["pos_err_mm"]["mean"] < 0.2
    assert rows["all but magnetization_tilt"]["ori_err_deg"]["mean"] < 0.5 * rows["all effects"]["ori_err_deg"]["mean"]


# ----------------------------------------------------------------------------- what no catalog models


def test_each_chip_has_its_own_cubic_response_of_either_sign():
    p = plant("chip_cubic_response", chip_cubic_response={"sigma": 0.05})
    ref = plant()
    p.set_magnet_pose_array(POSE)
    ref.set_magnet_pose_array(POSE)
    b0, b = ref.ideal_reading(0.0), p.ideal_reading(0.0)
    np.testing.assert_allclose(b - b0, p.cubic * b0 ** 3 / p.full_scale_T ** 2, rtol=1e-9, atol=1e-18)
    assert (p.cubic > 0).any() and (p.cubic < 0).any() and p.cubic.shape == (25, 3)


def test_each_chips_axes_are_sheared_not_turned():
    p = plant("chip_nonorthogonality", chip_nonorthogonality={"sigma_deg": 1.0})
    S = p.shear
    np.testing.assert_array_equal(S, np.swapaxes(S, 1, 2))  # symmetric: no rotation part
    assert np.all(np.diagonal(S, axis1=1, axis2=2) == 0)  # no gain part
    assert 0.3 < np.degrees(np.std(S[:, 0, 1])) < 2.0
    ref = plant()
    p.set_magnet_pose_array(POSE)
    ref.set_magnet_pose_array(POSE)
    b0 = ref.ideal_reading(0.0)
    np.testing.assert_allclose(p.ideal_reading(0.0), np.einsum("nab,nb->na", np.eye(3) + S, b0), rtol=1e-12)


def test_a_non_uniform_magnet_is_a_quadrupole_that_turns_with_the_body():
    """±ε·m at ±d across the axis: the moment and centre unchanged (its part falls off one
    power faster than the dipole's), and a turn of the body about the magnet's axis moves it."""
    from calib.sim.plant import body_rotation
    from pirnet.pose import rotvec_to_matrix

    p = plant("magnet_multipole")
    far = np.array([[0.0, 0.0, 0.3, 0.0, 0.0, 1.0]])
    near = np.array([[0.0, 0.0, 0.06, 0.0, 0.0, 1.0]])
    rel = []
    for pose in (near, far):
        extra = p.readings_at(pose) - dipole_field(pose, ARR.positions, RING.nominal_moment_Am2)
        rel.append(np.abs(extra).max() / np.abs(dipole_field(pose, ARR.positions, RING.nominal_moment_Am2)).max())
    assert 1e-3 < rel[0] < 0.05 and rel[1] < 0.4 * rel[0]  # ∝ d/r: five times further, five times weaker
    R = body_rotation(near[:, 3:])
    turned = R @ rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))  # the same axis, another roll
    a, b = p.readings_at(near, body_R=R), p.readings_at(near, body_R=turned)
    assert np.abs(a - b).max() > 0.5 * np.abs(a - dipole_field(near, ARR.positions, RING.nominal_moment_Am2)).max()


def test_the_remainder_bench_is_the_default_bench_plus_three_effects_outside_the_catalog():
    from calib.sim.effects import outside_catalog

    rem, default = load_bench("procedures/bench/sim-remainder.toml"), load_bench()
    added = set(rem.sim.effects.enabled) - set(default.sim.effects.enabled)
    assert added == {"chip_cubic_response", "chip_nonorthogonality", "magnet_multipole"}
    assert set(outside_catalog(added)) == added and rem.sim.seed == default.sim.seed
    # the older effects' hidden truth is the same plant draw (same seed, new draws come after)
    a, b = Plant(ARR, RING, default.sim.effects, seed=3), Plant(ARR, RING, rem.sim.effects, seed=3)
    np.testing.assert_array_equal(a.gain, b.gain)
    np.testing.assert_array_equal(a.sensor_displacement, b.sensor_displacement)
