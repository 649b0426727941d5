"""The simulated plant: each effect does what it says, and nothing else."""

import math

import magpylib as magpy
import numpy as np
import pytest

from calib.config.bench import load_bench
from calib.sim.plant import EFFECTS, EffectConfig, Plant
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


def test_moment_error_and_temperature_scale_the_field():
    p = plant("moment_error", "temperature", moment_error={"sigma": 0.05},
              temperature={"rate_C_per_h": 10.0})
    p.set_magnet_pose_array(POSE)
    ref = dipole_field(POSE, ARR.positions, RING.nominal_moment_Am2)
    np.testing.assert_allclose(p.ideal_reading(0.0), p.moment_factor * ref, rtol=1e-12)
    one_hour = p.ideal_reading(3600.0)
    np.testing.assert_allclose(one_hour, p.moment_factor * ref * (1 - 0.0012 * 10.0), rtol=1e-12)
    assert p.temperature_C(3600.0) == pytest.approx(23.0 + 10.0)


def test_soft_iron_is_an_induced_dipole_proportional_to_volume():
    a = plant("soft_iron", soft_iron={"volume_m3": 2e-6})
    b = plant("soft_iron", soft_iron={"volume_m3": 4e-6})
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
    p = plant("sensor_noise", "ambient")
    p.set_magnet_pose_array(POSE)
    p.set_magnet_present(False)
    s = np.array([p.sample_tesla(0.01 * k)[0] for k in range(400)])
    assert s.std(axis=0).mean() == pytest.approx(2.5e-7, rel=0.1)
    np.testing.assert_allclose(s.mean(axis=0), np.broadcast_to(p.ambient_T, (25, 3)), atol=1e-7)


def test_truth_is_reproducible_and_independent_of_other_effects():
    a = plant("sensor_gain", seed=9)
    b = plant("sensor_gain", seed=9)
    c = plant("sensor_gain", "moment_error", "array_pose", seed=9)
    np.testing.assert_array_equal(a.gain, b.gain)
    np.testing.assert_array_equal(a.gain, c.gain)
    assert not np.array_equal(a.gain, plant("sensor_gain", seed=10).gain)


def test_default_bench_turns_on_the_realistic_effects():
    cfg = load_bench()
    on = cfg.sim.effects.enabled
    assert {"finite_size", "sensor_gain", "array_pose", "magnetization_tilt", "adc"} <= on
    assert "moving_soft_iron" not in on
    assert set(cfg.sim.effects.params) == set(EFFECTS)
