"""PIRNet's fused CPU inference (pirnet.inference) against the eager network: the value, the
forward-mode tangents and the LM's poses the same to rounding, for every variant; the weights
snapshot renewed when they change; numpy's BLAS threads given back after each call."""

import numpy as np
import pytest
import torch

from pirnet import lm
from pirnet.geometry import SensorArray
from pirnet.inference import FusedPIRNet, _blas_controllers
from pirnet.network import NetConfig, build
from pirnet.pirnet_model import PIRNetModel, pirnet_jvp
from pirnet.scaling import Scaling

VARIANTS = [NetConfig(zero_head=False, sensor_linear=True), NetConfig(zero_head=False, variant="no-gate"),
            NetConfig(zero_head=False, variant="no-gate-concat"), NetConfig(zero_head=False, variant="no-physics"),
            NetConfig(zero_head=False, n_descriptor=4, kernel_channels=False, coord_channels=False)]


def _net(cfg: NetConfig, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = build(cfg).double().eval()
    if cfg.sensor_linear:
        with torch.no_grad():
            net.sensor_lin.normal_(0.0, 0.01)
    return net


def _inputs(cfg: NetConfig, P: int, T: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    c_in = 12 if cfg.kernel_channels else 3
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    return r(P, c_in, 5, 5), r(T * P, c_in, 5, 5), r(P, cfg.pose_inputs), r(T * P, cfg.pose_inputs)


@pytest.mark.parametrize("cfg", VARIANTS, ids=lambda c: f"{c.variant}{'-sensor-linear' if c.sensor_linear else ''}"
                         f"{'-descriptor' if c.n_descriptor else ''}")
def test_fused_value_and_tangents_equal_the_eager_network(cfg):
    net = _net(cfg)
    b, bt, pin, pint = _inputs(cfg, P=3, T=5)
    with torch.inference_mode():
        y, yt = pirnet_jvp(net, b, bt, pin, pint)
        y0 = net(b, pin)
    f64 = FusedPIRNet(net, np.float64)
    fy, fyt = f64.value_and_tangents(b.numpy(), bt.numpy(), pin.numpy(), pint.numpy())
    np.testing.assert_allclose(fy, y.numpy(), rtol=0, atol=1e-12 * float(y.abs().max()))
    np.testing.assert_allclose(fyt, yt.numpy(), rtol=0, atol=1e-12 * float(yt.abs().max()))
    np.testing.assert_allclose(f64.value(b.numpy(), pin.numpy()), y0.numpy(), rtol=0, atol=1e-12 * float(y0.abs().max()))
    # float32: within 1e-6 of the float64 network's scale (the eager float32 network is as far)
    f32 = FusedPIRNet(net.float(), np.float32)
    gy, _ = f32.value_and_tangents(*(a.float().numpy() for a in (b, bt, pin, pint)))
    assert np.abs(gy - y.numpy()).max() <= 1e-6 * float(y.abs().max())


def test_the_tangents_are_the_derivative():
    """The fused tangents against central differences of the fused value (float64)."""
    cfg = VARIANTS[0]
    f = FusedPIRNet(_net(cfg), np.float64)
    b, bt, pin, pint = _inputs(cfg, P=1, T=1, seed=4)
    b, bt, pin, pint = (a.numpy() for a in (b, bt, pin, pint))
    _, yt = f.value_and_tangents(b, bt, pin, pint)
    h = 1e-6
    fd = (f.value(b + h * bt, pin + h * pint) - f.value(b - h * bt, pin - h * pint)) / (2 * h)
    np.testing.assert_allclose(yt, fd, rtol=0, atol=1e-6 * np.abs(yt).max())


def test_the_snapshot_follows_the_weights():
    net = _net(VARIANTS[0])
    array = SensorArray.grid(5, 5, 0.04)
    m = PIRNetModel(array, 0.2, net, Scaling())
    p = np.array([[0.01, -0.02, 0.09, 0.0, 0.6, 0.8]])
    before = m.delta(p)
    first = m.fused()
    with torch.no_grad():
        m.net.head.bias.add_(0.5)  # an in-place change of the model's own copy
    assert not first.current(m.net)
    after = m.delta(p)
    assert m.fused() is not first and np.abs(after - before).max() > 0
    eager = PIRNetModel(array, 0.2, m.net, Scaling(), inference="eager")
    np.testing.assert_allclose(after, eager.delta(p), rtol=0, atol=1e-12 * np.abs(after).max())


def test_the_model_and_its_solves_are_the_same_fused_or_eager():
    torch.manual_seed(3)
    array = SensorArray.grid(5, 5, 0.04)
    net = build(NetConfig(zero_head=False))
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(-0.04, 0.04, 5), rng.uniform(-0.04, 0.04, 5), rng.uniform(0.07, 0.11, 5),
                         rng.normal(size=(5, 3))])
    p[:, 3:] /= np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    fused, eager = (PIRNetModel(array, 0.2, net, Scaling(), inference=k) for k in ("fused", "eager"))
    calls = []
    fused.fused().rows_last = _spy(fused.fused().rows_last, calls)
    for k in range(len(p)):  # one frame at a time: the fused path's range (a batch takes the eager)
        (d1, j1), (d2, j2) = (m.delta_and_jacobian(p[k:k + 1], axis_tangent=True) for m in (fused, eager))
        np.testing.assert_allclose(d1, d2, rtol=0, atol=1e-12 * np.abs(d2).max())
        np.testing.assert_allclose(j1, j2, rtol=0, atol=1e-12 * np.abs(j2).max())
    assert len(calls) == len(p)  # the fused inference did the work
    B = fused.field(p) + rng.normal(scale=2e-7, size=(5, array.n, 3))
    for k in range(len(p)):
        r1, r2 = lm.solve(fused, B[k], noise_T=2e-7), lm.solve(eager, B[k], noise_T=2e-7)
        np.testing.assert_allclose(r1.pose, r2.pose, rtol=0, atol=1e-9)  # m and unit axis: 1e-6 mm
    # a batch beyond FUSED_MAX_ROWS takes the eager network, with the same numbers
    (d1, j1), (d2, j2) = (m.delta_and_jacobian(p, axis_tangent=True) for m in (fused, eager))
    np.testing.assert_allclose(j1, j2, rtol=0, atol=1e-12 * np.abs(j2).max())
    with pytest.raises(ValueError, match="inference must be"):
        PIRNetModel(array, 0.2, net, Scaling(), inference="onnx")


@pytest.mark.parametrize("cfg", [NetConfig(zero_head=False, sensor_linear=True),
                                 NetConfig(zero_head=False, n_descriptor=4, kernel_channels=False)],
                         ids=["kernel-sensor-linear", "descriptor-no-kernel"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_compiled_inputs_and_outputs_are_the_torch_scaling(cfg, dtype):
    """The fused path's compiled inputs and output scaling (loop_inputs, loop_outputs: no torch
    call) give the eager path's ΔB and Jacobian — rotated sensors, a bound magnet descriptor,
    one and three frames (the fused network) and a batch of 40 (the eager network on them)."""
    from helpers import random_rotations

    from pirnet.geometry import MagnetSpec
    from pirnet.scaling import MagnetRange

    torch.manual_seed(5)
    grid = SensorArray.grid(5, 5, 0.04)
    array = SensorArray(grid.positions, random_rotations(6, grid.n) if cfg.n_descriptor else None,
                        grid_shape=grid.grid_shape)
    sc = Scaling()
    if cfg.n_descriptor:
        sc = Scaling(magnet_range=MagnetRange()).for_magnet(MagnetSpec.paper_ring())
        assert sc.magnet_descriptor is not None and len(sc.magnet_descriptor) == cfg.n_descriptor
    net = _net(cfg)
    fused, eager = (PIRNetModel(array, 0.2, net, sc, dtype=dtype, inference=k) for k in ("fused", "eager"))
    calls = []
    fused.fused().rows_last = _spy(fused.fused().rows_last, calls)
    rng = np.random.default_rng(8)
    p = np.column_stack([rng.uniform(-0.04, 0.04, 40), rng.uniform(-0.04, 0.04, 40), rng.uniform(0.07, 0.11, 40),
                         rng.normal(size=(40, 3))])
    p[:, 3:] /= np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    for sl in (slice(0, 1), slice(0, 3), slice(0, 40)):  # 40 rows: the eager network on the compiled inputs
        v1, v2 = fused.delta(p[sl]), eager.delta(p[sl])
        np.testing.assert_allclose(v1, v2, rtol=0, atol=tol * np.abs(v2).max())
        if sl.stop == 1:  # (1 + 5)·P rows within FUSED_MAX_ROWS: a linearisation of one frame
            (d1, j1), (d2, j2) = (m.delta_and_jacobian(p[sl], axis_tangent=True) for m in (fused, eager))
            np.testing.assert_allclose(d1, d2, rtol=0, atol=tol * np.abs(d2).max())
            np.testing.assert_allclose(j1, j2, rtol=0, atol=tol * np.abs(j2).max())
    assert len(calls) == 3  # the fused network did the small ones (values of 1 and 3 frames, one linearisation)


def _spy(fn, calls):
    def wrapped(*a, **k):
        calls.append(1)
        return fn(*a, **k)
    return wrapped


def test_numpys_blas_threads_are_given_back():
    libs = _blas_controllers()
    if not libs:
        pytest.skip("numpy's BLAS is not visible to threadpoolctl")
    before = [lib.num_threads for lib in libs]
    for lib in libs:
        lib.set_num_threads(2)
    try:
        cfg = VARIANTS[0]
        f = FusedPIRNet(_net(cfg), np.float64)
        b, _, pin, _ = _inputs(cfg, P=2, T=0)
        f.value(b.numpy(), pin.numpy())
        assert [lib.num_threads for lib in libs] == [2] * len(libs)
    finally:
        for lib, n in zip(libs, before):
            lib.set_num_threads(n)


@pytest.mark.parametrize("grid, classes", [((4, 4), 9), ((3, 6), 9), ((2, 2), 4), ((1, 4), 3)])
def test_other_grids_fold_the_gate_per_kind_of_pixel_and_equal_the_eager_network(grid, classes):
    """The gate's pose half folds into one matrix per kind of pixel (which taps fall inside the
    map): 9 on grids of 3 × 3 and more, fewer on thinner ones; the compiled layers equal the
    eager network on each grid."""
    cfg = NetConfig(zero_head=False, grid_shape=grid)
    net = _net(cfg)
    g = torch.Generator().manual_seed(3)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    b, bt, pin, pint = r(2, 12, *grid), r(10, 12, *grid), r(2, cfg.pose_inputs), r(10, cfg.pose_inputs)
    with torch.inference_mode():
        y, yt = pirnet_jvp(net, b, bt, pin, pint)
    f = FusedPIRNet(net, np.float64)
    assert f.gate_fold.shape[1] == classes * cfg.channels and set(f.gate_class) == set(range(classes))
    fy, fyt = f.value_and_tangents(b.numpy(), bt.numpy(), pin.numpy(), pint.numpy())
    np.testing.assert_allclose(fy, y.numpy(), rtol=0, atol=1e-12 * float(y.abs().max()))
    np.testing.assert_allclose(fyt, yt.numpy(), rtol=0, atol=1e-12 * float(yt.abs().max()))


def test_a_nan_input_stays_nan_as_in_the_eager_network():
    """ReLU passes NaN on (v·(v > 0)), so a NaN reading or pose gives a NaN output where the
    eager network gives one, never a finite number made up from it."""
    cfg = VARIANTS[0]
    net = _net(cfg)
    b, bt, pin, pint = _inputs(cfg, P=2, T=5, seed=5)
    b[1, 0, 2, 2] = float("nan")
    bt[3, 1, 0, 0] = float("nan")
    with torch.inference_mode():
        y, yt = pirnet_jvp(net, b, bt, pin, pint)
    fy, fyt = FusedPIRNet(net, np.float64).value_and_tangents(b.numpy(), bt.numpy(), pin.numpy(), pint.numpy())
    assert np.isnan(y.numpy()).any() and np.isnan(yt.numpy()).any()
    np.testing.assert_array_equal(np.isnan(fy), np.isnan(y.numpy()))
    np.testing.assert_array_equal(np.isnan(fyt), np.isnan(yt.numpy()))
