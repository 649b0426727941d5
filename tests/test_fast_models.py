"""The compiled fast paths of LM: the augmented physics as an effective dipole with analytic
Jacobian, PIRNet-in-the-Loop by passes over a linearised ΔB, and the relative multi-start
acceptance rule."""

import numpy as np
import pytest
import torch
from helpers import random_poses, random_rotations

from pirnet import lm
from pirnet.augmented import Physics
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import NetConfig, PIRNet
from pirnet.pirnet_model import PIRNetModel
from pirnet.scaling import Scaling

ARR = SensorArray.grid(5, 5, 0.04)
RING = MagnetSpec.paper_ring()
MOMENT = RING.nominal_moment_Am2
WORKSPACE = {"xy": (-0.06, 0.06), "z": (0.07, 0.12)}
SMALL = dict(channels=16, stem_channels=8, blocks=1, mlp_hidden=16)
FS = 800e-6


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def effect_params(rng) -> dict:
    N = ARR.n
    return {
        "background": np.array([20e-6, -12e-6, 35e-6]),
        "sensor_offset": rng.normal(scale=3e-6, size=3 * N),
        "sensor_gain": rng.normal(scale=0.03, size=3 * N),
        "sensor_misalignment": rng.normal(scale=0.02, size=3 * N),
        "sensor_position": rng.normal(scale=1e-3, size=3 * N),
        "array_pose": np.r_[1e-3, -2e-3, 0.5e-3, 0.01, -0.02, 0.015],
        "moment_scale": np.array([0.03]),
        "finite_size": np.zeros(0),
        "ferromagnetic": np.r_[0.09, 0.05, -0.03, np.log(2e-6)],
        "saturation": np.array([0.08]),
    }


def physics_with(effects, seed=0) -> Physics:
    rng = np.random.default_rng(seed)
    allp = effect_params(rng)
    bg = rng.normal(scale=30e-6, size=(ARR.n, 3))
    return Physics(ARR, RING, {e: allp[e] for e in effects}, full_scale_T=FS, background_reading=bg)


EFFECTS = ["background", "sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position",
           "array_pose", "moment_scale", "finite_size", "ferromagnetic", "saturation"]


@pytest.mark.parametrize("effects", [[], *[[e] for e in EFFECTS], EFFECTS], ids=lambda e: "+".join(e) or "dipole")
def test_compiled_physics_is_predict_with_its_jacobian(effects):
    phys = physics_with(effects)
    near = {"xy": (-0.04, 0.04), "z": (0.03, 0.05)}  # where the finite magnet differs from a dipole
    poses = random_poses(np.random.default_rng(1), 6, **(near if "finite_size" in effects else WORKSPACE))
    core = phys.compiled_core()
    assert core is not None and not core.has_remainder and phys.remainder(poses) is None
    assert (core.finite is not None) == ("finite_size" in effects)
    F, J = core.field_and_jacobian(poses)
    ref = phys.predict(poses)
    # finite_size is tabulated (tests/test_finite_table.py: ~1e-5 of the correction): allow
    # 1e-4 of the correction's largest value, else rounding
    fin = 0.0
    if "finite_size" in effects:
        fin = np.abs(ref - physics_with([e for e in effects if e != "finite_size"]).predict(poses)).max()
        assert fin > 1e-3 * np.abs(ref).max()
    assert np.abs(F - ref).max() <= 1e-12 * np.abs(ref).max() + 1e-4 * fin
    # against central differences of the whole model (the generic reference path)
    _, Jfd = phys.field_and_jacobian(poses, h_pos=1e-6, h_ax=1e-6)
    for k in range(6):
        scale = np.abs(Jfd[..., k]).max()
        assert np.abs(J[..., k] - Jfd[..., k]).max() <= 2e-6 * scale, k
    # the effect is really there (not a dipole in disguise)
    if effects:
        dip = DipoleModel(ARR, MOMENT).field(poses)
        assert np.abs(ref - dip).max() > 1e-3 * np.abs(dip).max()


def test_compiled_jacobian_against_torch_autograd_of_the_effective_dipole():
    """An independent route: the effective dipole (true sensors, gain, ferro) in torch."""
    from pirnet.dipole import dipole_field_torch
    from pirnet.geometry import MU0

    phys = physics_with(["sensor_gain", "sensor_misalignment", "sensor_position", "ferromagnetic", "moment_scale"])
    pos, rot = phys.sensors()
    p = phys.params
    M = MOMENT * 1.03
    q = torch.tensor(p["ferromagnetic"][:3])
    c = float(np.exp(p["ferromagnetic"][3])) / MU0
    g = torch.tensor(1.0 + p["sensor_gain"].reshape(-1, 3))

    def model(x):
        B = dipole_field_torch(x, pos, M)
        bq = dipole_field_torch(x, q[None], M)[..., 0, :]
        m_ind = c * bq
        src = torch.cat([q, m_ind / m_ind.norm()])
        B = B + dipole_field_torch(src, pos, m_ind.norm())
        return torch.einsum("nji,nj->ni", torch.tensor(rot), B) * g

    poses = random_poses(np.random.default_rng(2), 3, **WORKSPACE)
    F, J = phys.compiled_core().field_and_jacobian(poses)
    for i in range(3):
        x = torch.tensor(poses[i])
        Jt = torch.autograd.functional.jacobian(model, x).numpy()
        np.testing.assert_allclose(F[i], model(x).detach().numpy(), rtol=1e-11, atol=1e-20)
        assert np.abs(J[i] - Jt).max() <= 1e-10 * np.abs(Jt).max()


def test_physics_lm_recovers_known_poses_on_the_fast_path():
    phys = physics_with([e for e in EFFECTS if e != "finite_size"]).for_localization()
    gt = random_poses(np.random.default_rng(3), 60, **WORKSPACE)
    B = phys.predict(gt)
    r = lm.solve(phys, B, noise_T=1e-7)
    assert r.converged.all()
    assert np.abs(r.pose[:, :3] - gt[:, :3]).max() < 1e-9
    assert np.abs(r.pose[:, 3:] - gt[:, 3:]).max() < 1e-8
    # one frame, cold, on the same path
    one = lm.solve(phys, B[5], noise_T=1e-7)
    np.testing.assert_allclose(one.pose[0], r.pose[5], atol=1e-12)
    # the generic driver (central differences over predict) lands on the same poses
    g = lm.solve(phys, B[:10] + np.random.default_rng(4).normal(size=B[:10].shape) * 1e-7, noise_T=1e-7,
                 force_generic=True)
    f = lm.solve(phys, B[:10] + np.random.default_rng(4).normal(size=B[:10].shape) * 1e-7, noise_T=1e-7)
    assert np.abs(f.pose[:, :3] - g.pose[:, :3]).max() < 1e-9
    np.testing.assert_allclose(f.cov, g.cov, rtol=1e-4)


def test_finite_size_in_the_core_reaches_the_full_models_poses():
    """finite_size is tabulated in the core (pirnet.finite_table): no remainder, no passes,
    and LM lands on magpylib's poses (tests/test_finite_table.py: the magpylib remainder path)."""
    phys = physics_with(["finite_size", "sensor_gain"]).for_localization()
    assert phys.remainder(np.zeros((1, 6))) is None and not phys.compiled_core().has_remainder
    gt = random_poses(np.random.default_rng(5), 6, xy=(-0.04, 0.04), z=(0.04, 0.07))
    B = phys.predict(gt)
    without = lm.solve(physics_with(["sensor_gain"]), B, noise_T=1e-7)  # the dipole core
    r = lm.solve(phys, B, noise_T=1e-7)
    assert r.converged.all()
    assert np.abs(r.pose[:, :3] - gt[:, :3]).max() < 1e-8
    assert np.abs(without.pose[:, :3] - gt[:, :3]).max() > 100 * np.abs(r.pose[:, :3] - gt[:, :3]).max()


def random_head_model(scale, dtype=torch.float64, variant="full", kernel=True, sensor_linear=False):
    torch.manual_seed(3)
    net = PIRNet(NetConfig(variant=variant, kernel_channels=kernel, sensor_linear=sensor_linear, **SMALL))
    torch.nn.init.normal_(net.head.weight, std=scale)
    torch.nn.init.normal_(net.head.bias, std=scale)
    if sensor_linear:
        torch.nn.init.normal_(net.sensor_lin, std=scale / 100)
    return PIRNetModel(ARR, MOMENT, net, Scaling(), dtype=dtype)


@pytest.mark.parametrize("variant", ["full", "no-gate", "no-gate-concat", "no-physics", "full+sensor"])
@pytest.mark.parametrize("kernel", [False, True])
def test_delta_jacobian_by_linearity_is_jacfwd(variant, kernel):
    sensor = variant.endswith("+sensor")
    m = random_head_model(5.0, variant=variant.removesuffix("+sensor"), kernel=kernel, sensor_linear=sensor)
    poses = random_poses(np.random.default_rng(6), 5, **WORKSPACE)
    d, J = m.delta_and_jacobian(poses)
    with torch.no_grad():
        Jr, dr = m._jac(torch.as_tensor(poses))
    assert np.abs(d).max() > 1e-3 * np.abs(m.base.field(poses)).max()
    np.testing.assert_allclose(d, dr.numpy(), rtol=0, atol=1e-13 * np.abs(d).max())
    np.testing.assert_allclose(J, Jr.numpy(), rtol=0, atol=1e-13 * np.abs(J).max())


def test_the_per_sensor_term_is_each_chips_own_linear_map_and_starts_at_zero():
    """ΔB_i = κ s · W_i (B_sim,i / s) = κ W_i B_sim,i: a chip's 3 × 3 response error in its own
    axes, whatever the frame; added to a trained network it changes nothing until trained."""
    from pirnet.network import SENSOR_LINEAR_SCALE, with_sensor_linear

    m = random_head_model(5.0)
    grown = with_sensor_linear(m.net)
    poses = random_poses(np.random.default_rng(8), 4, **WORKSPACE)
    np.testing.assert_array_equal(PIRNetModel(ARR, MOMENT, grown, Scaling()).delta(poses), m.delta(poses))
    torch.nn.init.zeros_(grown.head.weight)
    torch.nn.init.zeros_(grown.head.bias)
    W = np.random.default_rng(9).normal(scale=0.02, size=(5, 5, 3, 3))
    with torch.no_grad():
        grown.sensor_lin.copy_(torch.as_tensor(W) / SENSOR_LINEAR_SCALE)
    lin = PIRNetModel(ARR, MOMENT, grown, Scaling())
    Bs = m.base.field(poses)  # (P, 25, 3), each sensor in its own axes
    want = Scaling().delta_rel * np.einsum("nab,pnb->pna", W.reshape(25, 3, 3), Bs)
    np.testing.assert_allclose(lin.delta(poses), want, rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("base", ["dipole", "physics"])
def test_loop_is_the_full_models_stationary_point(base):
    """Passes over the linearised ΔB end where the generic driver on the full model ends."""
    m = random_head_model(2.0)
    if base == "physics":
        phys = physics_with(["sensor_gain", "sensor_misalignment", "ferromagnetic"]).for_localization()
        m = PIRNetModel(ARR, MOMENT, m.net, Scaling(), base=phys)
    rng = np.random.default_rng(7)
    gt = random_poses(rng, 24, **WORKSPACE)
    Bc = m.field(gt)
    rel = np.sqrt((m.delta(gt) ** 2).mean() / (Bc ** 2).mean())
    assert 0.01 < rel < 0.1  # a fine-tuned-looking correction: a few % of the field
    B = Bc + rng.normal(size=Bc.shape) * 5e-8
    fast = lm.solve(m, B, noise_T=5e-8)
    gen = lm.solve(m, B, noise_T=5e-8, force_generic=True)
    assert fast.converged.all() and gen.converged.all()
    assert np.abs(fast.pose[:, :3] - gen.pose[:, :3]).max() < 1e-6
    assert np.abs(fast.pose[:, 3:] - gen.pose[:, 3:]).max() < 1e-6
    np.testing.assert_allclose(fast.cost, gen.cost, rtol=1e-6)
    np.testing.assert_allclose(fast.cov, gen.cov, rtol=1e-4, atol=1e-6 * np.abs(gen.cov).max())
    # the core alone is off: the passes did the work, and the iterations count them all
    core = lm.solve(m.base, B, noise_T=5e-8)
    assert np.median(np.linalg.norm(core.pose[:, :3] - gt[:, :3], axis=1)) > 10 * np.median(
        np.linalg.norm(fast.pose[:, :3] - gt[:, :3], axis=1))
    assert (fast.iterations > core.iterations).all()
    # warm start at the previous frame's solution (consecutive frames): the same poses
    step = gt.copy()
    step[:, :3] += 0.3e-3
    Bs = m.field(step)
    warm = lm.solve(m, Bs, noise_T=5e-8, x0=fast.pose)
    assert np.abs(warm.pose[:, :3] - step[:, :3]).max() < 1e-8
    one = lm.solve(m, Bs[3], noise_T=5e-8, x0=fast.pose[3])
    np.testing.assert_allclose(one.pose[0], warm.pose[3], atol=1e-9)


EXACT = lm.LMOptions(chord_radius=0.0, pass_tol=1e-12, max_passes=10, ftol=1e-15)


def counting(m):
    """Count the poses of each kind of remainder evaluation (linearisations, values)."""
    n = {"linearised": 0, "value": 0}
    full, value = m.remainder, m.remainder_value

    def f(x):
        n["linearised"] += len(x)
        return full(x)

    def v(x):
        n["value"] += len(x)
        return value(x)

    m.remainder, m.remainder_value = f, v
    return n


@pytest.mark.parametrize("data", ["matched", "mismatched"])
def test_chord_passes_land_on_the_exact_passes(data):
    """Value and chord passes (ΔB's value alone, with no Jacobian / the Jacobian of an earlier
    linearisation) end within ≪ the CRLB of passes that re-linearise at every step, run to a
    tolerance far below the default (the chord's bias and the stopping tolerance together)."""
    m = random_head_model(2.0)
    rng = np.random.default_rng(21)
    gt = random_poses(rng, 30, **WORKSPACE)
    Bc = m.field(gt)
    rel = np.sqrt((m.delta(gt) ** 2).mean() / (Bc ** 2).mean())
    assert 0.01 < rel < 0.1
    if data == "mismatched":  # a per-reading gain error the model does not have: r ≫ noise
        Bc = Bc * (1 + 0.03 * rng.normal(size=(25, 3)))
    B = Bc + rng.normal(size=Bc.shape) * 5e-8
    n = counting(m)
    exact = lm.solve(m, B, noise_T=5e-8, options=EXACT)
    assert n["value"] == 0
    n["linearised"] = 0
    fast = lm.solve(m, B, noise_T=5e-8)
    assert exact.converged.all() and fast.converged.all()
    if data == "mismatched":
        assert np.median(fast.reduced_chi2) > 50
    # fewer linearisations than evaluations: chords and values did part of the work
    assert n["linearised"] < n["value"] and n["linearised"] <= 2 * gt.shape[0]
    dp = np.linalg.norm(fast.pose[:, :3] - exact.pose[:, :3], axis=1)
    da = np.linalg.norm(fast.pose[:, 3:] - exact.pose[:, 3:], axis=1)
    assert (dp < 1e-3 * exact.pos_std_m).all() and dp.max() < 1e-6
    assert (da < 1e-3 * exact.ori_std_rad).all()
    np.testing.assert_allclose(fast.cov, exact.cov, rtol=1e-3, atol=1e-6 * np.abs(exact.cov).max())


def test_a_cold_frame_costs_one_linearisation():
    """Values until the pose is close, one linearisation, then chords (a confirming pass is a
    value, one network row); the reference re-linearises at every pass."""
    m = random_head_model(2.0)
    rng = np.random.default_rng(22)
    gt = random_poses(rng, 8, **WORKSPACE)
    B = m.field(gt) + rng.normal(size=(8, 25, 3)) * 5e-8
    n = counting(m)
    for i in range(8):
        assert lm.solve(m, B[i], noise_T=5e-8).converged.all()
    fast = dict(n)
    n["linearised"] = n["value"] = 0
    for i in range(8):
        lm.solve(m, B[i], noise_T=5e-8, options=lm.LMOptions(chord_radius=0.0))
    assert fast["linearised"] == 8  # one network call of 6 rows per frame
    assert 2 * 8 <= fast["value"] <= 4 * 8
    assert n["value"] == 0 and n["linearised"] >= 2 * 8


def test_tangent_plane_jacobian_and_value_path():
    """5 tangent directions give J·(I − u uᵀ) (the LM's projection) and the value path ΔB."""
    m = random_head_model(5.0)
    poses = random_poses(np.random.default_rng(23), 5, **WORKSPACE)
    d, J = m.delta_and_jacobian(poses)
    d5, J5 = m.delta_and_jacobian(poses, axis_tangent=True)
    u = poses[:, 3:] / np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    Jp = J.copy()
    Jp[..., 3:] -= np.einsum("pnak,pk,pl->pnal", J[..., 3:], u, u)
    np.testing.assert_array_equal(d5, d)
    np.testing.assert_allclose(J5, Jp, rtol=0, atol=1e-13 * np.abs(J).max())
    assert np.abs(J - Jp).max() > 1e-3 * np.abs(J).max()  # the radial part was there and is gone
    eager = PIRNetModel(m.array, m.moment, m.net, m.scaling, inference="eager")  # torch throughout
    np.testing.assert_allclose(m.delta(poses), eager.delta(poses), rtol=0, atol=1e-14 * np.abs(d).max())
    r = m.remainder_value(poses)
    assert r.reading_jac is None and r.field is None
    np.testing.assert_allclose(r.reading, d, rtol=0, atol=1e-14 * np.abs(d).max())


def test_untrained_pirnet_is_the_dipole_on_the_fast_path():
    net = PIRNet(NetConfig(**SMALL))  # zero head: ΔB ≡ 0
    m = PIRNetModel(ARR, MOMENT, net, Scaling())
    d = DipoleModel(ARR, MOMENT)
    gt = random_poses(np.random.default_rng(8), 20, **WORKSPACE)
    B = d.field(gt) + np.random.default_rng(9).normal(size=(20, 25, 3)) * 1e-7
    a, b = lm.solve(m, B, noise_T=1e-7), lm.solve(d, B, noise_T=1e-7)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-15)


# ----------------------------------------------------------------------------- acceptance


def mismatched_frames(n=200, gain=0.05, seed=10):
    """Dipole frames read through a per-sensor gain error (model error ≫ noise)."""
    rng = np.random.default_rng(seed)
    gt = random_poses(rng, n, **WORKSPACE)
    g = 1 + gain * rng.normal(size=(25, 3))
    return gt, DipoleModel(ARR, MOMENT).field(gt) * g + rng.normal(size=(n, 25, 3)) * 1e-7


def test_mismatched_data_costs_what_matched_data_costs():
    d = DipoleModel(ARR, MOMENT)
    gt, B = mismatched_frames()
    matched = lm.solve(d, d.field(gt) + np.random.default_rng(11).normal(size=B.shape) * 1e-7, noise_T=1e-7)
    rel = lm.solve(d, B, noise_T=1e-7)
    old = lm.solve(d, B, noise_T=1e-7, options=lm.LMOptions(residual_accept=0.0, agree_rtol=0.0))
    assert np.median(rel.reduced_chi2) > 100  # no start reaches the χ² rule
    assert np.median(rel.iterations) <= np.median(matched.iterations) + 2
    assert np.median(old.iterations) > 2 * np.median(rel.iterations)  # every start ran
    # the extra starts found nothing better
    np.testing.assert_allclose(rel.cost, old.cost, rtol=1e-6)
    np.testing.assert_allclose(rel.pose, old.pose, atol=1e-7)  # the same minimum, to its ftol
    # the generic driver applies the same rule
    gen = lm.solve(d, B[:40], noise_T=1e-7, force_generic=True)
    np.testing.assert_array_equal(gen.iterations, rel.iterations[:40])


def test_agreement_rule_stops_at_the_second_start():
    d = DipoleModel(ARR, MOMENT)
    gt, B = mismatched_frames(60)
    only_agree = lm.LMOptions(residual_accept=0.0)
    two = lm.solve(d, B, noise_T=1e-7, options=only_agree)
    three = lm.solve(d, B, noise_T=1e-7, options=lm.LMOptions(residual_accept=0.0, agree_rtol=0.0))
    one = lm.solve(d, B, noise_T=1e-7, options=lm.LMOptions(n_starts=2, residual_accept=0.0, agree_rtol=0.0))
    np.testing.assert_array_equal(two.iterations, one.iterations)  # the 2nd start agreed: no 3rd
    assert (three.iterations >= two.iterations).all() and (three.iterations > two.iterations).mean() > 0.9


def test_first_converged_start_with_infinite_chi2_accept():
    d = DipoleModel(ARR, MOMENT)
    gt, B = mismatched_frames(50)
    r = lm.solve(d, B, noise_T=1e-7, x0=gt, options=lm.LMOptions(chi2_accept=np.inf, residual_accept=0.0,
                                                                  agree_rtol=0.0))
    one = lm.solve(d, B, noise_T=1e-7, x0=gt, options=lm.LMOptions(n_starts=1, chi2_accept=np.inf))
    np.testing.assert_array_equal(r.iterations, one.iterations)


def test_a_wrong_basin_is_not_accepted():
    """A start converged in a wrong basin leaves most of the field unexplained: rejected,
    the seeds follow."""
    d = DipoleModel(ARR, MOMENT)
    gt, B = mismatched_frames(40, gain=0.05)
    far = gt.copy()
    far[:, :3] = [0.0, 0.0, 0.5]
    far[:, 3:] = -gt[:, 3:]
    cold = lm.solve(d, B, noise_T=1e-7)
    fb = lm.solve(d, B, noise_T=1e-7, x0=far)
    np.testing.assert_allclose(fb.pose, cold.pose, atol=1e-9)


def test_rotated_sensors_physics_core():
    arr = SensorArray(ARR.positions, random_rotations(12, 25), (5, 5))
    phys = Physics(arr, RING, {"sensor_gain": np.random.default_rng(13).normal(scale=0.02, size=75)})
    gt = random_poses(np.random.default_rng(14), 20, **WORKSPACE)
    r = lm.solve(phys, phys.predict(gt), noise_T=1e-7)
    assert np.abs(r.pose[:, :3] - gt[:, :3]).max() < 1e-9
