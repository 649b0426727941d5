"""The finite-magnet builder against magpylib built by hand, and against the point dipole."""

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pirnet.dipole import dipole_field
from pirnet.finite_magnet import finite_magnet_field, has_finite_model
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.pose import axis_to_quat, quat_to_matrix

ARR = SensorArray.grid(5, 5, 0.04)
RING = MagnetSpec.paper_ring()
CAPSULE = MagnetSpec.paper_capsule()  # four Ø3 × 1 mm discs


def by_hand(magnet, pose, points, scale=1.0):
    """magpylib, one source per element, each placed by hand."""
    R = quat_to_matrix(axis_to_quat(pose[3:]))
    r_in, r_out, h = magnet.inner_diameter_m / 2, magnet.outer_diameter_m / 2, magnet.length_m
    B = np.zeros((len(points), 3))
    for k in range(magnet.count):
        zc = (k - (magnet.count - 1) / 2) * h
        pol = (0, 0, magnet.remanence * scale)
        src = (magpy.magnet.CylinderSegment(polarization=pol, dimension=(r_in, r_out, h, 0, 360)) if r_in > 0
               else magpy.magnet.Cylinder(polarization=pol, dimension=(2 * r_out, h)))
        src.position = pose[:3] + R @ [0.0, 0.0, zc]
        src.orientation = Rotation.from_matrix(R)
        B += src.getB(points)
    return B


POSES = np.array([[0.01, -0.02, 0.03, 0.6, 0.0, 0.8],
                  [-0.03, 0.02, 0.05, 0.0, -0.6, -0.8],
                  [0.0, 0.0, 0.04, 0.0, 0.0, 1.0]])


@pytest.mark.parametrize("magnet", [RING, CAPSULE], ids=["ring", "stack"])
def test_builder_is_magpylib_and_batches_over_poses(magnet):
    B = finite_magnet_field(magnet, POSES, ARR.positions, 1.02)
    assert B.shape == (3, 25, 3)
    for p, b in zip(POSES, B):
        np.testing.assert_allclose(b, by_hand(magnet, p, ARR.positions, 1.02), rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(finite_magnet_field(magnet, POSES[0], ARR.positions), B[0] / 1.02, rtol=1e-12)


@pytest.mark.parametrize("magnet", [RING, CAPSULE], ids=["ring", "stack"])
def test_far_field_is_the_dipole_and_near_field_is_not(magnet):
    size = max(magnet.outer_diameter_m, magnet.length_m * magnet.count)
    for dist, close in ((60 * size, True), (1.5 * size, False)):
        pose = np.array([0.0, 0.0, dist, 0.6, 0.0, 0.8])
        pts = np.array([[0.0, 0.0, 0.0], [dist / 3, 0.0, 0.0], [0.0, -dist / 2, 0.0]])
        fin = finite_magnet_field(magnet, pose, pts)
        dip = dipole_field(pose, pts, magnet.nominal_moment_Am2)
        rel = np.max(np.linalg.norm(fin - dip, axis=1) / np.linalg.norm(dip, axis=1))
        if close:
            assert rel < 1e-3, rel  # the octupole term, ∝ (size / r)², is all that is left
        else:
            assert rel > 1e-2, rel


def test_only_solids_of_revolution_have_a_finite_model():
    assert has_finite_model(RING) and has_finite_model(CAPSULE)
    sphere = MagnetSpec("sphere", 0.005, 0.0, 0.005)
    assert not has_finite_model(sphere)
    with pytest.raises(ValueError, match="no finite-size model"):
        finite_magnet_field(sphere, POSES, ARR.positions)
