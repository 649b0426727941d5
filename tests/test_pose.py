"""Tests for pirnet.pose: conventions, round trips, numpy/torch agreement, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import unit
from scipy.spatial.transform import Rotation

from pirnet import pose as P

torch = pytest.importorskip("torch")

EYE = np.eye(3)
SPECIAL_AXES = np.vstack([EYE, -EYE])  # +x, +y, +z, -x, -y, -z exactly


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def axes(rng):
    """Random unit axes plus the coordinate axes, near-poles and tie cases."""
    rand = unit(rng.normal(size=(500, 3)))
    near = unit(
        np.array(
            [
                [1e-9, 0.0, -1.0],
                [0.0, -1e-12, -1.0],
                [3e-7, 4e-7, -1.0],
                [1e-9, 1e-9, 1.0],
                [1.0, 1.0, 1.0],
                [1.0, -1.0, 0.0],
                [-1.0, 0.0, -1.0],
            ]
        )
    )
    return np.vstack([rand, SPECIAL_AXES, near])


@pytest.fixture
def quats(rng):
    return unit(rng.normal(size=(300, 4)))


def rot_angle(q):
    """Rotation angle in [0, pi] of unit quaternions (sign-insensitive)."""
    q = np.asarray(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def same_rotation(q1, q2, atol=1e-12):
    """q and -q are the same rotation."""
    return np.allclose(np.abs(np.sum(q1 * q2, axis=-1)), 1.0, atol=atol)


# --------------------------------------------------------------------------------------
# angles
# --------------------------------------------------------------------------------------


def test_angles_known_values():
    u = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [-1, -0.0, 0]])
    th, ph = P.axis_to_angles(u)
    np.testing.assert_allclose(th, [0, math.pi, math.pi / 2, math.pi / 2, math.pi / 2, math.pi / 2, math.pi / 2])
    # poles have phi = 0; -x has phi = +pi even with a signed zero uy
    np.testing.assert_allclose(ph, [0, 0, 0, math.pi / 2, math.pi, -math.pi / 2, math.pi])


def test_angles_roundtrip(rng, axes):
    th, ph = P.axis_to_angles(axes)
    assert np.all((th >= 0) & (th <= math.pi))
    assert np.all((ph > -math.pi) & (ph <= math.pi))
    np.testing.assert_allclose(P.angles_to_axis(th, ph), axes, atol=1e-15)

    theta = rng.uniform(1e-6, math.pi - 1e-6, 400)
    phi = rng.uniform(-math.pi, math.pi, 400)
    phi[0] = math.pi
    th2, ph2 = P.axis_to_angles(P.angles_to_axis(theta, phi))
    np.testing.assert_allclose(th2, theta, atol=1e-12)
    np.testing.assert_allclose(ph2, phi, atol=1e-9)

    # poles: axis survives; theta exact
    for t0 in (0.0, math.pi):
        u = P.angles_to_axis(t0, 1.234)
        th3, _ = P.axis_to_angles(u)
        assert th3 == pytest.approx(t0, abs=1e-15)
        np.testing.assert_allclose(P.angles_to_axis(*P.axis_to_angles(u)), u, atol=1e-15)


def test_angles_scale_invariant(axes):
    th, ph = P.axis_to_angles(axes)
    th2, ph2 = P.axis_to_angles(axes * 3.7e-3)
    np.testing.assert_allclose(th2, th, atol=1e-15)
    np.testing.assert_allclose(ph2, ph, atol=1e-15)


# --------------------------------------------------------------------------------------
# axis <-> quaternion
# --------------------------------------------------------------------------------------


def test_axis_quat_roundtrip(axes):
    q = P.axis_to_quat(axes)
    assert q.shape == (len(axes), 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    assert np.all(q[:, 0] >= 0)
    assert np.all(q[:, 3] == 0)  # rotation axis in the xy plane (e_z x u)
    # R(q) e_z == u: the matrix's third column
    np.testing.assert_allclose(P.quat_to_matrix(q)[..., :, 2], axes, atol=1e-15)


def test_axis_to_quat_is_shortest_arc(axes):
    q = P.axis_to_quat(axes)
    ez = np.array([0.0, 0.0, 1.0])
    # rotation angle equals the angle between +z and u
    np.testing.assert_allclose(rot_angle(q), P.axis_angle_between(ez, axes), atol=1e-9)
    # rotation axis is perpendicular to both +z and u (away from the poles)
    gen = np.linalg.norm(axes[:, :2], axis=1) > 1e-3
    v = q[gen, 1:]
    np.testing.assert_allclose(v @ ez, 0.0, atol=1e-15)
    np.testing.assert_allclose(np.sum(v * axes[gen], axis=1), 0.0, atol=1e-15)


def test_axis_to_quat_poles_and_near_minus_z():
    np.testing.assert_array_equal(P.axis_to_quat([0.0, 0.0, 1.0]), [1, 0, 0, 0])
    np.testing.assert_array_equal(P.axis_to_quat([0.0, 0.0, -1.0]), [0, 1, 0, 0])  # pi about x
    np.testing.assert_array_equal(P.axis_to_quat([0.0, 0.0, -2.5]), [0, 1, 0, 0])
    np.testing.assert_array_equal(P.axis_to_quat([0.0, 0.0, 5.0]), [1, 0, 0, 0])
    # approaching -z along azimuth phi: accurate, tends to (0, -sin phi, cos phi, 0)
    for phi in (0.3, -2.0, math.pi):
        for eps in (1e-4, 1e-8, 1e-12):
            u = P.angles_to_axis(math.pi - eps, phi)
            q = P.axis_to_quat(u)
            np.testing.assert_allclose(q, [eps / 2, -math.sin(phi), math.cos(phi), 0.0], atol=eps)
            assert q[0] == pytest.approx(math.sin(eps / 2), rel=1e-6)  # no cancellation in 1+uz
            np.testing.assert_allclose(P.quat_to_matrix(q)[:, 2], u, atol=1e-15)


def test_axis_to_quat_scale_invariant(axes):
    np.testing.assert_allclose(P.axis_to_quat(axes * 42.0), P.axis_to_quat(axes), atol=1e-15)


# --------------------------------------------------------------------------------------
# quaternion algebra and matrices
# --------------------------------------------------------------------------------------


def test_quat_to_matrix_matches_scipy_scalar_first(quats):
    ref = Rotation.from_quat(quats, scalar_first=True).as_matrix()
    R = P.quat_to_matrix(quats)
    np.testing.assert_allclose(R, ref, atol=1e-14)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(EYE, R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    # rotation by 90 deg about z: scalar first means (cos 45, 0, 0, sin 45)
    c = math.sqrt(0.5)
    np.testing.assert_allclose(P.quat_to_matrix([c, 0, 0, c]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_matrix_quat_roundtrip(quats):
    R = P.quat_to_matrix(quats)
    q = P.matrix_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    assert same_rotation(q, quats)
    np.testing.assert_allclose(q, quats * np.sign(quats[:, :1]), atol=1e-14)
    np.testing.assert_allclose(P.quat_to_matrix(q), R, atol=1e-14)


@pytest.mark.parametrize(
    "rotvec",
    [
        [0, 0, 0],
        [math.pi, 0, 0],
        [0, math.pi, 0],
        [0, 0, math.pi],
        list(math.pi * unit([1, 1, 0])),
        list(math.pi * unit([1, -2, 3])),
        list((math.pi - 1e-9) * unit([-1, 2, 0.5])),
        [1e-10, 0, 0],
        [0, 2.0, 0],
    ],
)
def test_matrix_to_quat_hard_cases(rotvec):
    """Trace near -1 (angle ~ pi) is where a trace-only formula breaks down."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    q = P.matrix_to_quat(R)
    ref = Rotation.from_rotvec(rotvec).as_quat(scalar_first=True)
    assert np.all(np.isfinite(q))
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    assert same_rotation(q, ref, atol=1e-14)
    np.testing.assert_allclose(P.quat_to_matrix(q), R, atol=1e-14)


def test_matrix_to_quat_batched_shape(quats):
    R = P.quat_to_matrix(quats.reshape(3, 100, 4))
    assert R.shape == (3, 100, 3, 3)
    assert P.matrix_to_quat(R).shape == (3, 100, 4)


def test_quat_mul_associative_and_matches_matrices(rng, quats):
    a, b, c = quats[:100], quats[100:200], quats[200:300]
    np.testing.assert_allclose(P.quat_mul(P.quat_mul(a, b), c), P.quat_mul(a, P.quat_mul(b, c)), atol=1e-14)
    np.testing.assert_allclose(
        P.quat_to_matrix(P.quat_mul(a, b)), P.quat_to_matrix(a) @ P.quat_to_matrix(b), atol=1e-14
    )
    # not commutative in general (guards against a symmetric bug)
    assert not np.allclose(P.quat_mul(a, b), P.quat_mul(b, a))
    ident = P.quat_mul(a, P.quat_conj(a))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (100, 1)), atol=1e-15)
    # conj is the inverse rotation
    np.testing.assert_allclose(P.quat_to_matrix(P.quat_conj(a)), np.swapaxes(P.quat_to_matrix(a), -1, -2), atol=1e-14)
    # Hamilton convention: i * j = k
    np.testing.assert_array_equal(P.quat_mul([0, 1, 0, 0], [0, 0, 1, 0]), [0, 0, 0, 1])


# --------------------------------------------------------------------------------------
# slerp
# --------------------------------------------------------------------------------------


def test_slerp_endpoints_and_midpoint(quats):
    q0, q1 = quats[:150], quats[150:]
    assert same_rotation(P.quat_slerp(q0, q1, 0.0), q0)
    assert same_rotation(P.quat_slerp(q0, q1, 1.0), q1)
    rel = P.quat_mul(P.quat_conj(q0), q1)
    for t in (0.5, 0.25, 0.9):
        qt = P.quat_slerp(q0, q1, t)
        np.testing.assert_allclose(np.linalg.norm(qt, axis=-1), 1.0, atol=1e-15)
        step = rot_angle(P.quat_mul(P.quat_conj(q0), qt))
        np.testing.assert_allclose(step, t * rot_angle(rel), atol=1e-12)
        rest = rot_angle(P.quat_mul(P.quat_conj(qt), q1))
        np.testing.assert_allclose(rest, (1 - t) * rot_angle(rel), atol=1e-12)


def test_slerp_shortest_path_and_sign_invariance(quats):
    q0, q1 = quats[:150], quats[150:]
    a = P.quat_slerp(q0, q1, 0.3)
    b = P.quat_slerp(q0, -q1, 0.3)
    np.testing.assert_allclose(a, b, atol=1e-14)
    # half-way angle never exceeds pi/2 when the path is the short one
    assert np.all(rot_angle(P.quat_mul(P.quat_conj(q0), P.quat_slerp(q0, q1, 0.5))) <= math.pi / 2 + 1e-12)


def test_slerp_nearly_equal_and_broadcast_t():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    for ang in (0.0, 1e-12, 1e-7, 1e-5):
        q1 = np.array([math.cos(ang / 2), 0.0, math.sin(ang / 2), 0.0])
        t = np.linspace(0, 1, 11)
        qt = P.quat_slerp(q0, q1, t)
        assert qt.shape == (11, 4)
        assert np.all(np.isfinite(qt))
        np.testing.assert_allclose(rot_angle(qt), t * ang, atol=1e-15)


# --------------------------------------------------------------------------------------
# tangent basis and angles between axes
# --------------------------------------------------------------------------------------


def test_tangent_basis_orthonormal_right_handed(axes):
    u = np.vstack([axes, SPECIAL_AXES])
    e1, e2 = P.tangent_basis(u)
    assert e1.shape == e2.shape == u.shape
    for e in (e1, e2):
        np.testing.assert_allclose(np.linalg.norm(e, axis=-1), 1.0, atol=1e-15)
        np.testing.assert_allclose(np.sum(e * u, axis=-1), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.sum(e1 * e2, axis=-1), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.cross(e1, e2), u, atol=1e-15)
    # exact coordinate axes give exact coordinate bases
    for s in SPECIAL_AXES:
        b1, b2 = P.tangent_basis(s)
        assert set(np.abs(b1)) == {0.0, 1.0} and set(np.abs(b2)) == {0.0, 1.0}
        np.testing.assert_array_equal(np.cross(b1, b2), s)


def test_tangent_basis_helper_choice_and_continuity(rng):
    u = unit([0.2, -0.9, 0.4])  # smallest component is x -> e1 in the (x, u) plane
    e1, e2 = P.tangent_basis(u)
    assert abs(np.dot(np.cross(u, [1.0, 0, 0]), e1)) < 1e-15
    assert e1[0] > 0
    # continuous away from ties: a small perturbation moves the basis a little
    du = unit(u + 1e-7 * rng.normal(size=3))
    f1, f2 = P.tangent_basis(du)
    assert np.linalg.norm(f1 - e1) < 1e-6 and np.linalg.norm(f2 - e2) < 1e-6
    # non-unit input is normalised first
    g1, g2 = P.tangent_basis(3.0 * u)
    np.testing.assert_allclose(g1, e1, atol=1e-15)
    np.testing.assert_allclose(g2, e2, atol=1e-15)


def test_axis_angle_between_robust(rng):
    u = unit(rng.normal(size=(200, 3)))
    v = unit(rng.normal(size=(200, 3)))
    np.testing.assert_allclose(P.axis_angle_between(u, v), np.arccos(np.sum(u * v, axis=1)), atol=1e-7)
    ez = np.array([0.0, 0.0, 1.0])
    assert P.axis_angle_between(ez, ez) == 0.0
    assert P.axis_angle_between(ez, -ez) == pytest.approx(math.pi, abs=1e-15)
    assert P.axis_angle_between(ez, [1.0, 0, 0]) == pytest.approx(math.pi / 2, abs=1e-15)
    # tiny angle: arccos would return 0 (or ~1e-8); atan2 keeps full relative precision
    for ang in (1e-10, 1e-14):
        w = P.angles_to_axis(ang, 0.7)
        assert P.axis_angle_between(ez, w) == pytest.approx(ang, rel=1e-9)
        assert P.axis_angle_between(-ez, w) == pytest.approx(math.pi - ang, rel=1e-15)
    # scale invariant
    np.testing.assert_allclose(P.axis_angle_between(2 * u, 0.1 * v), P.axis_angle_between(u, v), atol=1e-15)


# --------------------------------------------------------------------------------------
# rotation vectors
# --------------------------------------------------------------------------------------


def test_rotvec_conversions(rng):
    np.testing.assert_allclose(
        P.rotvec_to_matrix([0, 0, math.pi / 2]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15
    )
    th = 0.8
    np.testing.assert_allclose(P.rotvec_to_quat([th, 0, 0]), [math.cos(th / 2), math.sin(th / 2), 0, 0], atol=1e-15)
    rv = unit(rng.normal(size=(4, 5, 3))) * rng.uniform(0, math.pi - 1e-3, size=(4, 5, 1))
    R = P.rotvec_to_matrix(rv)
    assert R.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(P.matrix_to_rotvec(R), rv, atol=1e-12)
    q = P.rotvec_to_quat(rv)
    assert q.shape == (4, 5, 4) and np.all(q[..., 0] >= 0)
    np.testing.assert_allclose(P.quat_to_matrix(q), R, atol=1e-14)  # scalar-first consistency
    np.testing.assert_allclose(P.quat_to_rotvec(q), rv, atol=1e-12)
    np.testing.assert_allclose(P.matrix_to_quat(R), q, atol=1e-13)


# --------------------------------------------------------------------------------------
# rotation angles, shortest arcs, canonical sign
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [1e-7, 1e-3, 1.0, math.pi / 2, math.pi - 1e-3, math.pi - 1e-7, math.pi])
def test_rotation_angle_accurate_near_zero_and_pi(angle):
    axis = unit([0.36, -0.48, 0.8])
    R = Rotation.from_rotvec(angle * axis).as_matrix()
    q = Rotation.from_rotvec(angle * axis).as_quat(scalar_first=True)
    # atol 4e-16 rad: arccos((trace - 1) / 2) is off by ~1e-9 rad at 1e-7 and at pi - 1e-7
    assert abs(P.rotation_angle(R) - angle) < 4e-16 + 1e-15 * angle
    assert abs(P.quat_angle(q) - angle) < 4e-16 + 1e-15 * angle
    assert P.quat_angle(-q) == P.quat_angle(q)  # sign-insensitive
    assert abs(P.quat_angle(7.0 * q) - angle) < 1e-15 * max(angle, 1.0)  # norm-insensitive
    naive = math.acos(min(1.0, (np.trace(R) - 1.0) / 2.0))
    if angle in (1e-7, math.pi - 1e-7):  # where the acos form fails, the test can tell
        assert abs(naive - angle) > 1e-10


def test_rotation_angle_batched_between_rotations(rng):
    A = Rotation.random(50, random_state=1)
    B = Rotation.random(50, random_state=2)
    rel = A.as_matrix().transpose(0, 2, 1) @ B.as_matrix()
    np.testing.assert_allclose(P.rotation_angle(rel), (A.inv() * B).magnitude(), atol=1e-14)
    assert P.rotation_angle(np.eye(3)) == 0.0


def test_quat_between_is_the_shortest_arc(rng):
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    q = P.quat_between(a, b)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    assert np.all(q[:, 0] >= 0)
    R = P.quat_to_matrix(q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, unit(a)), unit(b), atol=1e-15)
    # shortest: the rotation angle is the angle between the vectors, about an axis normal to both
    np.testing.assert_allclose(P.quat_angle(q), P.axis_angle_between(a, b), atol=1e-14)
    np.testing.assert_allclose(np.sum(q[:, 1:] * a, axis=1), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(q[:, 1:] * b, axis=1), 0.0, atol=1e-14)
    # from +z it is the quaternion of an axis (away from -z)
    np.testing.assert_allclose(P.quat_between([0.0, 0.0, 1.0], b), P.axis_to_quat(b), atol=1e-15)


@pytest.mark.parametrize("gap", [1e-3, 1e-8, 1e-13, 0.0])
def test_quat_between_nearly_and_exactly_antiparallel(rng, gap):
    a = unit(rng.normal(size=(100, 3)))
    b = unit(-a + gap * np.cross(a, unit(rng.normal(size=(100, 3)))))
    R = P.quat_to_matrix(P.quat_between(a, b))
    # R a == b to rounding even here, where (1 + a.b) would lose everything
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, a), b, atol=2e-15)
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-15)


def test_quat_canonical():
    q = np.array([[-0.5, 0.5, 0.5, 0.5], [0.5, -0.5, 0.5, 0.5], [0.0, -1.0, 0.0, 0.0]])
    c = P.quat_canonical(q)
    np.testing.assert_array_equal(c, [[0.5, -0.5, -0.5, -0.5], q[1], q[2]])
    np.testing.assert_allclose(P.quat_to_matrix(c), P.quat_to_matrix(q), atol=1e-15)


# --------------------------------------------------------------------------------------
# torch: agreement with numpy, dtype/device, gradients
# --------------------------------------------------------------------------------------


def test_torch_matches_numpy(axes, quats, rng):
    T = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    checks = [
        (P.axis_to_quat, (axes,)),
        (P.quat_mul, (quats, quats[::-1].copy())),
        (P.quat_conj, (quats,)),
        (P.quat_to_matrix, (quats,)),
        (P.matrix_to_quat, (P.quat_to_matrix(quats),)),
        (P.quat_slerp, (quats, quats[::-1].copy(), rng.uniform(size=300))),
        (P.quat_canonical, (quats,)),
        (P.quat_angle, (quats,)),
        (P.rotation_angle, (P.quat_to_matrix(quats),)),
        (P.axis_angle_between, (axes, axes[::-1].copy())),
        (P.angles_to_axis, (rng.uniform(0, 3, 50), rng.uniform(-3, 3, 50))),
    ]
    for fn, args in checks:
        ref = fn(*args)
        out = fn(*[T(a) for a in args])
        assert isinstance(out, torch.Tensor), fn.__name__
        assert out.dtype == torch.float64, fn.__name__
        np.testing.assert_allclose(out.numpy(), ref, atol=1e-14, err_msg=fn.__name__)
    th, ph = P.axis_to_angles(T(axes))
    th_np, ph_np = P.axis_to_angles(axes)
    np.testing.assert_allclose(th.numpy(), th_np, atol=1e-15)
    np.testing.assert_allclose(ph.numpy(), ph_np, atol=1e-15)


def test_torch_keeps_float32_and_mixed_inputs():
    u = torch.tensor([[0.3, -0.4, 0.5]], dtype=torch.float32)
    for out in (P.axis_to_quat(u), P.quat_to_matrix(P.axis_to_quat(u)), P.quat_angle(P.axis_to_quat(u))):
        assert out.dtype == torch.float32
    th, ph = P.axis_to_angles(u)
    assert th.dtype == ph.dtype == torch.float32
    # tensor with a numpy/list partner -> tensor out, tensor's dtype
    out = P.axis_angle_between(u, [0.0, 0.0, 1.0])
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    # numpy stays numpy
    assert isinstance(P.axis_to_quat(np.array([0.0, 0.0, 1.0])), np.ndarray)


def test_torch_gradcheck(rng):
    from torch.autograd import gradcheck

    gen = torch.tensor(unit(rng.normal(size=(6, 3))), dtype=torch.float64, requires_grad=True)
    q = torch.tensor(rng.normal(size=(6, 4)), dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda x: P.axis_to_angles(x), (gen,))
    assert gradcheck(P.quat_to_matrix, (q,))
    assert gradcheck(P.quat_angle, (q,))
    Rq = P.quat_to_matrix(q.detach()).requires_grad_(True)
    assert gradcheck(P.rotation_angle, (Rq,))
    assert gradcheck(P.axis_to_quat, (gen,))
    # axis_to_quat is smooth through +z (a common initial guess)
    zp = torch.tensor([[0.0, 0.0, 1.0], [1e-3, -2e-3, 1.0]], dtype=torch.float64, requires_grad=True)
    assert gradcheck(P.axis_to_quat, (zp,))
    other = torch.tensor(unit(rng.normal(size=(6, 3))), dtype=torch.float64)
    assert gradcheck(lambda x: P.axis_angle_between(x, other), (gen,))
    R = torch.tensor(Rotation.random(4, random_state=3).as_matrix(), dtype=torch.float64, requires_grad=True)
    assert gradcheck(P.matrix_to_quat, (R,))
    q1 = torch.tensor(rng.normal(size=(6, 4)), dtype=torch.float64)
    qn = (q.detach() / q.detach().norm(dim=-1, keepdim=True)).requires_grad_(True)
    assert gradcheck(lambda x: P.quat_slerp(x, q1 / q1.norm(dim=-1, keepdim=True), 0.3), (qn,))


def test_torch_gradients_finite_at_singular_points():
    u = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64, requires_grad=True)
    th, ph = P.axis_to_angles(u)
    (th.sum() + ph.sum() + P.axis_to_quat(u).sum() + P.axis_angle_between(u, u.detach()).sum()).backward()
    assert torch.isfinite(u.grad).all()
