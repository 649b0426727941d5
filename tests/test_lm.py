"""The 5-DoF LM solver recovers known poses and reports honest uncertainties."""

import numpy as np
import pytest
from helpers import random_axes, random_poses, random_rotations

from pirnet import lm
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray

MOMENT = MagnetSpec.paper_ring().nominal_moment_Am2
SIGMA = 2e-7


@pytest.fixture(scope="module")
def model():
    return DipoleModel(SensorArray.grid(5, 5, 0.04), MOMENT)


def test_noise_free_cold_start_recovers_exactly(model):
    rng = np.random.default_rng(0)
    gt = random_poses(rng, 400)
    # the poles and the equator exactly, where a polar/azimuth parameterisation breaks
    gt[:6, 3:] = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]
    r = lm.solve(model, model.field(gt))
    assert r.converged.all()
    assert np.max(np.linalg.norm(r.pose[:, :3] - gt[:, :3], axis=1)) < 1e-9
    assert np.max(np.linalg.norm(r.pose[:, 3:] - gt[:, 3:], axis=1)) < 1e-8
    np.testing.assert_allclose(np.linalg.norm(r.pose[:, 3:], axis=1), 1.0, atol=1e-12)


def test_noisy_errors_match_the_cramer_rao_bound(model):
    rng = np.random.default_rng(1)
    gt = random_poses(rng, 3000)
    B = model.field(gt) + rng.normal(size=(3000, 25, 3)) * SIGMA
    r = lm.solve(model, B, noise_T=SIGMA)
    assert r.noise_known and r.converged.mean() >= 0.995
    err = r.pose[:, :3] - gt[:, :3]
    ratio = np.median(np.linalg.norm(err, axis=1)) / np.median(r.pos_std_m)
    assert 0.5 < ratio < 1.2
    # the position covariance is calibrated: Mahalanobis² of the error is χ²(3), mean 3
    m2 = np.einsum("pi,pij,pj->p", err, np.linalg.inv(r.pos_cov), err)
    assert 2.7 < m2.mean() < 3.3
    # the reduced χ² of a correct model with known noise is ≈ 1
    assert 0.9 < np.median(r.reduced_chi2) < 1.1
    np.testing.assert_allclose(np.median(r.rms_T), SIGMA, rtol=0.1)


def test_unknown_noise_scales_covariance_by_residual(model):
    rng = np.random.default_rng(2)
    gt = random_poses(rng, 500)
    B = model.field(gt) + rng.normal(size=(500, 25, 3)) * SIGMA
    known = lm.solve(model, B, noise_T=SIGMA)
    unknown = lm.solve(model, B)
    np.testing.assert_allclose(known.pose, unknown.pose, atol=1e-12)
    assert not unknown.noise_known
    np.testing.assert_allclose(np.median(unknown.pos_std_m / known.pos_std_m), 1.0, atol=0.1)


def test_background_and_moment_scale_are_estimated_jointly(model):
    rng = np.random.default_rng(3)
    gt = random_poses(rng, 300)
    bg = np.array([25e-6, -8e-6, 45e-6])
    B = 1.08 * model.field(gt) + bg + rng.normal(size=(300, 25, 3)) * SIGMA
    plain = lm.solve(model, B, noise_T=SIGMA)
    opts = lm.LMOptions(estimate_background=True, estimate_scale=True)
    r = lm.solve(model, B, noise_T=SIGMA, options=opts)
    assert r.converged.all() and r.cov.shape[1:] == (9, 9)
    np.testing.assert_allclose(np.median(r.background, axis=0), bg, atol=0.3e-6)
    np.testing.assert_allclose(np.median(r.scale), 1.08, atol=0.005)
    e_aug = np.median(np.linalg.norm(r.pose[:, :3] - gt[:, :3], axis=1))
    e_plain = np.median(np.linalg.norm(plain.pose[:, :3] - gt[:, :3], axis=1))
    assert e_aug < 0.5e-3 < e_plain


def test_background_in_sensor_axes_with_rotated_sensors():
    rng = np.random.default_rng(4)
    arr0 = SensorArray.grid(5, 5, 0.04)
    ang = rng.normal(scale=0.3, size=(25, 3))
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_rotvec(ang).as_matrix()
    model = DipoleModel(SensorArray(arr0.positions, rot), MOMENT)
    gt = random_poses(rng, 100)
    bg = np.array([10e-6, 20e-6, -30e-6])
    B = model.field(gt) + model.array.to_sensor_axes(np.broadcast_to(bg, (25, 3)))
    r = lm.solve(model, B, options=lm.LMOptions(estimate_background=True))
    assert np.max(np.linalg.norm(r.pose[:, :3] - gt[:, :3], axis=1)) < 1e-8
    np.testing.assert_allclose(r.background, np.broadcast_to(bg, (100, 3)), atol=1e-12)


def test_masked_readings_are_ignored(model):
    rng = np.random.default_rng(5)
    gt = random_poses(rng, 200)
    B = model.field(gt) + rng.normal(size=(200, 25, 3)) * SIGMA
    valid = np.ones((200, 25), bool)
    bad = np.array([rng.choice(25, 3, replace=False) for _ in range(200)])
    for p in range(200):
        B[p, bad[p]] = 800e-6  # saturated / garbage
        valid[p, bad[p]] = False
    masked = lm.solve(model, B, noise_T=SIGMA, valid=valid)
    naive = lm.solve(model, B, noise_T=SIGMA)
    e_m = np.linalg.norm(masked.pose[:, :3] - gt[:, :3], axis=1)
    e_n = np.linalg.norm(naive.pose[:, :3] - gt[:, :3], axis=1)
    assert np.median(e_m) < 0.5e-3 and np.median(e_n) > 2e-3
    assert (masked.n_valid == 66).all()


def test_warm_start_is_used_and_cheaper(model):
    rng = np.random.default_rng(6)
    gt = random_poses(rng, 100)
    B = model.field(gt) + rng.normal(size=(100, 25, 3)) * SIGMA
    cold = lm.solve(model, B, noise_T=SIGMA)
    x0 = gt.copy()
    x0[:, :3] += 0.5e-3
    warm = lm.solve(model, B, noise_T=SIGMA, x0=x0)
    np.testing.assert_allclose(warm.pose, cold.pose, atol=1e-9)
    assert warm.iterations.mean() < cold.iterations.mean()
    # single frame with a warm start
    one = lm.solve(model, B[7], noise_T=SIGMA, x0=x0[7])
    np.testing.assert_allclose(one.pose[0], cold.pose[7], atol=1e-9)
    # a wrong warm start falls back to the cold-start seeds
    far = x0.copy()
    far[:, :3] = [0.0, 0.0, 0.5]
    far[:, 3:] = -gt[:, 3:]
    fb = lm.solve(model, B, noise_T=SIGMA, x0=far)
    np.testing.assert_allclose(fb.pose, cold.pose, atol=1e-9)


def test_generic_driver_takes_the_same_iterates(model):
    rng = np.random.default_rng(7)
    gt = random_poses(rng, 50)
    B = 1.03 * model.field(gt) + 5e-6 + rng.normal(size=(50, 25, 3)) * SIGMA
    opts = lm.LMOptions(estimate_background=True, estimate_scale=True)
    fast = lm.solve(model, B, noise_T=SIGMA, options=opts)
    gen = lm.solve(model, B, noise_T=SIGMA, options=opts, force_generic=True)
    np.testing.assert_array_equal(fast.iterations, gen.iterations)
    np.testing.assert_allclose(gen.pose, fast.pose, rtol=0, atol=1e-15)
    np.testing.assert_allclose(gen.cov, fast.cov, rtol=1e-9)


def test_any_sensor_layout():
    """A non-grid layout: 11 sensors at scattered places and heights, rotated."""
    rng = np.random.default_rng(8)
    pos = np.column_stack([rng.uniform(-0.07, 0.07, 11), rng.uniform(-0.07, 0.07, 11),
                           rng.uniform(-0.01, 0.01, 11)])
    rot = random_rotations(3, 11)
    model = DipoleModel(SensorArray(pos, rot), 0.3)
    gt = random_poses(rng, 200)
    B = model.field(gt) + rng.normal(size=(200, 11, 3)) * SIGMA
    r = lm.solve(model, B, noise_T=SIGMA)
    e = np.linalg.norm(r.pose[:, :3] - gt[:, :3], axis=1)
    assert r.converged.mean() >= 0.99
    assert np.median(e / r.pos_std_m) < 1.5


def test_compiled_tangent_basis_is_the_pose_convention():
    from pirnet.lm_steps import tangent_basis_1
    from pirnet.pose import tangent_basis

    rng = np.random.default_rng(9)
    u = random_axes(rng, 500)
    u[:6] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]]
    e1, e2 = tangent_basis(u)
    for i in range(len(u)):
        b = tangent_basis_1(*u[i])
        np.testing.assert_allclose(b[:3], e1[i], atol=1e-15)
        np.testing.assert_allclose(b[3:], e2[i], atol=1e-15)


def test_normal_equations_and_covariance_kernels_against_numpy(model):
    """The pose-only normal matrix (unrolled in registers) and the in-place SPD inverse are
    JᵀW²J, JᵀW²r and (JᵀW²J)⁻¹ computed plainly, with a masked reading left out."""
    from pirnet.dipole import dipole_field_and_jacobian
    from pirnet.lm_steps import _build, _invert_spd, tangent_basis_1

    rng = np.random.default_rng(7)
    x = random_poses(rng, 1)[0]
    F, J = dipole_field_and_jacobian(x[None], model.array.positions, MOMENT, None)
    F, J = F[0], J[0]
    bm = (F + rng.normal(size=F.shape) * SIGMA).ravel()
    w = np.full(bm.size, 1 / SIGMA)
    w[7] = 0.0
    A, g, r = np.empty((5, 5)), np.empty(5), np.empty(5)
    cost, ss, nv = _build(F, J, x, bm, w, np.zeros((1, 3, 3)), False, False, False, r, A, g)
    e = np.array(tangent_basis_1(*x[3:6])).reshape(2, 3)
    Jt = np.concatenate([J[..., :3], J[..., 3:] @ e.T], axis=-1).reshape(-1, 5) * w[:, None]
    res = (F.ravel() - bm) * w
    np.testing.assert_allclose(A, Jt.T @ Jt, rtol=1e-12)
    np.testing.assert_allclose(g, Jt.T @ res, rtol=1e-10, atol=1e-12 * np.abs(Jt.T @ res).max())
    assert nv == bm.size - 1 and cost == pytest.approx(0.5 * res @ res, rel=1e-12)
    assert ss == pytest.approx(np.sum((F.ravel() - bm)[w > 0] ** 2), rel=1e-12)
    cov = np.empty((5, 5))
    _invert_spd(A, cov)
    np.testing.assert_allclose(cov, np.linalg.inv(A), rtol=1e-9)
    for n in (1, 3, 9):
        M = rng.normal(size=(n, n))
        S, out = M @ M.T + 0.1 * np.eye(n), np.empty((n, n))
        _invert_spd(S, out)
        np.testing.assert_allclose(out, np.linalg.inv(S), rtol=1e-9, atol=1e-12)
    _invert_spd(np.diag([1.0, 0.0, 1.0]), out := np.empty((3, 3)))
    assert np.isnan(out).all()  # singular: unobservable, never a number


def test_a_single_frame_is_the_batch_path_bit_for_bit(model):
    """solve() of one frame (N, 3) takes one compiled call (solve_frame); its result is the
    general path's for the same frame as a batch of one (P = 1), every field bit for bit —
    scalar and per-reading noise, unknown noise, masked and non-finite readings, a warm start,
    the background and moment scale estimated, a model with a static reading."""
    from pirnet.augmented import Physics

    rng = np.random.default_rng(11)
    gt = random_poses(rng, 6)
    B = model.field(gt) + rng.normal(size=(6, 25, 3)) * SIGMA
    mask = np.ones((25, 3), bool)
    mask[3] = False
    bad = B[4].copy()
    bad[7, 1] = np.nan
    bad[9, 0] = np.inf
    sig = np.full((25, 3), SIGMA)
    sig[5] *= 3
    phys = Physics(model.array, MagnetSpec.paper_ring(), {"sensor_offset": rng.normal(scale=1e-6, size=75),
                                                          "sensor_gain": rng.normal(scale=0.01, size=75)})
    assert phys.compiled_core().static_reading_flat() is not None  # the seeds subtract its offsets
    cases = [(model, B[0], {"noise_T": SIGMA}), (model, B[1], {}), (model, B[2], {"noise_T": sig}),
             (model, B[3], {"noise_T": SIGMA, "valid": mask}), (model, B[3], {"noise_T": SIGMA, "valid": mask[:, 0]}),
             (model, bad, {"noise_T": SIGMA}), (model, B[5], {"noise_T": SIGMA, "x0": gt[5]}),
             (model, B[0] + 2e-6, {"noise_T": SIGMA, "options": lm.LMOptions(estimate_background=True,
                                                                              estimate_scale=True)})]
    cases.append((phys, phys.field(gt[0]) + rng.normal(size=(25, 3)) * SIGMA, {"noise_T": SIGMA}))
    for m, b, kw in cases:
        one = lm.solve(m, b, **kw)
        kb = dict(kw)
        for k in ("valid", "x0"):
            if k in kb:
                kb[k] = np.asarray(kb[k])[None]
        ref = lm.solve(m, b[None], **kb)
        for f in ("pose", "iterations", "converged", "cost", "rms_T", "cov", "basis", "n_valid", "background", "scale"):
            a, r = getattr(one, f), getattr(ref, f)
            if r is None:
                assert a is None
            else:
                np.testing.assert_array_equal(a, r, err_msg=f)
        assert one.noise_known == ref.noise_known
    assert lm.solve(model, B[0], noise_T=SIGMA).converged.all()


def test_readings_of_another_array_are_refused(model):
    """The compiled kernels index the readings by the model's sensors: readings of another
    number of sensors are refused before any of them runs."""
    for shape in ((24, 3), (3, 26, 3), (25, 2), (75,)):
        with pytest.raises(ValueError, match="25 sensors"):
            lm.solve(model, np.zeros(shape))
