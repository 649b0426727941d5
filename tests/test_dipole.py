"""The dipole forward model: against magpylib, torch, finite differences, Maxwell."""

import magpylib as magpy
import numpy as np
import pytest
import torch
from helpers import random_poses, random_rotations

from pirnet.dipole import dipole_field, dipole_field_and_jacobian, dipole_field_torch
from pirnet.geometry import MagnetSpec, SensorArray

WORKSPACE = {"z": (0.02, 0.14)}  # down to 2 cm above the array: the near field too


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def test_matches_magpylib_dipole(rng):
    arr = SensorArray.grid(5, 5, 0.04)
    poses = random_poses(rng, 40, **WORKSPACE)
    moment = 0.62
    B = dipole_field(poses, arr.positions, moment)
    for p, b in zip(poses, B):
        ref = magpy.misc.Dipole(moment=moment * p[3:], position=p[:3]).getB(arr.positions)
        # magpylib uses the CODATA µ0, which differs from 4π·1e-7 by ~5e-10 relative
        assert np.max(np.abs(b - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_nominal_moment_matches_finite_ring_far_away():
    mag = MagnetSpec.paper_ring()
    ring = magpy.magnet.CylinderSegment(
        polarization=(0, 0, mag.remanence),
        dimension=(mag.inner_diameter_m / 2, mag.outer_diameter_m / 2, mag.length_m, 0, 360),
    )
    obs = np.array([[0.3, 0.1, 0.4], [0.0, 0.0, 0.5], [0.45, -0.2, 0.05]])
    ref = ring.getB(obs)
    B = dipole_field(np.array([0, 0, 0, 0, 0, 1.0]), obs, mag.nominal_moment_Am2)
    assert np.max(np.abs(B - ref) / np.linalg.norm(ref, axis=1, keepdims=True)) < 2e-3
    # and the dipole is measurably wrong near the magnet: the reason the bench needs PIRNet
    near = np.array([[0.0, 0.0, 0.012]])
    rel = np.linalg.norm(dipole_field(np.array([0, 0, 0, 0, 0, 1.0]), near, mag.nominal_moment_Am2)
                         - ring.getB(near)) / np.linalg.norm(ring.getB(near))
    assert rel > 0.05


def test_sensor_rotations_give_readings_in_sensor_axes(rng):
    arr = SensorArray.grid(3, 4, 0.03)
    rot = random_rotations(rng, arr.n)
    pose = random_poses(rng, 3, **WORKSPACE)
    b_arr = dipole_field(pose, arr.positions, 0.3)
    b_sen = dipole_field(pose, arr.positions, 0.3, rot)
    np.testing.assert_allclose(b_sen, np.einsum("nji,pnj->pni", rot, b_arr), rtol=0, atol=1e-18)
    # and the field magnitude is frame-independent
    np.testing.assert_allclose(np.linalg.norm(b_sen, axis=-1), np.linalg.norm(b_arr, axis=-1), rtol=1e-12)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_torch_agrees_with_numpy(rng, dtype, tol):
    arr = SensorArray.grid(5, 5, 0.04)
    rot = random_rotations(rng, arr.n)
    poses = random_poses(rng, 64, **WORKSPACE)
    ref = dipole_field(poses, arr.positions, 0.62, rot)
    out = dipole_field_torch(torch.tensor(poses, dtype=dtype), arr.positions, 0.62, rot)
    assert out.dtype == dtype and out.shape == ref.shape
    assert np.max(np.abs(out.double().numpy() - ref)) <= tol * np.max(np.abs(ref))
    # per-pose moments broadcast the same way
    moments = rng.uniform(0.1, 1.0, 64)
    ref_m = dipole_field(poses, arr.positions, moments)
    out_m = dipole_field_torch(torch.tensor(poses), arr.positions, torch.tensor(moments))
    np.testing.assert_allclose(out_m.numpy(), ref_m, rtol=1e-12, atol=0)


def test_jacobian_against_finite_differences(rng):
    arr = SensorArray.grid(5, 5, 0.04)
    rot = random_rotations(rng, arr.n)
    poses = random_poses(rng, 12, **WORKSPACE)
    _, J = dipole_field_and_jacobian(poses, arr.positions, 0.62, rot)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        fd = (dipole_field(poses + d, arr.positions, 0.62, rot)
              - dipole_field(poses - d, arr.positions, 0.62, rot)) / (2 * h)
        scale = np.max(np.abs(fd), axis=(1, 2), keepdims=True) + 1e-30
        assert np.max(np.abs(J[..., k] - fd) / scale) < 1e-6, k


def test_jacobian_against_autograd(rng):
    arr = SensorArray.grid(5, 5, 0.04)
    rot = random_rotations(rng, arr.n)
    poses = random_poses(rng, 6, **WORKSPACE)
    _, J = dipole_field_and_jacobian(poses, arr.positions, 0.62, rot)
    for p, Jp in zip(poses, J):
        ja = torch.autograd.functional.jacobian(
            lambda x: dipole_field_torch(x, arr.positions, 0.62, rot), torch.tensor(p)
        ).numpy()
        np.testing.assert_allclose(Jp, ja, rtol=1e-10, atol=1e-12 * np.abs(ja).max())


def test_zero_divergence_and_curl_off_source(rng):
    """∂B/∂r = −∂B/∂s: its trace is ∇·B and its antisymmetric part is ∇×B."""
    obs = rng.uniform(-0.1, 0.1, size=(50, 3))
    obs[:, 2] = np.abs(obs[:, 2]) + 0.02
    pose = np.array([0.01, -0.02, -0.01, 0.0, 0.6, 0.8])
    _, J = dipole_field_and_jacobian(pose, obs, 0.62)
    grad = -J[:, :, :3]  # grad[i, a, b] = ∂B_a/∂r_b at observer i
    scale = np.max(np.abs(grad), axis=(1, 2))
    assert np.max(np.abs(np.trace(grad, axis1=1, axis2=2)) / scale) < 1e-12
    assert np.max(np.abs(grad - grad.transpose(0, 2, 1)).max(axis=(1, 2)) / scale) < 1e-12
    # the same from finite differences of the field, independent of the analytic Jacobian
    h = 1e-6
    div = np.zeros(len(obs))
    for b in range(3):
        d = np.zeros(3)
        d[b] = h
        div += (dipole_field(pose, obs + d, 0.62)[:, b] - dipole_field(pose, obs - d, 0.62)[:, b]) / (2 * h)
    assert np.max(np.abs(div) / scale) < 1e-6


def test_batch_shapes_and_moment_linearity(rng):
    arr = SensorArray.grid(2, 3, 0.02)
    poses = random_poses(rng, 24, **WORKSPACE).reshape(4, 6, 6)
    B = dipole_field(poses, arr.positions, 0.5)
    assert B.shape == (4, 6, 6, 3)
    np.testing.assert_allclose(dipole_field(poses, arr.positions, 1.5), 3 * B, rtol=1e-12, atol=1e-18)
    # reversing the axis reverses the field
    flipped = poses.copy()
    flipped[..., 3:] *= -1
    np.testing.assert_allclose(dipole_field(flipped, arr.positions, 0.5), -B, rtol=1e-12, atol=1e-18)
