"""calib.track.record.record_stream on the simulated bench (the plant, SimRobot, the firmware
emulator on a pty read by ArrayLink, the simulated tracker), the time-dependent pose of the
plant, and the UR driver's servo path over tests/fake_rtde.py.

The trajectories are short (≤ 2 s at 200 Hz; the emulator does not pace its frames), so a
recording takes a few seconds.
"""

from __future__ import annotations

import dataclasses
import os
import threading

import numpy as np
import pytest
from fake_rtde import FakeURController
from typer.testing import CliRunner

import calib.track.record as stream_mod
from calib.bench.connect import SimFaults, make_plant
from calib.bench.devices.robot.base import ServoPath, servo_path
from calib.bench.devices.robot.envelope import EnvelopeError, check_targets
from calib.bench.devices.robot.faults import ConnectionLost, ProtectiveStop, RobotFault
from calib.bench.devices.robot.mapping import magnet_pose_for_tcp, to_array
from calib.bench.devices.robot.ur import URRobot
from calib.cli import app
from calib.config.bench import load_bench
from calib.config.trajectory import load_trajectory
from calib.data.dataset import read_dataset, validate_file
from calib.track.record import record_stream

LAG_S = 0.023
RATE_HZ = 200.0
TRACKER_HZ = 100.0
NOISE_T = 2.5e-7  # the default bench's sensor noise per axis and reading

LINE = """
[trajectory]
name = "short-line"
kind = "line"
duration_s = {duration}
sensor_rate_hz = 200.0
tracker_rate_hz = 100.0
ramp_s = 0.3

[trajectory.line]
start_m = [-0.030, -0.020, {z0}]
end_m = [0.030, 0.020, 0.110]
passes = {passes}

[trajectory.axis]
law = "fixed"
axis = [0.0, 1.0, 0.0]
"""


def trajectory(folder, duration=2.0, z0=0.090, name="short.toml"):
    """A line there and back in 2 s (there only in 1 s): peak speed ~0.1 m/s."""
    path = folder / name
    path.write_text(LINE.format(duration=duration, z0=z0, passes=2 if duration >= 2 else 1))
    return load_trajectory(path)


@pytest.fixture(scope="module")
def cfg():
    """The default simulated bench with a tracker lag, and an arm without repeatability
    error (so the plant's body is exactly on the commanded path)."""
    base = load_bench()
    return dataclasses.replace(base, tracker_lag_s=LAG_S,
                               sim=dataclasses.replace(base.sim, robot_repeatability_m=0.0))


@pytest.fixture
def benches(monkeypatch):
    """Every bench record_stream opens, to look at the devices afterwards."""
    opened = []
    real = stream_mod.open_bench

    def spy(*a, **kw):
        b = real(*a, **kw)
        opened.append(b)
        return b

    monkeypatch.setattr(stream_mod, "open_bench", spy)
    return opened


def expected_readings(cfg, traj, t, t0):
    """The plant's noise-free readings at array times ``t`` with the body where the arm's
    servo path puts it (TCP pose at t - t0 → the magnet frame on the tool), from a plant with
    the same hidden truth."""
    plant = make_plant(cfg)
    path = servo_path(traj.poses, traj.duration_s, cfg.geometry, cfg.envelope)
    out = np.empty((t.size, cfg.array.n, 3))
    for i in range(0, t.size, 20):  # 0.1 s share one plant time: drifts far below the noise
        sl = slice(i, i + 20)
        tcp = path.tcp_at(t[sl] - t0)
        bodies = [to_array(p, cfg.geometry) @ cfg.geometry.magnet_in_tcp for p in tcp]
        R = np.stack([b.R for b in bodies])
        pos = np.stack([np.r_[b.t, b.R[:, 2]] for b in bodies])
        out[sl] = plant.readings_at(pos, float(np.median(t[sl])), body_R=R)
    return out


def reading_rms(B, expected) -> float:
    return float(np.sqrt(np.mean((B - expected) ** 2)))


# ------------------------------------------------------------------------------ end to end


def test_a_short_trajectory_is_recorded_end_to_end(cfg, tmp_path, benches):
    traj = trajectory(tmp_path)
    out = tmp_path / "stream.h5"
    seen, captures = [], []
    res = record_stream(cfg, traj, out, on_frame=lambda k, t, B: seen.append((k, t, B.copy())),
                        on_background=lambda when, B, t: captures.append((when, B.copy(), t.copy())))

    assert res.complete and res.stopped is None and res.out == str(out)
    assert res.n_planned == res.n_frames == round(traj.duration_s * RATE_HZ) == 400
    assert res.n_background == 2 and res.frames_lost == 0 and res.crc_errors == 0
    assert validate_file(str(out)) == []
    assert CliRunner().invoke(app, ["validate", str(out)]).exit_code == 0

    ds = read_dataset(str(out))
    s = ds.stream
    t, B = s["t"], s["B"]
    # frame times: every frame of [t0, t0 + duration) on the array clock, none missing
    assert t.shape == (400,) and B.shape == (400, cfg.array.n, 3)
    assert res.t0_s - 1e-9 <= t[0] < res.t0_s + 1.0 / RATE_HZ and ds.attrs["stream_start_s"] == res.t0_s
    np.testing.assert_allclose(np.diff(t), 1.0 / RATE_HZ, atol=1e-9)
    # on_frame saw every frame, in order, as written
    assert [k for k, _, _ in seen] == list(range(400))
    np.testing.assert_allclose([x for _, x, _ in seen], t, atol=0)
    np.testing.assert_allclose(np.stack([b for _, _, b in seen]), B, atol=1e-12)

    # the readings are the plant's along the trajectory (to the sensor noise), and a 20 ms
    # error in where the body was would show
    expected = expected_readings(cfg, traj, t, res.t0_s)
    rms = reading_rms(B, expected)
    assert 0.8 * NOISE_T < rms < 1.25 * NOISE_T, rms
    assert reading_rms(B, expected_readings(cfg, traj, t - 0.02, res.t0_s)) > 2 * NOISE_T

    # the tracker: on its own clock, t_tracker = t_array + lag, at its rate
    pt, pose = s["pose_t"], s["pose"]
    assert pt.size >= 199 and np.all(np.diff(pt) > 0)
    np.testing.assert_allclose(np.diff(pt), 1.0 / TRACKER_HZ, atol=1e-9)
    assert t[0] + LAG_S - 1e-9 <= pt[0] < t[0] + LAG_S + 1.0 / TRACKER_HZ
    assert pt[-1] <= t[-1] + LAG_S + 1e-9
    err_lagged = np.linalg.norm(pose[:, :3] - traj.positions(pt - LAG_S - res.t0_s), axis=1)
    err_unlagged = np.linalg.norm(pose[:, :3] - traj.positions(pt - res.t0_s), axis=1)
    assert np.median(err_lagged) < 3e-4  # the tracker's noise (0.1 mm per axis)
    assert np.median(err_unlagged) > 3 * np.median(err_lagged)
    assert res.lag is not None and res.lag.ok and res.lag.lag_s == pytest.approx(LAG_S, abs=2e-3)
    assert ds.attrs["lag_estimate_s"] == pytest.approx(res.lag.lag_s)

    # what the file says about itself
    a = ds.attrs
    assert a["trajectory"] == "short-line" and a["trajectory_sha256"] == traj.sha256
    assert a["trajectory_file"] == traj.source and a["source"] == "sim"
    assert a["sensor_rate_hz"] == RATE_HZ and a["tracker_rate_hz"] == TRACKER_HZ
    assert a["frames_lost"] == 0 and a["crc_errors"] == 0 and a["stream_complete"] and a["stopped"] == ""
    assert a["sim_tracker_lag_s"] == LAG_S and a["tracker_invalid_samples"] == 0
    assert ds.n_configs == 0 and ds.background_B.shape == (2, stream_mod.BACKGROUND_SAMPLES, cfg.array.n, 3)
    # the captures were taken with the magnet off: far from the stream's readings; the
    # caller saw each as it was written ("before" ahead of the first frame)
    assert np.abs(ds.background_B.mean(axis=(0, 1)) - B.mean(axis=0)).max() > 1e-5
    assert [w for w, _, _ in captures] == ["before", "after"]
    np.testing.assert_allclose(np.stack([b for _, b, _ in captures]), ds.background_B, atol=1e-12)
    assert captures[0][2][-1] < t[0] < t[-1] < captures[1][2][0]
    assert not benches[-1].plant.following


def test_the_recording_counts_a_noisy_link_and_keeps_every_good_frame(cfg, tmp_path):
    traj = trajectory(tmp_path, duration=1.0)
    res = record_stream(cfg, traj, tmp_path / "noisy.h5", background=(),
                        faults=SimFaults(link_corrupt_prob=0.03, link_drop_prob=0.02, link_garbage_prob=0.05))
    assert res.complete
    assert res.crc_errors > 0 and res.frames_lost > 0
    ds = read_dataset(str(tmp_path / "noisy.h5"))
    t = ds.stream["t"]
    slots = np.round((t - t[0]) * RATE_HZ).astype(int)
    # every frame is on the grid; the missing slots are the frames lost or corrupted
    np.testing.assert_allclose((t - t[0]) * RATE_HZ, slots, atol=1e-6)
    assert res.n_frames + res.frames_lost >= 200 - 1 and res.n_frames < 200
    assert ds.attrs["frames_lost"] == res.frames_lost and ds.attrs["crc_errors"] == res.crc_errors
    expected = expected_readings(cfg, traj, t, res.t0_s)
    assert reading_rms(ds.stream["B"], expected) < 1.25 * NOISE_T


# ------------------------------------------------------------------------------ refusals


def test_a_trajectory_outside_the_envelope_is_refused_before_connecting(cfg, tmp_path, monkeypatch):
    def no_bench(*a, **kw):
        raise AssertionError("the bench must not be connected for a refused trajectory")

    monkeypatch.setattr(stream_mod, "open_bench", no_bench)
    low = trajectory(tmp_path, z0=0.030, name="low.toml")  # below the 45 mm clearance
    with pytest.raises(EnvelopeError) as e:
        record_stream(cfg, low, tmp_path / "out.h5")
    assert "magnet height" in str(e.value) or "z=" in str(e.value)
    # too fast for the envelope's speed cap (0.25 m/s): 300 mm there and back in 0.6 s
    fast_toml = tmp_path / "fast.toml"
    fast_toml.write_text(LINE.format(duration=0.8, z0=0.090, passes=2).replace("[-0.030, -0.020,", "[-0.11, -0.11,")
                         .replace("[0.030, 0.020, 0.110]", "[0.11, 0.11, 0.110]").replace("ramp_s = 0.3", "ramp_s = 0.1"))
    with pytest.raises(EnvelopeError, match="speed"):
        record_stream(cfg, load_trajectory(fast_toml), tmp_path / "out.h5")
    assert sorted(os.listdir(tmp_path)) == ["fast.toml", "low.toml"]  # no file, no temporary file


# ------------------------------------------------------------------------------ faults


def test_a_protective_stop_mid_trajectory_keeps_the_frames_before_it(cfg, tmp_path, benches):
    traj = trajectory(tmp_path)
    out = tmp_path / "stopped.h5"
    # moves: 0 the park pose (background), 1 the start, 2 the path: the arm stops halfway
    res = record_stream(cfg, traj, out, faults=SimFaults(protective_stop_at_move=2))

    assert not res.complete and "protective stop" in res.stopped and "\n" not in res.stopped
    assert res.out == str(out) and validate_file(str(out)) == []
    bench = benches[-1]
    assert bench.robot.stops >= 1 and not bench.plant.following
    ds = read_dataset(str(out))
    t = ds.stream["t"]
    # every frame up to the stop (halfway: 1 s of the 2), none after it
    assert res.n_frames == t.size == 200
    assert t[-1] < res.t0_s + traj.duration_s / 2
    np.testing.assert_allclose(np.diff(t), 1.0 / RATE_HZ, atol=1e-9)
    assert reading_rms(ds.stream["B"], expected_readings(cfg, traj, t, res.t0_s)) < 1.25 * NOISE_T
    assert ds.attrs["stream_complete"] == False and "protective stop" in ds.attrs["stopped"]  # noqa: E712
    assert ds.background_B.shape[0] == 1  # no capture after a stopped motion
    assert ds.stream["pose_t"][-1] <= t[-1] + LAG_S + 1e-9


def test_ctrl_c_mid_trajectory_stops_the_arm_and_keeps_a_valid_file(cfg, tmp_path, benches):
    traj = trajectory(tmp_path, duration=1.0)
    out = tmp_path / "ctrlc.h5"

    def on_frame(k, t, B):
        if k == 120:
            raise KeyboardInterrupt

    res = record_stream(cfg, traj, out, on_frame=on_frame, background=())  # Ctrl-C does not escape
    assert res.stopped == "interrupted (Ctrl-C)" and res.out == str(out)
    assert res.n_frames == 121  # the frame being shown when Ctrl-C came is kept
    assert validate_file(str(out)) == [] and read_dataset(str(out)).stream["t"].size == 121
    assert benches[-1].robot.stops >= 1 and not benches[-1].plant.following


def test_a_stop_request_ends_the_recording_early(cfg, tmp_path):
    traj = trajectory(tmp_path, duration=1.0)
    ev = threading.Event()
    res = record_stream(cfg, traj, tmp_path / "stop.h5", background=(),
                        on_frame=lambda k, t, B: ev.set() if k == 49 else None, stop=ev)
    assert res.stopped == "stopped on request" and res.n_frames == 50
    assert validate_file(str(tmp_path / "stop.h5")) == []


def test_a_crash_leaves_no_file(cfg, tmp_path):
    traj = trajectory(tmp_path, duration=1.0)
    before = set(os.listdir(tmp_path))

    def bug(k, t, B):
        if k == 10:
            raise ZeroDivisionError("a bug in the caller")

    with pytest.raises(ZeroDivisionError):
        record_stream(cfg, traj, tmp_path / "crash.h5", on_frame=bug, background=())
    assert set(os.listdir(tmp_path)) == before  # neither the file nor its temporary


def test_an_existing_file_is_refused_without_overwrite(cfg, tmp_path, monkeypatch):
    from calib.data.files import OutputError

    out = tmp_path / "x.h5"
    out.write_bytes(b"keep")
    monkeypatch.setattr(stream_mod, "open_bench", lambda *a, **k: pytest.fail("must not connect"))
    with pytest.raises(OutputError, match="exists"):
        record_stream(cfg, trajectory(tmp_path, duration=1.0), out)
    assert out.read_bytes() == b"keep"


# ------------------------------------------------------------------------------ the plant's motion


def test_the_plant_places_the_body_by_the_reading_time(cfg):
    plant = make_plant(cfg)
    rest = np.array([0.0, 0.0, 0.1, 1.0, 0.0, 0.0])
    plant.set_magnet_pose_array(rest)
    plant.sample_counts(0.5)  # a reading already produced at t = 0.5 s
    with pytest.raises(ValueError, match="not after the last reading"):
        plant.follow(lambda tau: (np.eye(3), np.zeros(3)), start_s=0.5)
    R0, t0 = plant.body_pose_at()

    def moving(tau):  # 0.1 m/s along x
        return R0, t0 + np.array([0.1 * tau, 0.0, 0.0])

    start = plant.follow(moving, start_s=1.0)
    assert start == 1.0 and plant.following
    assert plant.follow(moving, start_s=0.2, lead_s=0.1) == pytest.approx(0.6)  # at least 0.1 s after 0.5
    plant.follow(moving, start_s=1.0)
    np.testing.assert_allclose(plant.body_pose_at(0.9)[1], t0)  # before the start: at rest
    np.testing.assert_allclose(plant.body_pose_at(1.5)[1], t0 + [0.05, 0, 0])
    # readings follow: at 1.5 s the field is the one of the body 50 mm along x
    still = make_plant(cfg)
    still.set_body_pose_array(R0, t0 + [0.05, 0, 0])
    np.testing.assert_allclose(plant.ideal_reading(1.5), still.ideal_reading(1.5), rtol=1e-12, atol=1e-18)
    # the tracker sees the same motion, on its clock (t_tracker = t + lag)
    view = plant.tracker_clock(0.02)
    view.time_s = 1.52
    np.testing.assert_allclose(view.body_pose_tracker()[0], plant.body_pose_tracker(1.5)[0], atol=1e-15)
    assert plant.hold(1.5) == 1.5 and not plant.following
    np.testing.assert_allclose(plant.body_pose_at(9.0)[1], t0 + [0.05, 0, 0])


# ------------------------------------------------------------------------------ the UR driver


@pytest.fixture(scope="module")
def path(cfg, tmp_path_factory):
    traj = trajectory(tmp_path_factory.mktemp("ur"), duration=1.0)
    return servo_path(traj.poses, traj.duration_s, cfg.geometry, cfg.envelope)


def ur(cfg, ctrl, **kw):
    robot = URRobot("fake", cfg.geometry, cfg.envelope, speed=cfg.speed_m_s, accel=cfg.accel_m_s2,
                    control_factory=ctrl.control_factory, receive_factory=ctrl.receive_factory, **kw)
    robot.connect()
    return robot


def sent_poses(ctrl) -> np.ndarray:
    return np.array([c["pose"] for c in ctrl.servoL_calls])


def inside(cfg, poses) -> bool:
    T = [to_array(p, cfg.geometry) for p in poses]
    return check_targets(cfg.envelope, T, np.stack([magnet_pose_for_tcp(x, cfg.geometry) for x in T])) == []


def test_ur_follow_streams_every_target_once_at_the_controller_rate(cfg, path):
    ctrl = FakeURController(start_pose=path.tcp_base[0])
    robot = ur(cfg, ctrl)
    res = robot.follow(path)
    assert not res.stopped and res.n_sent == len(path) == 501
    np.testing.assert_allclose(sent_poses(ctrl), path.tcp_base, atol=0)
    assert inside(cfg, sent_poses(ctrl))
    assert all(c["time"] == 0.002 and 0.03 <= c["lookahead_time"] <= 0.2 and 100 <= c["gain"] <= 2000
               for c in ctrl.servoL_calls)
    assert ctrl.n_waits == len(path) and ctrl.servoStop_calls == [robot.stop_accel]  # decelerated at the end

    cb3 = FakeURController(start_pose=path.tcp_base[0], step_time_s=0.008)  # 125 Hz: every 4th target
    ur(cfg, cb3).follow(path)
    np.testing.assert_allclose(sent_poses(cb3), path.tcp_base[::4], atol=0)
    assert all(c["time"] == 0.008 for c in cb3.servoL_calls)


def test_ur_never_receives_a_pose_outside_the_envelope(cfg, path):
    bad = path.tcp_base.copy()
    bad[300, 2] -= 0.2  # one target 200 mm lower: below the clearance
    tampered = ServoPath(bad, path.magnet, path.rate_hz)
    ctrl = FakeURController(start_pose=path.tcp_base[0])
    with pytest.raises(EnvelopeError, match="servo path refused"):
        ur(cfg, ctrl).follow(tampered)
    assert ctrl.servoL_calls == []  # nothing was sent, not even the targets before it
    jump = path.tcp_base.copy()
    jump[300:, 0] += 0.01  # a 10 mm step in 2 ms: 5 m/s
    ctrl = FakeURController(start_pose=path.tcp_base[0])
    with pytest.raises(EnvelopeError, match="speed"):
        ur(cfg, ctrl).follow(ServoPath(jump, path.magnet, path.rate_hz))
    assert ctrl.servoL_calls == []
    # and the arm must be at the path's start
    ctrl = FakeURController(start_pose=path.tcp_base[0] + [0.01, 0, 0, 0, 0, 0])
    with pytest.raises(RobotFault, match="from the path's first target"):
        ur(cfg, ctrl).follow(path)
    assert ctrl.servoL_calls == []


def test_ur_follow_stops_decelerating_on_a_protective_stop_a_stop_request_and_ctrl_c(cfg, path):
    ctrl = FakeURController(start_pose=path.tcp_base[0], protective_stop_at_servo=100)
    with pytest.raises(ProtectiveStop) as e:
        ur(cfg, ctrl).follow(path)
    assert len(ctrl.servoL_calls) == 101 and ctrl.servoStop_calls  # nothing sent after it; decelerated
    assert e.value.at_s > 0 and "\n" not in str(e.value)

    ctrl = FakeURController(start_pose=path.tcp_base[0])
    res = ur(cfg, ctrl).follow(path, stop=lambda: len(ctrl.servoL_calls) >= 50)  # a stop after 50 targets
    assert res.stopped and res.n_sent == 50 and len(ctrl.servoL_calls) == 50 and ctrl.servoStop_calls

    ctrl = FakeURController(start_pose=path.tcp_base[0], interrupt_at_servo=20)
    with pytest.raises(KeyboardInterrupt):
        ur(cfg, ctrl).follow(path)
    assert len(ctrl.servoL_calls) == 21 and ctrl.servoStop_calls

    ctrl = FakeURController(start_pose=path.tcp_base[0], connection_lost_at_servo=30)
    with pytest.raises(ConnectionLost, match="not resumed|servoL failed"):
        ur(cfg, ctrl, reconnect_attempts=0).follow(path)
    assert len(ctrl.servoL_calls) == 31
