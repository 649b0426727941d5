"""Tests of calib.bench.devices.robot: registration, magnet->TCP mapping, envelope, UR driver, sim."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from fake_rtde import FakeURController
from helpers import random_rotations, unit
from scipy.spatial.transform import Rotation

from calib.bench.devices.robot.base import Robot, execute_plan
from calib.bench.devices.robot.envelope import (
    EnvelopeError,
    Violation,
    check_motion,
    check_targets,
    plan_tcp_targets,
)
from calib.bench.devices.robot.faults import (
    ConnectionLost,
    EmergencyStop,
    MoveFailed,
    PoseMismatch,
    ProtectiveStop,
    RobotFault,
)
from calib.bench.devices.robot.mapping import magnet_pose_for_tcp, tcp_for_magnet, tcp_tilt_deg, to_array, to_base
from calib.bench.devices.robot.sim import SimRobot
from calib.bench.devices.robot.ur import URRobot
from calib.config.devices import RobotGeometry, SafetyEnvelope
from pirnet.pose import axis_angle_between
from pirnet.rigid import Transform, fit_rigid

# --------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------

ROBOT_TABLE = {
    "host": "192.168.0.10",  # not geometry: ignored by RobotGeometry.from_dict
    "array_in_base": [0.45, -0.05, 0.02, 0.0, 0.0, math.radians(30)],
    "magnet_offset_tcp_m": [0.002, -0.001, 0.06],
    "magnet_axis_tcp": [0.0, 0.0, 1.0],
}
ENVELOPE_TABLE = {
    "x_m": [-0.1, 0.1],
    "y_m": [-0.1, 0.1],
    "z_m": [0.03, 0.2],
    "min_clearance_m": 0.02,
    "max_tilt_deg": 60.0,
    "max_speed_m_s": 0.25,
    "max_accel_m_s2": 1.2,
}


@pytest.fixture
def geometry() -> RobotGeometry:
    return RobotGeometry.from_dict(ROBOT_TABLE)


@pytest.fixture
def envelope() -> SafetyEnvelope:
    return SafetyEnvelope.from_dict(ENVELOPE_TABLE)


def _axes_near_down(rng, n, max_deg):
    """n unit axes within max_deg of -z."""
    theta = np.radians(rng.uniform(0, max_deg, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)], axis=1)


def valid_plan(n=20, seed=1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(-0.08, 0.08, n), rng.uniform(-0.08, 0.08, n), rng.uniform(0.05, 0.12, n)], 1)
    return np.concatenate([pos, _axes_near_down(rng, n, 40)], axis=1)


def ur_robot(geometry, envelope, controller, **kw) -> URRobot:
    kw.setdefault("reconnect_delay_s", 0.0)
    robot = URRobot("ur-test", geometry, envelope, control_factory=controller.control_factory,
                    receive_factory=controller.receive_factory, **kw)
    robot.connect()
    return robot


# --------------------------------------------------------------------------------------
# transforms and registration
# --------------------------------------------------------------------------------------


def test_registration_round_trip(geometry):
    # array_in_base is the array frame's pose in the base frame: its origin sits at (0.45, -0.05, 0.02)
    origin_in_base = geometry.array_to_base.apply([0.0, 0.0, 0.0])
    np.testing.assert_allclose(origin_in_base, [0.45, -0.05, 0.02], atol=1e-15)
    np.testing.assert_allclose(geometry.base_to_array.apply(origin_in_base), 0.0, atol=1e-15)
    # array +x is base direction rotated by 30 deg about base z
    np.testing.assert_allclose(geometry.array_to_base.apply_vector([1, 0, 0]),
                               [math.cos(math.radians(30)), math.sin(math.radians(30)), 0], atol=1e-15)
    # base_to_array given directly gives the same transform
    table = dict(ROBOT_TABLE)
    del table["array_in_base"]
    table["base_to_array"] = geometry.base_to_array.to_pose6().tolist()
    g2 = RobotGeometry.from_dict(table)
    np.testing.assert_allclose(g2.base_to_array.matrix, geometry.base_to_array.matrix, atol=1e-14)
    table["base_to_array"] = geometry.base_to_array.matrix.tolist()  # 4x4 form
    np.testing.assert_allclose(RobotGeometry.from_dict(table).base_to_array.matrix,
                               geometry.base_to_array.matrix, atol=0)
    # TCP base -> array -> base
    rng = np.random.default_rng(3)
    tcp_base = Transform(random_rotations(rng), rng.normal(size=3))
    back = to_base(to_array(tcp_base, geometry), geometry)
    np.testing.assert_allclose(back.matrix, tcp_base.matrix, atol=1e-14)
    # fit from fiducial pairs recovers base_to_array
    fid_array = rng.uniform(-0.1, 0.1, (6, 3))
    fid_base = geometry.array_to_base.apply(fid_array)
    fit = fit_rigid(fid_base, fid_array)
    np.testing.assert_allclose(fit.transform.matrix, geometry.base_to_array.matrix, atol=1e-12)
    assert fit.rms_m < 1e-12


def _edited(table: dict, change: dict) -> dict:
    """A copy of a config table with keys replaced (None: removed)."""
    out = dict(table)
    for k, v in change.items():
        if v is None:
            del out[k]
        else:
            out[k] = v
    return out


@pytest.mark.parametrize("change, key", [
    ({"array_in_base": None}, "robot.base_to_array: missing"),
    ({"base_to_array": [0, 0, 0, 0, 0, 0]}, "robot.base_to_array: give either"),
    ({"array_in_base": [0, 0, 0, 0, 0]}, "robot.array_in_base"),
    ({"array_in_base": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "robot.array_in_base: the 3x3"),
    ({"array_in_base": [0, 0, "x", 0, 0, 0]}, "robot.array_in_base"),
    ({"magnet_axis_tcp": [0, 0, 0.98]}, "robot.magnet_axis_tcp: not a unit vector"),
    ({"magnet_axis_tcp": None}, "robot.magnet_axis_tcp: missing"),
    ({"magnet_offset_tcp_m": [0, 0]}, "robot.magnet_offset_tcp_m"),
    ({"magnet_offset_tcp_m": [0, 0, float("nan")]}, "robot.magnet_offset_tcp_m: not finite"),
    ({"magnet_offset_tcp_m": [0, 0, True]}, "robot.magnet_offset_tcp_m"),
])
def test_geometry_from_dict_names_the_key(change, key):
    with pytest.raises(ValueError) as e:
        RobotGeometry.from_dict(_edited(ROBOT_TABLE, change))
    assert str(e.value).startswith(key), str(e.value)


@pytest.mark.parametrize("change, key", [
    ({"z_m": [0.2, 0.1]}, "robot.envelope.z_m: lower bound"),
    ({"x_m": [0.1]}, "robot.envelope.x_m"),
    ({"max_tilt_deg": None}, "robot.envelope.max_tilt_deg: missing"),
    ({"max_tilt_deg": 200}, "robot.envelope.max_tilt_deg"),
    ({"min_clearance_m": -0.01}, "robot.envelope.min_clearance_m"),
    ({"max_sped_m_s": 0.1}, "robot.envelope.max_sped_m_s: unknown key"),
    ({"max_speed_m_s": 0}, "robot.envelope.max_speed_m_s"),
])
def test_envelope_from_dict_names_the_key(change, key):
    with pytest.raises(ValueError) as e:
        SafetyEnvelope.from_dict(_edited(ENVELOPE_TABLE, change))
    assert str(e.value).startswith(key), str(e.value)


# --------------------------------------------------------------------------------------
# magnet target -> TCP target
# --------------------------------------------------------------------------------------

GEOMETRIES = {
    "axis_along_tool_z": ([0.002, -0.001, 0.06], [0, 0, 1]),
    "axis_along_minus_tool_z": ([0.0, 0.0, 0.05], [0, 0, -1]),
    "axis_sideways": ([0.01, 0.0, 0.04], [1, 0, 0]),
    "axis_generic": ([0.003, 0.02, 0.05], unit([0.3, -0.5, 0.8])),
}


def _geometry(name, b2a=None):
    off, ax = GEOMETRIES[name]
    return RobotGeometry(b2a or Transform.from_pose6([0.1, 0.2, -0.3, 0.2, -0.1, 1.0]), off, ax)


@pytest.mark.parametrize("name", GEOMETRIES)
def test_tcp_for_magnet_puts_magnet_exactly_on_target(name):
    g = _geometry(name)
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(300, 3))
    axes[:4] = [[0, 0, -1], [0, 0, 1], [1, 0, 0], g.magnet_axis_tcp]  # special cases
    for ax in axes:
        target = np.concatenate([rng.uniform(-0.1, 0.1, 3), unit(ax)])
        T = tcp_for_magnet(target, g)
        np.testing.assert_allclose(T.R.T @ T.R, np.eye(3), atol=1e-14)
        assert np.linalg.det(T.R) == pytest.approx(1.0, abs=1e-14)
        m = magnet_pose_for_tcp(T, g)
        assert np.max(np.abs(m[:3] - target[:3])) < 1e-12
        assert np.max(np.abs(m[3:] - target[3:])) < 1e-12
        # deterministic
        np.testing.assert_array_equal(tcp_for_magnet(target, g).matrix, T.matrix)


@pytest.mark.parametrize("name", GEOMETRIES)
def test_tcp_for_magnet_minimises_tilt_over_the_roll_family(name):
    g = _geometry(name)
    rng = np.random.default_rng(11)
    psis = np.linspace(-np.pi, np.pi, 3601)
    for _ in range(40):
        u = unit(rng.normal(size=3))
        target = np.concatenate([[0.0, 0.0, 0.08], u])
        T = tcp_for_magnet(target, g)
        chosen = tcp_tilt_deg(T)
        # brute force over the family: rotate the chosen TCP about the target axis through the magnet
        Rs = Rotation.from_rotvec(psis[:, None] * u).as_matrix() @ T.R
        brute = np.degrees(axis_angle_between(Rs[:, :, 2], [0.0, 0.0, -1.0]))
        assert chosen <= brute.min() + 1e-9, (chosen, brute.min())
        # every member of the family carries the magnet on target: it is the right family
        np.testing.assert_allclose(Rs @ g.magnet_axis_tcp, np.broadcast_to(u, (len(psis), 3)), atol=1e-12)


def test_tcp_for_magnet_tilt_zero_when_possible_and_roll_hint_breaks_ties():
    g = _geometry("axis_along_tool_z")
    down = np.array([0.0, 0.0, 0.05, 0.0, 0.0, -1.0])  # magnet axis along tool z pointing down: tilt 0
    T = tcp_for_magnet(down, g)
    assert tcp_tilt_deg(T) < 1e-7
    # tilt does not depend on roll here: the TCP x-axis goes along the hint (default array +x)
    np.testing.assert_allclose(T.R[:, 0], [1, 0, 0], atol=1e-12)
    T = tcp_for_magnet(down, g, roll_hint=[0, 1, 0])
    np.testing.assert_allclose(T.R[:, 0], [0, 1, 0], atol=1e-12)
    T = tcp_for_magnet(down, g, roll_hint=math.pi / 2)  # angle about array z
    np.testing.assert_allclose(T.R[:, 0], [0, 1, 0], atol=1e-12)
    # sideways magnet and a horizontal target axis: the tool can point straight down
    T = tcp_for_magnet([0, 0, 0.05, 0.6, 0.8, 0.0], _geometry("axis_sideways"))
    assert tcp_tilt_deg(T) < 1e-7


@pytest.mark.parametrize("tilt_rad", [1e-9, 0.3, math.pi / 2, math.pi - 1e-9])
def test_tcp_tilt_is_accurate_at_every_angle(tilt_rad):
    down = np.diag([1.0, -1.0, -1.0])  # tool z along the array's -z
    R = Rotation.from_rotvec([0.0, tilt_rad, 0.0]).as_matrix() @ down
    assert tcp_tilt_deg(Transform(R)) == pytest.approx(math.degrees(tilt_rad), rel=1e-12)
    # batched over rotations
    np.testing.assert_allclose(tcp_tilt_deg(np.stack([R, down])), [math.degrees(tilt_rad), 0.0], rtol=1e-12)


# --------------------------------------------------------------------------------------
# the envelope and whole-plan refusal
# --------------------------------------------------------------------------------------


def test_violation_display():
    assert str(Violation(12, "z", 41.0, 50.0, "mm", "<")) == "#12 z=41.0 mm < 50.0 mm"
    assert str(Violation(40, "tilt", 72.3, 60.0, "deg", ">")) == "#40 tilt=72.3° > 60.0°"


def test_envelope_checks_tcp_clearance_and_reports_each_limit(envelope):
    T = Transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.01])  # TCP pointing down, 10 mm high
    v = check_targets(envelope, [T], [[0.0, 0.0, 0.05, 0, 0, -1]])
    assert [x.quantity for x in v] == ["TCP height"]
    assert v[0].value == pytest.approx(10.0) and v[0].limit == pytest.approx(20.0)
    T_ok = Transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.05])
    assert check_targets(envelope, [T_ok], [[0.0, 0.0, 0.05, 0, 0, -1]]) == []
    assert [x.quantity for x in check_targets(envelope, [T_ok], [[0.0, 0.25, 0.05, 0, 0, -1]])] == ["y"]
    assert check_targets(envelope, [T_ok], [[np.nan, 0, 0.05, 0, 0, -1]])[0].relation == "not finite"
    assert [x.quantity for x in check_motion(envelope, 0.3, 2.0)] == ["speed", "accel"]


def _bad_target(kind):
    plan = valid_plan(20)
    if kind == "below_clearance":
        plan[7, 2] = 0.015
        expect = ["#7 magnet height=15.0 mm < 20.0 mm", "#7 z=15.0 mm < 30.0 mm"]
    elif kind == "beyond_box":
        plan[7, 0] = 0.15
        expect = ["#7 x=150.0 mm > 100.0 mm"]
    else:
        th = math.radians(70)
        plan[7, 3:] = [math.sin(th), 0.0, -math.cos(th)]
        expect = ["#7 tilt=70.0° > 60.0°"]
    return plan, expect


@pytest.mark.parametrize("kind", ["below_clearance", "beyond_box", "over_tilt"])
def test_plan_with_one_bad_target_is_refused_whole_and_nothing_is_sent(geometry, envelope, kind):
    plan, expect = _bad_target(kind)
    ctrl = FakeURController()
    robot = ur_robot(geometry, envelope, ctrl)
    with pytest.raises(EnvelopeError) as e:
        execute_plan(robot, plan, geometry, envelope)
    msg = str(e.value)
    assert msg.startswith("plan refused: 1 of 20 targets leave the safety envelope: "), msg
    for part in expect:
        assert part in msg
    assert {v.index for v in e.value.violations} == {7}
    assert ctrl.n_moveL == 0
    assert not any(c.startswith("Control.move") for c in ctrl.calls)
    sim = SimRobot(geometry, envelope)
    sim.connect()
    with pytest.raises(EnvelopeError):
        execute_plan(sim, plan, geometry, envelope)
    assert sim.n_moves == 0


def test_refusal_lists_every_violation(geometry, envelope):
    plan = valid_plan(30)
    plan[[3, 9, 21], 2] = 0.01
    with pytest.raises(EnvelopeError) as e:
        plan_tcp_targets(plan, geometry, envelope)
    assert "3 of 30 targets" in str(e.value)
    assert all(f"#{i} " in str(e.value) for i in (3, 9, 21))


def test_magnet_dipping_during_a_move_is_refused(envelope):
    g = RobotGeometry(Transform(), [0.0, 0.0, 0.08], [0, 0, 1])
    env = SafetyEnvelope(envelope.x_m, envelope.y_m, envelope.z_m, 0.02, 65.0)
    s, c = math.sin(math.radians(60)), math.cos(math.radians(60))
    plan = np.array([[0.03, 0.0, 0.05, s, 0.0, -c], [-0.03, 0.0, 0.05, -s, 0.0, -c]])
    with pytest.raises(EnvelopeError) as e:
        plan_tcp_targets(plan, g, env)
    assert "#0->#1 (during the move) magnet height" in str(e.value)
    assert "1 of 1 moves between targets" in str(e.value)
    plan_tcp_targets(plan, g, env, check_moves=False)  # endpoints alone are inside


def test_malformed_plans_are_value_errors(geometry, envelope):
    plan = valid_plan(5)
    with pytest.raises(ValueError, match="shape"):
        plan_tcp_targets(plan[:, :5], geometry, envelope)
    bad = plan.copy()
    bad[2, 3:] *= 1.1
    with pytest.raises(ValueError, match="unit norm at #2"):
        plan_tcp_targets(bad, geometry, envelope)
    bad = plan.copy()
    bad[4, 0] = np.inf
    with pytest.raises(ValueError, match="not finite at #4"):
        plan_tcp_targets(bad, geometry, envelope)


def test_valid_plan_is_sent_exactly_as_planned(geometry, envelope):
    plan = valid_plan(25)
    tcp_base, tcp_array = plan_tcp_targets(plan, geometry, envelope)
    for T, pose, target in zip(tcp_array, tcp_base, plan):
        np.testing.assert_allclose(magnet_pose_for_tcp(T, geometry), target, atol=1e-12)
        np.testing.assert_array_equal(to_base(T, geometry).to_pose6(), pose)
    ctrl = FakeURController()
    robot = ur_robot(geometry, envelope, ctrl, speed=0.1, accel=0.5)
    assert isinstance(robot, Robot)
    seen = []
    reached = execute_plan(robot, plan, geometry, envelope, on_reached=lambda i, p: seen.append(i))
    assert ctrl.n_moveL == 25
    sent = np.array([c["pose"] for c in ctrl.moveL_calls])
    np.testing.assert_array_equal(sent, tcp_base)
    assert all(c["speed"] == 0.1 and c["acceleration"] == 0.5 and not c["asynchronous"] for c in ctrl.moveL_calls)
    np.testing.assert_array_equal(reached, tcp_base)
    assert seen == list(range(25))
    # the base-frame poses put the magnet on target
    for pose, target in zip(tcp_base, plan):
        np.testing.assert_allclose(magnet_pose_for_tcp(to_array(pose, geometry), geometry), target, atol=1e-12)
    robot.close()
    assert "Control.stopScript" in ctrl.calls and "Control.disconnect" in ctrl.calls


# --------------------------------------------------------------------------------------
# URRobot over the fakes
# --------------------------------------------------------------------------------------


def test_protective_stop_mid_plan_raises_and_sends_nothing_more(geometry, envelope):
    ctrl = FakeURController(protective_stop_at_move=3)
    robot = ur_robot(geometry, envelope, ctrl)
    with pytest.raises(ProtectiveStop) as e:
        execute_plan(robot, valid_plan(10), geometry, envelope)
    msg = str(e.value)
    assert "at target #3 of 10" in msg and "protective stop" in msg and "safety mode 3" in msg
    assert "teach pendant" in msg and "\n" not in msg
    assert ctrl.n_moveL == 4
    with pytest.raises(ProtectiveStop):
        robot.move_to(plan_tcp_targets(valid_plan(10), geometry, envelope)[0][4])
    assert ctrl.n_moveL == 4  # refused before moveL: the state is checked first


def test_connection_lost_then_reconnect_succeeds_and_plan_continues(geometry, envelope):
    ctrl = FakeURController(connection_lost_at_move=2, reconnect_failures=1)
    sleeps = []
    robot = ur_robot(geometry, envelope, ctrl, reconnect_attempts=3, sleep=sleeps.append, reconnect_delay_s=0.5)
    plan = valid_plan(6)
    tcp_base, _ = plan_tcp_targets(plan, geometry, envelope)
    reached = execute_plan(robot, plan, geometry, envelope)
    np.testing.assert_array_equal(reached, tcp_base)
    assert ctrl.n_moveL == 7  # move 2 sent again after the reconnect
    assert ctrl.moveL_calls[2]["pose"] == ctrl.moveL_calls[3]["pose"] == list(tcp_base[2])
    assert robot.reconnects == 1 and ctrl.reconnect_calls >= 2 and sleeps == [0.5]


def test_reconnect_fails_raises_connection_lost(geometry, envelope):
    ctrl = FakeURController(connection_lost_at_move=2, reconnect_failures=math.inf)
    robot = ur_robot(geometry, envelope, ctrl, reconnect_attempts=3)
    with pytest.raises(ConnectionLost) as e:
        execute_plan(robot, valid_plan(6), geometry, envelope)
    assert "3 reconnect attempts failed" in str(e.value) and "network" in str(e.value)
    assert e.value.target_index == 2
    assert ctrl.reconnect_calls == 3
    assert ctrl.n_moveL == 3


def test_moveL_returning_false_is_a_robot_fault(geometry, envelope):
    ctrl = FakeURController(false_at_move=1)
    robot = ur_robot(geometry, envelope, ctrl)
    with pytest.raises(MoveFailed) as e:
        execute_plan(robot, valid_plan(5), geometry, envelope)
    assert isinstance(e.value, RobotFault) and "returned False" in str(e.value)
    assert ctrl.n_moveL == 2


def test_pose_mismatch_after_move_is_a_robot_fault(geometry, envelope):
    ctrl = FakeURController(reach_error=[0.002, 0, 0, 0, 0, 0])
    robot = ur_robot(geometry, envelope, ctrl)
    with pytest.raises(PoseMismatch, match="2.00 mm"):
        execute_plan(robot, valid_plan(5), geometry, envelope)
    assert ctrl.n_moveL == 1
    ctrl = FakeURController(reach_error=[0.0002, 0, 0, 0, 0, 0])  # within 0.5 mm
    execute_plan(ur_robot(geometry, envelope, ctrl), valid_plan(5), geometry, envelope)


def test_pose_mismatch_measures_the_orientation_error(geometry, envelope):
    tcp_base, _ = plan_tcp_targets(valid_plan(1), geometry, envelope)
    target = tcp_base[0]
    # reported rotation vector 0.012 rad off in one component: the orientation error is the
    # angle of R_target^T R_reached, not the difference of the vectors
    err = np.array([0.0, 0.0, 0.0, 0.012, 0.0, 0.0])
    angle = (Rotation.from_rotvec(target[3:]).inv() * Rotation.from_rotvec(target[3:] + err[3:])).magnitude()
    assert abs(angle - 0.012) > 1e-4
    ctrl = FakeURController(reach_error=err)
    with pytest.raises(PoseMismatch, match=f"0.00 mm / {math.degrees(angle):.2f}°"):
        ur_robot(geometry, envelope, ctrl, angle_tol_deg=0.5).move_to(target)
    ur_robot(geometry, envelope, FakeURController(reach_error=err),
             angle_tol_deg=math.degrees(angle) * 1.001).move_to(target)
    # a 1e-8 rad tolerance, below what acos((trace - 1) / 2) resolves (here it reads 2.1e-8 rad
    # for an error of 3.8e-9 rad): the small error passes, one of 1.5e-8 rad does not
    tol_deg = math.degrees(1e-8)
    for d_rz, too_far in ((5e-9, False), (2e-8, True)):
        robot = ur_robot(geometry, envelope, FakeURController(reach_error=[0, 0, 0, 0, 0, d_rz]),
                         angle_tol_deg=tol_deg)
        if too_far:
            with pytest.raises(PoseMismatch):
                robot.move_to(target)
        else:
            robot.move_to(target)


def test_move_to_outside_envelope_is_refused_when_called_directly(geometry, envelope):
    ctrl = FakeURController()
    robot = ur_robot(geometry, envelope, ctrl)
    low = tcp_for_magnet([0.0, 0.0, 0.01, 0, 0, -1], geometry)  # magnet 10 mm above the array
    with pytest.raises(EnvelopeError, match="move refused: the target leaves the safety envelope: #0 z=10.0 mm"):
        robot.move_to(to_base(low, geometry).to_pose6())
    ok = to_base(tcp_for_magnet([0.0, 0.0, 0.05, 0, 0, -1], geometry), geometry).to_pose6()
    with pytest.raises(EnvelopeError, match="speed=300.0 mm/s > 250.0 mm/s"):
        robot.move_to(ok, speed=0.3)
    assert ctrl.n_moveL == 0
    robot.move_to(ok)
    assert ctrl.n_moveL == 1
    with pytest.raises(EnvelopeError):
        URRobot("h", geometry, envelope, speed=1.0)
    for kw in ({"angle_tol_deg": 0.0}, {"pos_tol_m": -1e-3}, {"reconnect_attempts": 1.5},
               {"reconnect_delay_s": float("inf")}):
        with pytest.raises(ValueError, match=f"^URRobot: {next(iter(kw))}: "):
            URRobot("h", geometry, envelope, **kw)


def test_keyboard_interrupt_during_moveL_stops_the_arm(geometry, envelope):
    ctrl = FakeURController(interrupt_at_move=1)
    robot = ur_robot(geometry, envelope, ctrl, stop_accel=4.0)
    with pytest.raises(KeyboardInterrupt):
        execute_plan(robot, valid_plan(5), geometry, envelope)
    assert ctrl.stopL_calls == [4.0]
    last_move = max(i for i, c in enumerate(ctrl.calls) if c == "Control.moveL")
    assert ctrl.calls.index("Control.stopL") > last_move
    assert ctrl.n_moveL == 2


def test_emergency_stop_and_failed_connect(geometry, envelope):
    ctrl = FakeURController()
    robot = ur_robot(geometry, envelope, ctrl)
    robot.check_ok()
    ctrl.trigger_emergency_stop()
    with pytest.raises(EmergencyStop, match="safety mode 7 ROBOT_EMERGENCY_STOP"):
        robot.check_ok()
    down = FakeURController(link_up=False)
    with pytest.raises(ConnectionLost, match="cannot connect to the UR controller at ur-test"):
        ur_robot(geometry, envelope, down)


# --------------------------------------------------------------------------------------
# SimRobot
# --------------------------------------------------------------------------------------


class RecordingPlant:
    def __init__(self):
        self.poses = []

    def set_magnet_pose_array(self, pose6):
        self.poses.append(np.array(pose6, dtype=float))


def test_sim_repeatability_noise_statistics(geometry, envelope):
    sim = SimRobot(geometry, envelope, repeatability_m=3e-5, seed=5)
    sim.connect()
    assert isinstance(sim, Robot)
    tcp_base, _ = plan_tcp_targets(valid_plan(40), geometry, envelope)
    errs = []
    for k in range(2000):
        target = tcp_base[k % len(tcp_base)]
        reached = sim.move_to(target)
        np.testing.assert_array_equal(sim.actual_tcp_pose(), reached)
        np.testing.assert_array_equal(reached[3:], target[3:])
        errs.append(reached[:3] - target[:3])
    errs = np.array(errs)
    std = errs.std(axis=0)
    assert np.all(np.abs(std / 3e-5 - 1) < 0.06), std
    assert np.all(np.abs(errs.mean(axis=0)) < 4 * 3e-5 / math.sqrt(len(errs)))
    assert abs(np.corrcoef(errs.T)[0, 1]) < 0.1  # independent per axis
    # reproducible by seed
    sim2 = SimRobot(geometry, envelope, repeatability_m=3e-5, seed=5)
    sim2.connect()
    np.testing.assert_array_equal(sim2.move_to(tcp_base[0]), tcp_base[0] + np.concatenate([errs[0], [0, 0, 0]]))


def test_sim_clock_uses_trapezoidal_move_time(geometry, envelope):
    start = to_base(tcp_for_magnet([0.0, 0.0, 0.1, 0, 0, -1], geometry), geometry).to_pose6()
    sim = SimRobot(geometry, envelope, repeatability_m=0.0, speed=0.05, accel=0.3, start_tcp_base=start)
    sim.connect()
    far = to_base(tcp_for_magnet([0.08, 0.06, 0.1, 0, 0, -1], geometry), geometry).to_pose6()
    sim.move_to(far)  # 100 mm at 50 mm/s, 0.3 m/s^2: cruise
    assert sim.sim_time_s == pytest.approx(0.1 / 0.05 + 0.05 / 0.3, rel=1e-12)
    near = to_base(tcp_for_magnet([0.08, 0.06, 0.101, 0, 0, -1], geometry), geometry).to_pose6()
    t0 = sim.sim_time_s
    sim.move_to(near)  # 1 mm: triangular profile
    assert sim.sim_time_s - t0 == pytest.approx(2 * math.sqrt(0.001 / 0.3), rel=1e-9)


def test_sim_faults_at_move_k_persist_until_reset(geometry, envelope):
    tcp_base, _ = plan_tcp_targets(valid_plan(8), geometry, envelope)
    sim = SimRobot(geometry, envelope, protective_stop_at_move=2)
    sim.connect()
    sim.move_to(tcp_base[0])
    sim.move_to(tcp_base[1])
    with pytest.raises(ProtectiveStop):
        sim.move_to(tcp_base[2])
    halfway = sim._pose[:3]
    np.testing.assert_allclose(halfway, (tcp_base[2][:3] + sim.commanded[1][:3]) / 2, atol=1e-4)
    for call in (lambda: sim.move_to(tcp_base[3]), sim.check_ok, sim.actual_tcp_pose):
        with pytest.raises(ProtectiveStop):
            call()
    assert sim.n_moves == 3
    sim.reset_faults()
    sim.move_to(tcp_base[3])
    assert sim.n_moves == 4

    sim = SimRobot(geometry, envelope, connection_lost_at_move=0)
    sim.connect()
    with pytest.raises(ConnectionLost):
        sim.move_to(tcp_base[0])
    with pytest.raises(ConnectionLost):
        sim.connect()
    with pytest.raises(ConnectionLost):
        sim.move_to(tcp_base[1])
    sim.reset_faults()
    sim.move_to(tcp_base[1])
    # execute_plan reports the target index
    sim = SimRobot(geometry, envelope, protective_stop_at_move=5)
    sim.connect()
    with pytest.raises(ProtectiveStop, match="at target #5 of 8"):
        execute_plan(sim, valid_plan(8), geometry, envelope)


def test_sim_informs_the_plant_of_the_magnet_pose(geometry, envelope):
    plant = RecordingPlant()
    sim = SimRobot(geometry, envelope, plant=plant, repeatability_m=0.0)
    sim.connect()
    plan = valid_plan(12)
    execute_plan(sim, plan, geometry, envelope)
    assert len(plant.poses) == 12
    np.testing.assert_allclose(np.array(plant.poses), plan, atol=1e-12)
    noisy = RecordingPlant()
    sim = SimRobot(geometry, envelope, plant=noisy, repeatability_m=3e-5, seed=1)
    sim.connect()
    execute_plan(sim, plan, geometry, envelope)
    d = np.array(noisy.poses) - plan
    assert 1e-6 < np.abs(d[:, :3]).max() < 2e-4 and np.abs(d[:, 3:]).max() < 1e-12
    # plant=None works, and a move outside the envelope is refused by the sim too
    sim = SimRobot(geometry, envelope)
    sim.connect()
    low = to_base(tcp_for_magnet([0.0, 0.0, 0.01, 0, 0, -1], geometry), geometry).to_pose6()
    with pytest.raises(EnvelopeError):
        sim.move_to(low)
    assert sim.n_moves == 0


def test_sim_requires_connect(geometry, envelope):
    sim = SimRobot(geometry, envelope)
    with pytest.raises(RobotFault, match="not connected"):
        sim.move_to(plan_tcp_targets(valid_plan(1), geometry, envelope)[0][0])


# --------------------------------------------------------------------------------------
# URSim (optional)
# --------------------------------------------------------------------------------------


@pytest.mark.skipif(not os.environ.get("URSIM_HOST"), reason="set URSIM_HOST to run against URSim")
def test_ursim_tiny_safe_move():
    pytest.importorskip("rtde_control")
    import rtde_receive

    host = os.environ["URSIM_HOST"]
    r = rtde_receive.RTDEReceiveInterface(host)
    start = np.array(r.getActualTCPPose())
    r.disconnect()
    # an array frame parallel to the base, its origin 0.2 m below the current TCP
    geometry = RobotGeometry(Transform(np.eye(3), -(start[:3] - [0.0, 0.0, 0.2])), [0, 0, 0], [0, 0, 1])
    envelope = SafetyEnvelope(x_m=(-0.01, 0.01), y_m=(-0.01, 0.01), z_m=(0.19, 0.21), min_clearance_m=0.15,
                              max_tilt_deg=180.0, max_speed_m_s=0.05, max_accel_m_s2=0.5)
    with URRobot(host, geometry, envelope, speed=0.02, accel=0.2) as robot:
        robot.check_ok()
        up = start.copy()
        up[2] += 0.005
        reached = robot.move_to(up)
        assert np.linalg.norm(reached[:3] - up[:3]) < 5e-4
        robot.move_to(start)
        with pytest.raises(EnvelopeError):
            robot.move_to(start + [0, 0, 0.05, 0, 0, 0])
