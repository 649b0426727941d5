"""PIRNet: the network, its losses and scaling, and PIRNet as a forward model inside LM."""

import numpy as np
import pytest
import torch
from helpers import random_poses, random_rotations

from pirnet import lm
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import VARIANTS, GridError, NetConfig, PIRNet, ResNetBaseline, grid_flat, grid_image, require_grid
from pirnet.pirnet_model import PIRNetModel
from pirnet.scaling import Scaling, kernel_fields
from pirnet.training import pdiv_penalty, pseudo_divergence, resnet_loss

MOMENT = MagnetSpec.paper_ring().nominal_moment_Am2
SMALL = dict(channels=16, stem_channels=8, blocks=1, mlp_hidden=16, kernel_channels=False)


WORKSPACE = {"xy": (-0.07, 0.07), "z": (0.065, 0.135)}  # inside the pretraining corpus' box


def random_head(net):
    torch.manual_seed(3)
    torch.nn.init.normal_(net.head.weight, std=5.0)
    torch.nn.init.normal_(net.head.bias, std=5.0)
    return net


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("variant", VARIANTS)
def test_shapes_of_every_variant(variant):
    net = PIRNet(NetConfig(variant=variant, **SMALL))
    out = net(torch.randn(7, 3, 5, 5), torch.randn(7, 6))
    assert out.shape == (7, 3, 5, 5)
    f = net.features(torch.randn(2, 3, 5, 5), torch.randn(2, 6))
    assert f["fusion"].shape == (2, 16, 5, 5)
    assert ("phy" in f) == (variant != "no-physics")
    assert ("sigma" in f) == (variant in ("full", "no-pdiv"))


def test_zero_head_gives_zero_residual_and_grid_layout_round_trips():
    net = PIRNet(NetConfig(**SMALL))
    assert torch.count_nonzero(net(torch.randn(4, 3, 5, 5), torch.randn(4, 6))) == 0
    x = torch.randn(3, 25, 3)
    img = grid_image(x, (5, 5))
    assert img.shape == (3, 3, 5, 5)
    # row-major: sensor i*cols + j sits at image[:, :, i, j]
    assert torch.equal(img[1, :, 2, 4], x[1, 2 * 5 + 4])
    assert torch.equal(grid_flat(img), x)


def test_other_grid_shapes_and_resnet():
    net = PIRNet(NetConfig(grid_shape=(4, 6), **SMALL))
    assert net(torch.randn(2, 3, 4, 6), torch.randn(2, 6)).shape == (2, 3, 4, 6)
    rn = ResNetBaseline(NetConfig(grid_shape=(4, 6), **SMALL))
    assert rn(torch.randn(5, 3, 4, 6)).shape == (5, 6)
    # same encoder as PIRNet's CNN branch
    assert [type(m).__name__ for m in rn.cnn.modules()] == [type(m).__name__ for m in net.cnn.modules()]


def test_non_grid_arrays_are_refused():
    arr = SensorArray(np.random.default_rng(0).normal(size=(11, 3)) * 0.05)
    with pytest.raises(GridError, match="regular grid"):
        require_grid(arr)
    with pytest.raises(GridError):
        PIRNetModel(arr, MOMENT, PIRNet(NetConfig(**SMALL)), Scaling())


def test_gated_fusion_lies_between_the_branches():
    torch.manual_seed(0)
    net = PIRNet(NetConfig(**SMALL))
    with torch.no_grad():
        f = net.features(torch.randn(16, 3, 5, 5) * 3, torch.randn(16, 6) * 2)
    s, a, b, F = f["sigma"], f["cnn"], f["phy"], f["fusion"]
    assert float(s.min()) >= 0.0 and float(s.max()) <= 1.0
    assert float(s.std()) > 0.01  # the gate is not a constant
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    assert bool((F >= lo - 1e-6).all() and (F <= hi + 1e-6).all())
    assert torch.allclose(F, s * a + (1 - s) * b)
    # and the fusion really mixes: it equals neither branch
    assert not torch.allclose(F, a) and not torch.allclose(F, b)


# ----------------------------------------------------------------------------- L_p-div


def grid_xy(pitch=0.04, n=5):
    x = (torch.arange(n, dtype=torch.float64) - (n - 1) / 2) * pitch
    return torch.meshgrid(x, x, indexing="ij")  # row index along x


@pytest.mark.parametrize("scheme", ["central", "forward"])
def test_pdiv_is_zero_for_in_plane_divergence_free_fields(scheme):
    p = (0.04, 0.04)
    uniform = torch.zeros(2, 3, 5, 5, dtype=torch.float64)
    uniform[:, 0], uniform[:, 1], uniform[:, 2] = 3.0, -1.5, 7.0
    assert float(pdiv_penalty(uniform, p, scheme)) == 0.0
    # ΔB = ∇ × (ψ ẑ) = (∂ψ/∂y, −∂ψ/∂x) for ψ = a x y + b x² + c y² (sampled, analytic derivatives)
    X, Y = grid_xy()
    a, b, c = 2.0, -1.3, 0.7
    curl = torch.stack([a * X + 2 * c * Y, -(a * Y + 2 * b * X), torch.sin(40 * X)])[None]
    assert float(pdiv_penalty(curl, p, scheme)) < 1e-24
    # the discrete curl of any ψ is discretely divergence-free for the same difference scheme
    psi = torch.randn(5, 5, dtype=torch.float64)
    if scheme == "central":
        dpx = torch.zeros(5, 5, dtype=torch.float64)
        dpy = torch.zeros(5, 5, dtype=torch.float64)
        dpx[1:-1] = (psi[2:] - psi[:-2]) / (2 * p[0])
        dpy[:, 1:-1] = (psi[:, 2:] - psi[:, :-2]) / (2 * p[1])
        dcurl = torch.stack([dpy, -dpx, torch.zeros(5, 5, dtype=torch.float64)])[None]
        div = pseudo_divergence(dcurl, p, scheme)[..., 1:-1, 1:-1]  # where both stencils fit
        assert float(div.abs().max()) < 1e-9


def test_pdiv_is_positive_for_a_checkerboard_and_scales_with_the_pitch():
    i, j = torch.meshgrid(torch.arange(5), torch.arange(5), indexing="ij")
    # a checkerboard of 2 × 2 tiles (alternating sign every second sensor)
    tiles = torch.where(((i // 2) + (j // 2)) % 2 == 0, 1.0, -1.0).double()
    field = torch.stack([tiles, tiles, torch.zeros_like(tiles)])[None]
    for scheme in ("central", "forward"):
        pen = float(pdiv_penalty(field, (0.04, 0.04), scheme))
        assert pen > 0.0
        # doubling the pitch halves the derivatives and quarters the squared penalty
        assert float(pdiv_penalty(field, (0.08, 0.08), scheme)) == pytest.approx(pen / 4, rel=1e-12)
    # the sensor-to-sensor checkerboard (the (π, π) mode) is invisible to central differences,
    # the forward scheme sees it (docs/pirnet.md)
    cb = torch.where((i + j) % 2 == 0, 1.0, -1.0).double()
    field = torch.stack([cb, cb, torch.zeros_like(cb)])[None]
    assert float(pdiv_penalty(field, (0.04, 0.04), "central")) == 0.0
    assert float(pdiv_penalty(field, (0.04, 0.04), "forward")) > 0.0


def test_pdiv_uses_the_real_pitch_per_axis():
    xs = (torch.arange(5, dtype=torch.float64) - 2) * 0.04  # rows along x, 40 mm
    ys = (torch.arange(5, dtype=torch.float64) - 2) * 0.05  # columns along y, 50 mm
    X, Y = torch.meshgrid(xs, ys, indexing="ij")
    f = torch.stack([X, 3.0 * Y, torch.zeros_like(X)])[None]  # ∂Bx/∂x + ∂By/∂y = 1 + 3
    for scheme in ("central", "forward"):
        d = pseudo_divergence(f, (0.04, 0.05), scheme)
        assert torch.allclose(d, torch.full_like(d, 4.0))


# ----------------------------------------------------------------------------- scaling


def test_scaling_round_trips_and_is_relative():
    sc = Scaling()
    rng = np.random.default_rng(1)
    arr = SensorArray.grid(5, 5, 0.04)
    poses = torch.as_tensor(random_poses(rng, 6, **WORKSPACE))
    from pirnet.dipole import dipole_field_torch

    B = dipole_field_torch(poses, arr.positions, MOMENT)
    b, pin, s = sc.pirnet_in(B, poses)
    assert b.shape == (6, 3, 5, 5) and pin.shape == (6, 6)
    # the CNN sees a scale-free pattern: ~unit RMS per frame
    rms = torch.sqrt((grid_flat(b) ** 2).sum(-1).mean(-1))
    assert torch.allclose(rms, torch.ones(6, dtype=torch.float64), atol=0.05)
    dB = 0.03 * B  # a 3 % gain reads 3 (units of κ = 1 %) times the input pattern
    t = sc.delta_target(dB, s)
    assert torch.allclose(t, 3.0 * b)
    assert torch.allclose(sc.delta_out(t, s), dB)


@pytest.mark.parametrize("kernel", [False, True])
@pytest.mark.parametrize("descriptor", ["none", "bound", "per-sample"])
def test_scaling_jvp_is_the_derivative_of_pirnet_in_and_delta_out(kernel, descriptor):
    """The closed-form tangents of the scaling (what PIRNet-in-the-Loop linearises with) are
    torch's forward-mode derivatives of pirnet_in / delta_out, one direction or T at once."""
    from pirnet.dipole import dipole_field_torch
    from pirnet.scaling import MagnetRange

    rng = np.random.default_rng(11)
    arr = SensorArray.grid(5, 5, 0.04)
    P, T, N = 4, 3, arr.n
    sc = Scaling() if descriptor == "none" else Scaling(magnet_range=MagnetRange())
    if descriptor == "bound":
        sc = sc.for_magnet(MagnetSpec.paper_ring())
    desc = torch.as_tensor(rng.uniform(size=(P, sc.n_descriptor))) if descriptor == "per-sample" else None
    pose = torch.as_tensor(random_poses(rng, P, **WORKSPACE))
    B = dipole_field_torch(pose, arr.positions, MOMENT)
    K = kernel_fields(pose, arr.positions, MOMENT) if kernel else None
    f64 = lambda *s: torch.as_tensor(rng.normal(size=s))  # noqa: E731
    dB, dpose = f64(T, P, N, 3) * B.abs().mean(), f64(T, P, 6)
    dK = f64(T, P, 3, N, 3) * K.abs().mean() if kernel else None

    (b, pin, s), (db, dpin, ds) = sc.pirnet_in_jvp(B, dB, pose, dpose, K, dK, desc)
    assert db.shape == (T,) + b.shape and dpin.shape == (T,) + pin.shape and ds.shape == (T, P)
    for k in range(T):
        if kernel:
            prim, tan = torch.func.jvp(lambda B_, p_, K_: sc.pirnet_in(B_, p_, K_, desc), (B, pose, K),
                                       (dB[k], dpose[k], dK[k]))
        else:
            prim, tan = torch.func.jvp(lambda B_, p_: sc.pirnet_in(B_, p_, None, desc), (B, pose),
                                       (dB[k], dpose[k]))
        for a, r in zip((b, pin, s), prim):
            assert torch.equal(a, r)
        for a, r in zip((db[k], dpin[k], ds[k]), tan):
            assert (a - r).abs().max() <= 1e-12 * r.abs().max()
    if descriptor != "none":
        assert (dpin[..., 6:] == 0).all() and (dpin[..., :6] != 0).all()  # the descriptor is no function of the pose

    # a gain change of the field (dB = B) leaves the scale-free image unchanged but for the floor
    _, (dbg, _, dsg) = sc.pirnet_in_jvp(B, B, pose, torch.zeros_like(pose), descriptor=desc)
    s0 = sc.field_floor_T
    torch.testing.assert_close(dsg, (s ** 2 - s0 ** 2) / s, rtol=1e-13, atol=0)
    torch.testing.assert_close(dbg, b[:, :3] * (s0 / s)[:, None, None, None] ** 2, rtol=1e-12, atol=0)

    y, dy = f64(P, 3, 5, 5), f64(T, P, 3, 5, 5)
    d, dd = sc.delta_out_jvp(y, dy, s, ds)
    assert torch.equal(d, sc.delta_out(y, s)) and dd.shape == (T, P, N, 3)
    for k in range(T):
        _, r = torch.func.jvp(sc.delta_out, (y, s), (dy[k], ds[k]))
        assert (dd[k] - r).abs().max() <= 1e-12 * r.abs().max()


def test_resnet_loss_is_zero_at_the_truth_and_grows_with_errors():
    sc = Scaling()
    pose = torch.tensor([[0.01, -0.02, 0.09, 0.0, 0.6, 0.8]], dtype=torch.float64)
    c, h = pose.new_tensor(sc.pos_center_m), pose.new_tensor(sc.pos_half_range_m)
    y = torch.cat([(pose[:, :3] - c) / h, 2.0 * pose[:, 3:]], 1)  # axis need not be unit
    assert float(resnet_loss(y, pose, sc)) == pytest.approx(0.0, abs=1e-12)
    assert torch.allclose(sc.resnet_pose(y), pose)
    y2 = y.clone()
    y2[0, 0] += 0.1
    assert float(resnet_loss(y2, pose, sc)) == pytest.approx(0.01, rel=1e-9)


# ----------------------------------------------------------------------------- PIRNet as a forward model


def test_zero_residual_model_is_the_dipole_model_and_lm_agrees():
    arr = SensorArray.grid(5, 5, 0.04)
    m = PIRNetModel(arr, MOMENT, PIRNet(NetConfig(**SMALL)), Scaling())
    d = DipoleModel(arr, MOMENT)
    rng = np.random.default_rng(2)
    gt = random_poses(rng, 12, **WORKSPACE)
    B1, J1 = m.field_and_jacobian(gt)
    B2, J2 = d.field_and_jacobian(gt)
    assert np.abs(B1 - B2).max() <= 1e-9 * np.abs(B2).max()
    assert np.abs(J1 - J2).max() <= 1e-9 * np.abs(J2).max()
    np.testing.assert_allclose(m.field(gt), B2, rtol=1e-9, atol=0)
    assert np.abs(m.delta(gt)).max() == 0.0
    # LM: noise-free frames — both models land on the truth to 1e-9 relative
    r1, r2 = lm.solve(m, B2, noise_T=1e-7), lm.solve(d, B2, noise_T=1e-7)
    np.testing.assert_allclose(r1.pose, r2.pose, rtol=0, atol=1e-9 * 0.1)
    np.testing.assert_allclose(r1.pose, gt, rtol=0, atol=1e-9 * 0.1)
    # noisy frames: the same iterates as the dipole model through the same (generic) driver
    Bn = B2 + rng.normal(size=B2.shape) * 1e-7
    g1 = lm.solve(m, Bn, noise_T=1e-7)
    g2 = lm.solve(d, Bn, noise_T=1e-7, force_generic=True)
    np.testing.assert_array_equal(g1.iterations, g2.iterations)
    np.testing.assert_allclose(g1.cost, g2.cost, rtol=1e-9)
    assert np.all(np.linalg.norm(g1.pose[:, :3] - g2.pose[:, :3], axis=1) <= 1e-3 * g2.pos_std_m)


def test_sensor_rotations_are_honoured():
    rot = random_rotations(4, 25)
    base = SensorArray.grid(5, 5, 0.04)
    arr = SensorArray(base.positions, rot, (5, 5))
    gt = random_poses(5, 5, **WORKSPACE)
    m = PIRNetModel(arr, MOMENT, PIRNet(NetConfig(**SMALL)), Scaling())
    np.testing.assert_allclose(m.field(gt), DipoleModel(arr, MOMENT).field(gt), rtol=1e-12, atol=1e-20)
    assert not np.allclose(m.field(gt), DipoleModel(base, MOMENT).field(gt))


@pytest.mark.parametrize("kernel", [False, True])
def test_jacobian_matches_finite_differences(kernel):
    arr = SensorArray.grid(5, 5, 0.04)
    net = random_head(PIRNet(NetConfig(**{**SMALL, "kernel_channels": kernel})))
    m = PIRNetModel(arr, MOMENT, net, Scaling())
    poses = random_poses(6, 4, **WORKSPACE)
    dB = m.delta(poses)
    assert np.abs(dB).max() > 0.01 * np.abs(m.field(poses)).max()  # a real residual, not ~0
    _, J = m.field_and_jacobian(poses)
    h = np.r_[np.full(3, 1e-6), np.full(3, 1e-6)]
    Jfd = np.empty_like(J)
    for k in range(6):
        e = np.zeros(6)
        e[k] = h[k]
        Jfd[..., k] = (m.field(poses + e) - m.field(poses - e)) / (2 * h[k])
    for k in range(6):  # per column: position and axis columns have different units
        scale = np.abs(J[..., k]).max()
        assert np.abs(J[..., k] - Jfd[..., k]).max() <= 1e-5 * scale


def test_lm_converges_with_a_nonzero_residual_model():
    arr = SensorArray.grid(5, 5, 0.04)
    net = random_head(PIRNet(NetConfig(**SMALL)))
    with torch.no_grad():
        net.head.weight.mul_(0.4)
        net.head.bias.mul_(0.4)
    m = PIRNetModel(arr, MOMENT, net, Scaling())
    rng = np.random.default_rng(7)
    gt = random_poses(rng, 20, **WORKSPACE)
    B = m.field(gt) + rng.normal(size=(20, 25, 3)) * 5e-8
    r = lm.solve(m, B, noise_T=5e-8)
    assert r.converged.mean() >= 0.95
    err = np.linalg.norm(r.pose[:, :3] - gt[:, :3], axis=1)
    assert np.median(err) < 1e-4
    # while the plain dipole misreads the same frames
    r0 = lm.solve(DipoleModel(arr, MOMENT), B, noise_T=5e-8)
    assert np.median(np.linalg.norm(r0.pose[:, :3] - gt[:, :3], axis=1)) > 3 * np.median(err)


def test_kernel_fields_sum_to_the_dipole_field():
    arr = SensorArray.grid(5, 5, 0.04)
    poses = random_poses(8, 3, **WORKSPACE)
    from pirnet.dipole import dipole_field

    K = kernel_fields(poses, arr.positions, MOMENT)
    np.testing.assert_allclose(np.einsum("pk,pkni->pni", poses[:, 3:], K),
                               dipole_field(poses, arr.positions, MOMENT), rtol=1e-12, atol=1e-22)
    Kt = kernel_fields(torch.as_tensor(poses), arr.positions, MOMENT)
    np.testing.assert_allclose(Kt.numpy(), K, rtol=1e-12, atol=1e-22)
