"""The finite magnet's correction as a compiled table (pirnet.finite_table): against magpylib
(value and central differences), and LM on the physics with the table in its core against
the exact magpylib remainder path."""

import dataclasses

import numpy as np
import pytest
from helpers import random_axes, random_poses

from pirnet import lm
from pirnet.augmented import Physics, finite_size_correction
from pirnet.dipole import dipole_field
from pirnet.finite_magnet import finite_magnet_field
from pirnet.finite_table import circumscribed_radius, finite_table
from pirnet.geometry import MagnetSpec, SensorArray

RING = MagnetSpec.paper_ring()
STACK = MagnetSpec.paper_capsule()
CYL = MagnetSpec("cylinder", 0.006, 0.0, 0.004, grade="N45")
ARR = SensorArray.grid(5, 5, 0.04)
NOISE = 0.25e-6


def sensors_around(rng, magnet, P, lo, hi):
    """P magnet poses and one sensor each at a distance in [lo, hi] m, random direction."""
    poses = np.c_[rng.uniform(-0.05, 0.05, (P, 3)), random_axes(rng, P)]
    pts = poses[:, :3] + random_axes(rng, P) * rng.uniform(lo, hi, P)[:, None]
    return poses, pts


def per_pose(fn, poses, pts):
    return np.stack([np.reshape(fn(poses[i], pts[i:i + 1]), 3) for i in range(poses.shape[0])])


@pytest.mark.parametrize("magnet", [RING, STACK, CYL], ids=["ring", "stack", "cylinder"])
@pytest.mark.parametrize("band", [(0.03, 0.04), (0.04, 0.1), (0.1, 0.35), (0.35, 2.0)])
def test_table_is_magpylib_at_random_poses(magnet, band):
    table = finite_table(magnet)
    assert table.a == pytest.approx(2 * circumscribed_radius(magnet))
    poses, pts = sensors_around(np.random.default_rng(0), magnet, 200, *band)
    ref = per_pose(lambda p, x: finite_size_correction(magnet, p, x), poses, pts)
    got = per_pose(table.correction, poses, pts)
    err = np.linalg.norm(got - ref, axis=-1)
    nrm = np.linalg.norm(ref, axis=-1)
    assert (nrm > 0).all()
    # the brief's bound is 1e-3 of the correction; beyond the workspace (the s → 0 rows,
    # where magpylib's correction is ~1e-5 of its field, itself rounded) 1e-3, ~1e-19 T
    assert (err <= (1e-5 if band[1] <= 0.35 else 1e-3) * nrm).all()
    assert err.max() < 1e-4 * NOISE
    # the correction is not negligible where the bound matters
    if band[0] <= 0.04 and magnet is RING:
        assert nrm.max() > 4 * NOISE


@pytest.mark.parametrize("magnet", [RING, STACK], ids=["ring", "stack"])
def test_table_jacobian_is_magpylibs_central_differences(magnet):
    """All six columns w.r.t. the ambient pose, the axis entering as û = u/|u| (magpylib's)."""
    def corr(p, x):  # magpylib's magnet minus the dipole, both at û
        q = np.array(p, dtype=float)
        q[3:] /= np.linalg.norm(q[3:])
        return finite_magnet_field(magnet, p, x) - dipole_field(q, x, magnet.nominal_moment_Am2)

    table = finite_table(magnet)
    poses, pts = sensors_around(np.random.default_rng(1), magnet, 60, 0.03, 0.08)
    poses[:, 3:] *= 1.3  # not unit: the û chain rule
    J = np.stack([table.correction(poses[i], pts[i:i + 1], jacobian=True)[1][0, 0] for i in range(60)])
    h = 1e-6
    Jfd = np.empty_like(J)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        Jfd[..., k] = (per_pose(corr, poses + d, pts) - per_pose(corr, poses - d, pts)) / (2 * h)
    for k in range(6):
        assert np.abs(J[..., k] - Jfd[..., k]).max() <= 1e-4 * np.abs(Jfd[..., k]).max(), k
    # the axis enters through its direction only
    assert np.abs(np.einsum("pak,pk->pa", J[..., 3:], poses[:, 3:])).max() <= 1e-9 * np.abs(J[..., 3:]).max()


def test_on_the_axis_and_covers():
    table = finite_table(RING)
    pose = np.array([0.01, -0.02, 0.0, 0.0, 0.0, 1.0])
    pts = np.array([[0.01, -0.02, 0.05], [0.01, -0.02, -0.07], [0.06, -0.02, 0.0]])
    ref = finite_size_correction(RING, pose, pts)
    F, J = table.correction(pose, pts, jacobian=True)
    np.testing.assert_allclose(F[0], ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    assert np.isfinite(J).all()
    assert table.covers(pose, pts)
    assert not table.covers(pose, np.array([[0.01, -0.02, 0.012]]))


class MagpylibRemainder:
    """The physics with finite_size as a magpylib remainder (the pre-table fast path): the
    core without the table, LM passes over Physics.remainder_magpylib."""

    def __init__(self, phys: Physics):
        self.phys, self.array, self.moment = phys, phys.array, phys.moment

    def compiled_core(self):
        return dataclasses.replace(self.phys.compiled_core(), finite=None, finite_scale=1.0, has_remainder=True)

    def remainder(self, poses):
        return self.phys.remainder_magpylib(poses)

    def field(self, poses):
        return self.phys.field(poses)

    def field_and_jacobian(self, poses):
        return self.phys.field_and_jacobian(poses)


def test_lm_with_the_table_recovers_predicts_poses_below_the_crlb():
    rng = np.random.default_rng(2)
    p = {"finite_size": np.zeros(0), "sensor_gain": rng.normal(scale=0.03, size=3 * ARR.n),
         "moment_scale": np.array([0.02])}
    phys = Physics(ARR, RING, p).for_localization()
    gt = random_poses(rng, 40, xy=(-0.05, 0.05), z=(0.04, 0.09))
    B = phys.predict(gt)  # magpylib, exact
    r = lm.solve(phys, B, noise_T=NOISE)
    assert r.converged.all()
    sd = np.sqrt(np.einsum("pii->pi", r.cov)[:, :3])
    err = np.abs(r.pose[:, :3] - gt[:, :3])
    assert (err < 1e-3 * sd).all(), (err / sd).max()
    # the magpylib remainder path lands on the same poses; the dipole core alone does not
    m = lm.solve(MagpylibRemainder(phys), B, noise_T=NOISE)
    assert np.abs(m.pose[:, :3] - r.pose[:, :3]).max() < 1e-3 * sd.min()
    core = lm.solve(Physics(ARR, RING, {k: v for k, v in p.items() if k != "finite_size"}), B, noise_T=NOISE)
    assert np.abs(core.pose[:, :3] - gt[:, :3]).max() > 100 * err.max()
