"""Tests for calib.bench.devices.tracker: registration, vendor normalisation, sim, replay, averaging."""

from __future__ import annotations

import asyncio
import math
import os
import time
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.bench.devices.tracker import nokov
from calib.bench.devices.tracker.base import (
    RigidBodySample,
    Tracker,
    TrackerError,
    TrackerLost,
    average_pose,
    invalid_sample,
)
from calib.bench.devices.tracker.nokov import NokovTracker, _nokov_to_sample
from calib.bench.devices.tracker.qualisys import QualisysTracker, _qtm_to_sample
from calib.bench.devices.tracker.registration import average_magnet_pose, magnet_pose_array
from calib.bench.devices.tracker.replay import CSV_COLUMNS, ReplayTracker, read_csv, record_csv
from calib.bench.devices.tracker.sim import SimTracker
from calib.config.devices import Registration
from pirnet.pose import quat_angle, quat_conj, quat_mul, quat_to_matrix
from pirnet.rigid import Transform


def quat_about(axis, angle):
    """Scalar-first quaternion of a rotation by ``angle`` about ``axis`` (via scipy, explicit)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * angle).as_quat(scalar_first=True)


def sample(q, p=(0.0, 0.0, 0.0), valid=True, body="magnet", t=0.0):
    return RigidBodySample(t, None, None, body, p, q, valid)


def angle_between_quats(a, b):
    """Rotation angle of a^-1 b, accurate for tiny angles (unlike 2 acos |a . b|)."""
    return float(quat_angle(quat_mul(quat_conj(a), b)))


# --------------------------------------------------------------------------------------
# registration
# --------------------------------------------------------------------------------------


def test_registration_known_transform_and_offset():
    # tracker -> array: 90 deg about z, then shift; body rotated 90 deg about x in the tracker.
    reg = Registration.from_dict({
        "system": "nokov",  # other [tracker] keys are the adapter's, ignored here
        "tracker_to_array": {"translation_m": [0.01, 0.02, 0.03],
                             "quat_wxyz": [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]},
        "body_to_magnet": {"offset_m": [0.0, 0.0, 0.01], "axis": [0, 0, 1]},
    })
    s = sample(quat_about([1, 0, 0], math.pi / 2), p=(0.1, 0.2, 0.3))
    pose = magnet_pose_array(reg, s)
    # by hand: Rx(90) z_body = (0,-1,0); centre_tracker = (0.1, 0.19, 0.3);
    # Rz(90)(x,y,z) = (-y, x, z): centre = (-0.19, 0.1, 0.3) + t; axis = Rz(0,-1,0) = (1,0,0)
    np.testing.assert_allclose(pose[:3], [-0.18, 0.12, 0.33], atol=1e-12)
    np.testing.assert_allclose(pose[3:], [1.0, 0.0, 0.0], atol=1e-12)
    # the same transform given as a matrix gives the same pose; to_dict round-trips
    reg2 = Registration.from_dict({
        "tracker_to_array": {"translation_m": [0.01, 0.02, 0.03],
                             "rotation_matrix": [[0, -1, 0], [1, 0, 0], [0, 0, 1]]},
        "body_to_magnet": {"offset_m": [0.0, 0.0, 0.01], "axis": [0, 0, 1]},
    })
    np.testing.assert_allclose(magnet_pose_array(reg2, s), pose, atol=1e-12)
    reg3 = Registration.from_dict(reg.to_dict())
    np.testing.assert_allclose(magnet_pose_array(reg3, s), pose, atol=1e-12)
    with pytest.raises(TrackerLost):
        magnet_pose_array(reg, sample([np.nan] * 4, p=[np.nan] * 3, valid=False))


def test_probe_point_uses_body_rotation():
    s = sample(quat_about([0, 0, 1], math.pi / 2), p=(1.0, 0.0, 0.0))
    np.testing.assert_allclose(s.point_tracker([0.1, 0, 0]), [1.0, 0.1, 0.0], atol=1e-12)


_GOOD = {"tracker_to_array": {"translation_m": [0, 0, 0], "quat_wxyz": [1, 0, 0, 0]},
         "body_to_magnet": {"offset_m": [0, 0, 0], "axis": [0, 0, 1]}}


@pytest.mark.parametrize("edit, key", [
    (lambda d: d.pop("tracker_to_array"), "tracker.tracker_to_array"),
    (lambda d: d["tracker_to_array"].update(quat_wxyz=[1, 0, 0]), "tracker.tracker_to_array.quat_wxyz"),
    (lambda d: d["tracker_to_array"].update(quat_wxyz=[2, 0, 0, 0]), "tracker.tracker_to_array.quat_wxyz"),
    (lambda d: d["tracker_to_array"].update(rotation_matrix=np.eye(3).tolist()), "tracker.tracker_to_array"),
    (lambda d: (d["tracker_to_array"].pop("quat_wxyz"),
                d["tracker_to_array"].update(rotation_matrix=[[1, 0, 0], [0, 1, 0], [0, 0, -1]])),
     "tracker.tracker_to_array.rotation_matrix"),
    (lambda d: (d["tracker_to_array"].pop("quat_wxyz"),
                d["tracker_to_array"].update(rotation_matrix=[[1, 0.1, 0], [0, 1, 0], [0, 0, 1]])),
     "tracker.tracker_to_array.rotation_matrix"),
    (lambda d: d["tracker_to_array"].update(quat_xyzw=[0, 0, 0, 1]), "tracker.tracker_to_array.quat_xyzw"),
    (lambda d: d["tracker_to_array"].pop("translation_m"), "tracker.tracker_to_array.translation_m"),
    (lambda d: d["body_to_magnet"].update(axis=[0, 0, 0]), "tracker.body_to_magnet.axis"),
    (lambda d: d["body_to_magnet"].update(offset_m=[0, "a", 0]), "tracker.body_to_magnet.offset_m"),
    (lambda d: d["body_to_magnet"].update(offset_m=[0, float("nan"), 0]), "tracker.body_to_magnet.offset_m"),
])
def test_registration_validation_names_the_key(edit, key):
    import copy

    d = copy.deepcopy(_GOOD)
    edit(d)
    with pytest.raises(ValueError) as e:
        Registration.from_dict(d)
    assert str(e.value).startswith(key + ":"), str(e.value)
    Registration.from_dict(copy.deepcopy(_GOOD))  # the unedited table is fine


# --------------------------------------------------------------------------------------
# NOKOV normalisation (no SDK needed)
# --------------------------------------------------------------------------------------


def _nokov_raw(x, y, z, q_xyzw, mean_error=0.12):
    qx, qy, qz, qw = q_xyzw
    return SimpleNamespace(ID=1, x=x, y=y, z=z, qx=qx, qy=qy, qz=qz, qw=qw, MeanError=mean_error)


def test_nokov_mm_to_m_and_scalar_last_to_first():
    rot = Rotation.from_rotvec(0.7 * np.array([1.0, 2.0, 3.0]) / math.sqrt(14))
    raw = _nokov_raw(100.0, -50.0, 250.0, rot.as_quat())  # scipy default: scalar last, like NOKOV
    s = _nokov_to_sample(raw, body_id="magnet", host_time=5.0, frame=17, timestamp=2_500_000)
    assert s.valid and s.body_id == "magnet" and s.frame == 17 and s.host_time == 5.0
    np.testing.assert_allclose(s.position_m, [0.1, -0.05, 0.25], atol=1e-12)
    np.testing.assert_allclose(s.quat_wxyz, rot.as_quat(scalar_first=True, canonical=True), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(s.quat_wxyz), rot.as_matrix(), atol=1e-12)
    assert s.system_time == pytest.approx(2.5)  # iTimeStamp, assumed microseconds
    assert s.residual_m == pytest.approx(0.12e-3)


@pytest.mark.parametrize("raw", [
    _nokov_raw(1e7, 0.0, 0.0, [0, 0, 0, 1]),  # lost-body sentinel coordinate
    _nokov_raw(float("nan"), 0.0, 0.0, [0, 0, 0, 1]),
    _nokov_raw(0.0, 0.0, 0.0, [0, 0, 0, 0]),  # degenerate quaternion
    _nokov_raw(0.0, 0.0, 0.0, [0, 0, float("inf"), 1]),
])
def test_nokov_occluded_is_invalid(raw):
    s = _nokov_to_sample(raw, body_id="magnet", host_time=0.0)
    assert not s.valid
    assert np.all(np.isnan(s.position_m)) and np.all(np.isnan(s.quat_wxyz))


class _FakeNokovSDK:
    """Just enough of nokov.nokovsdk's ctypes surface (as read in its source) for the adapter."""

    class DataDescriptors:
        Descriptor_RigidBody = SimpleNamespace(value=1)

    class DataDescriptions:
        pass

    class _Ptr:
        def __init__(self, contents=None):
            self.contents = contents

        def __bool__(self):
            return self.contents is not None

    @staticmethod
    def POINTER(_cls):
        return _FakeNokovSDK._Ptr

    def __init__(self, init_ret=0):
        sdk = self

        class PySDKClient:
            def PySetVerbosityLevel(self, level):
                pass

            def Initialize(self, addr):
                sdk.addr = addr
                return init_ret

            def PyGetDataDescriptions(self, pdds):
                rb = SimpleNamespace(szName=b"magnet", ID=7)
                dd = SimpleNamespace(type=1, Data=SimpleNamespace(RigidBodyDescription=SimpleNamespace(contents=rb)))
                other = SimpleNamespace(type=0, Data=None)
                pdds.contents = SimpleNamespace(nDataDescriptions=2, arrDataDescriptions=[other, dd])
                return 0

            def PySetDataCallback(self, func, user):
                sdk.callback = func

        self.PySDKClient = PySDKClient

    def emit(self, iframe, bodies, ts):
        frame = SimpleNamespace(iFrame=iframe, iTimeStamp=ts, nRigidBodies=len(bodies), RigidBodies=bodies)
        self.callback(self._Ptr(frame), None)


def test_nokov_adapter_with_fake_sdk():
    sdk = _FakeNokovSDK()
    trk = NokovTracker("10.1.1.198", sdk=sdk, lost_after_s=0.2)
    assert isinstance(trk, Tracker)
    with pytest.raises(TrackerError, match="not connected"):
        trk.latest("magnet")
    trk.connect()
    assert sdk.addr == b"10.1.1.198"
    with pytest.raises(TrackerError, match="not defined in XINGYING"):
        trk.latest("probe")
    q = Rotation.from_rotvec([0, 0, 0.3]).as_quat()  # xyzw
    raw = _nokov_raw(10.0, 20.0, 30.0, q)
    raw.ID = 7
    sdk.emit(1, [raw], 1000)
    sdk.emit(1, [raw], 1000)  # duplicate frame: ignored
    s = trk.latest("magnet")
    assert s.frame == 1 and s.valid
    np.testing.assert_allclose(s.position_m, [0.01, 0.02, 0.03])
    lost = _nokov_raw(1e7, 1e7, 1e7, [0, 0, 0, 0])
    lost.ID = 7
    sdk.emit(2, [lost], 2000)
    assert trk._buf["magnet"][-1][1].valid is False
    time.sleep(0.25)
    with pytest.raises(TrackerLost, match="not seen for"):
        trk.latest("magnet")
    trk.close()
    with pytest.raises(TrackerError, match="Initialize returned 3"):
        NokovTracker(sdk=_FakeNokovSDK(init_ret=3)).connect()


def test_nokov_missing_sdk_says_how_to_install(monkeypatch):
    monkeypatch.setattr(nokov, "NOKOV_SDK_MODULE", "nokov_sdk_that_does_not_exist.nokovsdk")
    with pytest.raises(TrackerError) as e:
        NokovTracker()
    msg = str(e.value)
    assert "\n" not in msg and "XINGYING" in msg and "pip install" in msg


# --------------------------------------------------------------------------------------
# Qualisys normalisation and a fake qtm_rt
# --------------------------------------------------------------------------------------


def test_qtm_mm_and_column_major_matrix():
    rot = Rotation.from_rotvec(0.9 * np.array([0.2, -0.5, 0.84]) / np.linalg.norm([0.2, -0.5, 0.84]))
    R = rot.as_matrix()
    m = R.flatten(order="F")  # column-major, as QTM streams it
    pos = (100.0, 200.0, -300.0)  # RT6DBodyPosition is a namedtuple (x, y, z)
    s = _qtm_to_sample(pos, SimpleNamespace(matrix=tuple(m)), SimpleNamespace(residual=0.5),
                       body_id="probe", host_time=1.0, frame=42, timestamp=3_000_000)
    assert s.valid and s.frame == 42
    np.testing.assert_allclose(s.position_m, [0.1, 0.2, -0.3], atol=1e-12)
    np.testing.assert_allclose(s.quat_wxyz, rot.as_quat(scalar_first=True, canonical=True), atol=1e-9)
    assert s.residual_m == pytest.approx(0.5e-3)
    assert s.system_time == pytest.approx(3.0)
    # the row-major reading would be the inverse rotation: make sure we did not do that
    assert angle_between_quats(s.quat_wxyz, rot.inv().as_quat(scalar_first=True)) > 0.5


@pytest.mark.parametrize("pos, m", [
    ((float("nan"),) * 3, tuple(np.eye(3).flatten())),  # QTM: NaN for an untracked body
    ((0.0, 0.0, 0.0), (float("nan"),) * 9),
    ((0.0, 0.0, 0.0), tuple((2 * np.eye(3)).flatten())),  # not a rotation
])
def test_qtm_untracked_is_invalid(pos, m):
    s = _qtm_to_sample(pos, m, None, body_id="b", host_time=0.0)
    assert not s.valid and np.all(np.isnan(s.position_m)) and s.residual_m is None


_QTM_XML = (b"<QTM_Parameters_Ver_1.25><The_6D><Bodies>2</Bodies>"
            b"<Body><Name>probe</Name><Enabled>true</Enabled></Body>"
            b"<Body><Name> magnet </Name><Enabled>true</Enabled></Body></The_6D></QTM_Parameters_Ver_1.25>")


class _FakePacket:
    def __init__(self, n, bodies):
        self.framenumber, self.timestamp, self._bodies = n, n * 10_000, bodies

    def get_6d_residual(self):
        return SimpleNamespace(body_count=len(self._bodies)), self._bodies

    def get_6d(self):
        return SimpleNamespace(body_count=len(self._bodies)), [b[:2] for b in self._bodies]


class _FakeQtmRt:
    """The qtm_rt surface the adapter uses (connect / get_parameters / stream_frames / stop)."""

    def __init__(self, n_packets=30, fail_connect=False, lose_magnet_after=None):
        self.n_packets, self.fail_connect, self.lose_after = n_packets, fail_connect, lose_magnet_after
        self.stopped = self.disconnected = False

    async def connect(self, host, port=22223, version="1.25", on_event=None, on_disconnect=None,
                      timeout=5, loop=None):
        if self.fail_connect:
            return None
        fake = self

        class Conn:
            async def get_parameters(self, parameters=None):
                assert parameters == ["6d"]
                return _QTM_XML

            async def stream_frames(self, frames="allframes", components=None, on_packet=None):
                assert components == ["6dres"]
                fake.task = asyncio.get_running_loop().create_task(fake._produce(on_packet))
                return b"Ok"

            async def stream_frames_stop(self):
                fake.stopped = True
                fake.task.cancel()

            def disconnect(self):
                fake.disconnected = True

        return Conn()

    async def _produce(self, on_packet):
        eye = tuple(np.eye(3).flatten())
        for k in range(self.n_packets):
            lost = self.lose_after is not None and k >= self.lose_after
            magnet = ((float("nan"),) * 3, (float("nan"),) * 9, float("nan")) if lost else \
                ((1.0 * k, 2.0, 3.0), eye, 0.2)
            on_packet(_FakePacket(k, [((0.0, 0.0, 0.0), eye, 0.1), magnet]))
            await asyncio.sleep(0.002)
        await asyncio.sleep(3600)


def test_qualisys_adapter_with_fake_client():
    fake = _FakeQtmRt(n_packets=40)
    with QualisysTracker("qtm.local", qtm_rt_module=fake, lost_after_s=0.3) as trk:
        with pytest.raises(TrackerError, match="not defined in QTM"):
            trk.latest("nope")
        win = trk.read_window("magnet", n=5)
        assert len(win) == 5 and all(s.valid and s.body_id == "magnet" for s in win)
        frames = [s.frame for s in win]
        assert frames == list(range(frames[0], frames[0] + 5))
        np.testing.assert_allclose(win[0].position_m, [frames[0] * 1e-3, 2e-3, 3e-3])
        np.testing.assert_allclose(win[0].quat_wxyz, [1, 0, 0, 0])
        assert trk.latest("probe").residual_m == pytest.approx(1e-4)
        dur = trk.read_window("probe", duration_s=0.02)
        assert len(dur) >= 1
    assert fake.stopped and fake.disconnected


def test_qualisys_loss_and_failed_connect():
    fake = _FakeQtmRt(n_packets=200, lose_magnet_after=5)
    trk = QualisysTracker(qtm_rt_module=fake, lost_after_s=0.1)
    trk.connect()
    try:
        time.sleep(0.25)
        with pytest.raises(TrackerLost, match="'magnet' not seen"):
            trk.latest("magnet")
        assert trk.latest("probe").valid
    finally:
        trk.close()
    with pytest.raises(TrackerError, match="cannot connect to QTM"):
        QualisysTracker(qtm_rt_module=_FakeQtmRt(fail_connect=True)).connect()


# --------------------------------------------------------------------------------------
# SimTracker
# --------------------------------------------------------------------------------------


class _Plant:
    def __init__(self):
        self.time_s = 12.0
        self.p = np.array([0.01, -0.02, 0.5])
        self.q = quat_about([0.3, 1.0, -0.2], 1.1)

    def body_pose_tracker(self):
        return self.p, self.q


def test_sim_tracker_noise_statistics():
    plant = _Plant()
    sig_p, sig_r = 1e-4, 2e-3
    with SimTracker(plant, noise_pos_m=sig_p, noise_rot_rad=sig_r, seed=4) as trk:
        win = trk.read_window("magnet", n=4000)
    assert all(s.valid for s in win)
    P = np.stack([s.position_m for s in win])
    np.testing.assert_allclose(P.std(axis=0), sig_p, rtol=0.06)
    np.testing.assert_allclose(P.mean(axis=0), plant.p, atol=4 * sig_p / math.sqrt(4000) * 1.5)
    Q = np.stack([s.quat_wxyz for s in win])
    rel = quat_mul(quat_conj(plant.q), Q)  # body-frame error rotation
    rv = Rotation.from_quat(rel, scalar_first=True).as_rotvec()
    np.testing.assert_allclose(rv.std(axis=0), sig_r, rtol=0.06)
    np.testing.assert_allclose(rv.mean(axis=0), 0, atol=4 * sig_r / math.sqrt(4000) * 1.5)
    assert win[1].system_time - win[0].system_time == pytest.approx(1 / 380)
    avg = average_pose(win)
    assert avg.angle_std_rad == pytest.approx(sig_r * math.sqrt(3), rel=0.06)


def test_sim_tracker_loss_injection_and_dropout():
    trk = SimTracker(_Plant(), lose_after_samples=10, lost_after_s=0.05)
    trk.connect()
    first = trk.read_window("magnet", n=12)
    assert [s.valid for s in first] == [True] * 10 + [False] * 2
    assert np.all(np.isnan(first[-1].position_m))
    with pytest.raises(TrackerLost, match="'magnet' not seen for"):
        trk.latest("magnet")
    with pytest.raises(TrackerError, match="not defined"):
        trk.latest("other")
    drop = SimTracker(_Plant(), dropout_prob=0.3, seed=1)
    drop.connect()
    win = drop.read_window("magnet", duration_s=4000 / 380)
    assert len(win) == 4000
    assert np.mean([not s.valid for s in win]) == pytest.approx(0.3, abs=0.03)
    assert drop.latest("magnet").valid  # isolated dropouts are not a loss


def test_sim_tracker_with_registration_gives_magnet_pose():
    reg = Registration(Transform.identity(), [0, 0, 0.02], [0, 0, 1])
    plant = _Plant()
    trk = SimTracker(plant, reg, noise_pos_m=0, noise_rot_rad=0)
    trk.connect()
    pose, std = average_magnet_pose(trk.registration, trk.read_window("magnet", n=5))
    R = Rotation.from_quat(plant.q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(pose[:3], plant.p + R @ [0, 0, 0.02], atol=1e-12)
    np.testing.assert_allclose(pose[3:], R[:, 2], atol=1e-12)
    np.testing.assert_allclose(std, 0, atol=1e-12)


# --------------------------------------------------------------------------------------
# record / replay
# --------------------------------------------------------------------------------------


def _stream():
    rng = np.random.default_rng(7)
    out = []
    for k in range(20):
        for body in ("magnet", "probe"):
            valid = not (body == "magnet" and k in (5, 6))
            q = Rotation.from_rotvec(rng.normal(size=3)).as_quat(scalar_first=True)
            p = rng.normal(size=3) / 3
            if valid:
                out.append(RigidBodySample(100.0 + k / 380, k * 1e-3 if body == "magnet" else None,
                                           k if k % 3 else None, body, p, q, True, 1e-4 * k))
            else:
                out.append(invalid_sample(body, 100.0 + k / 380, k * 1e-3, k))
    return out


def test_replay_round_trip_through_csv(tmp_path):
    recs = _stream()
    path = tmp_path / "stream.csv"
    record_csv(recs, path)
    header = path.read_text().splitlines()[0]
    assert header == ",".join(CSV_COLUMNS)
    back = read_csv(path)
    assert len(back) == len(recs)
    for a, b in zip(recs, back):
        assert (a.host_time, a.system_time, a.frame, a.body_id, a.valid) == \
               (b.host_time, b.system_time, b.frame, b.body_id, b.valid)
        np.testing.assert_array_equal(a.position_m, b.position_m)  # exact, NaN included
        np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
        assert b.residual_m is None  # not in the default format
    record_csv(recs, path, include_residual=True)
    assert [b.residual_m for b in read_csv(path)] == [a.residual_m for a in recs]

    rp = ReplayTracker(path)
    rp.connect()
    w = rp.read_window("magnet", n=8)
    assert [s.frame for s in w] == [a.frame for a in recs if a.body_id == "magnet"][:8]
    assert [s.valid for s in w] == [True] * 5 + [False, False, True]
    assert rp.latest("magnet").host_time == w[-1].host_time
    d = rp.read_window("probe", duration_s=3.5 / 380)
    assert len(d) == 4  # records at 0, 1/380, 2/380, 3/380 after the first one left
    with pytest.raises(TrackerError, match="ended"):
        rp.read_window("magnet", n=100)


def test_replay_from_records_and_loss():
    recs = [sample([1, 0, 0, 0], t=0.0)] + \
           [invalid_sample("magnet", 0.1 * k, None, k) for k in range(1, 11)]
    rp = ReplayTracker(recs, lost_after_s=0.5)
    rp.connect()
    assert rp.latest("magnet").valid
    rp.read_window("magnet", n=3)  # cursor at t = 0.3: still within 0.5 s
    assert rp.latest("magnet").host_time == 0.0
    rp.read_window("magnet", n=4)  # t = 0.7
    with pytest.raises(TrackerLost, match="not seen for 0.70 s"):
        rp.latest("magnet")


def test_csv_errors_and_atomic_write(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text(",".join(CSV_COLUMNS) + "\n1.0,,,magnet,0,0,0,2,0,0,0,1\n")
    with pytest.raises(ValueError, match="line 2: valid row with quaternion norm"):
        read_csv(bad)
    bad.write_text("host_time,body\n")
    with pytest.raises(ValueError, match="line 1: header"):
        read_csv(bad)
    bad.write_text(",".join(CSV_COLUMNS) + "\n1.0,,x,magnet,0,0,0,1,0,0,0,1\n")
    with pytest.raises(ValueError, match="column 'frame'"):
        read_csv(bad)
    out = tmp_path / "out.csv"
    with pytest.raises(TypeError):
        record_csv([sample([1, 0, 0, 0]), "not a sample"], out)
    assert os.listdir(tmp_path) == ["bad.csv"]  # no partial file, no temp file left


# --------------------------------------------------------------------------------------
# average_pose
# --------------------------------------------------------------------------------------


def test_average_pose_one_axis_closed_form():
    # quaternions about one axis average to the angle atan2(sum sin, sum cos); two to the middle
    axis = np.array([0.2, -0.4, 0.9])
    angles = np.array([0.31, 0.35, 0.29, 0.40, 0.33, 0.37, 0.30])
    samples = [sample(quat_about(axis, a), p=(a, 2 * a, 0.0)) for a in angles]
    avg = average_pose(samples)
    expected = math.atan2(np.sin(angles).sum(), np.cos(angles).sum())
    np.testing.assert_allclose(avg.quat_wxyz, quat_about(axis, expected), atol=1e-12)
    np.testing.assert_allclose(avg.position_m, [angles.mean(), 2 * angles.mean(), 0.0], atol=1e-15)
    np.testing.assert_allclose(avg.position_std_m, [angles.std(ddof=1), 2 * angles.std(ddof=1), 0.0])
    dev = angles - expected
    assert avg.angle_std_rad == pytest.approx(math.sqrt(np.sum(dev**2) / (len(angles) - 1)), rel=1e-9)
    mid = average_pose([sample(quat_about(axis, 0.1)), sample(quat_about(axis, 0.5))])
    np.testing.assert_allclose(mid.quat_wxyz, quat_about(axis, 0.3), atol=1e-12)


def test_average_pose_sign_flips_and_invalid_samples():
    axis = [1.0, 1.0, 0.0]
    angles = [2.9, 3.0, 3.1, 3.2, 3.3]  # around pi: the naive component mean is badly wrong
    qs = [quat_about(axis, a) for a in angles]
    flipped = [-q if k < 2 else q for k, q in enumerate(qs)]
    avg = average_pose([sample(q) for q in flipped] + [sample([np.nan] * 4, valid=False)])
    assert angle_between_quats(avg.quat_wxyz, quat_about(axis, 3.1)) < 1e-9
    assert avg.quat_wxyz[0] >= 0
    naive = np.mean(flipped, axis=0)
    assert angle_between_quats(naive / np.linalg.norm(naive), quat_about(axis, 3.1)) > 0.3
    unflipped = average_pose([sample(q) for q in qs])
    np.testing.assert_allclose(avg.quat_wxyz, unflipped.quat_wxyz, atol=1e-12)
    assert avg.angle_std_rad == pytest.approx(unflipped.angle_std_rad, rel=1e-9)
    with pytest.raises(TrackerLost):
        average_pose([sample([np.nan] * 4, valid=False)])
    with pytest.raises(ValueError):
        average_pose([])
    one = average_pose([sample(qs[0], p=(1, 2, 3))])
    assert one.angle_std_rad == 0.0 and np.all(one.position_std_m == 0)


def test_read_window_argument_checks():
    trk = SimTracker(_Plant())
    trk.connect()
    for kw in ({}, {"n": 3, "duration_s": 1.0}, {"n": 0}, {"duration_s": -1.0}):
        with pytest.raises(ValueError):
            trk.read_window("magnet", **kw)


@pytest.mark.parametrize("kw, name", [
    ({"rate_hz": 0.0}, "rate_hz"), ({"dropout_prob": 1.5}, "dropout_prob"),
    ({"noise_pos_m": -1e-4}, "noise_pos_m"), ({"noise_rot_rad": float("nan")}, "noise_rot_rad"),
    ({"lose_after_samples": -1}, "lose_after_samples"), ({"lost_after_s": 0.0}, "lost_after_s"),
])
def test_sim_tracker_refuses_bad_settings_naming_them(kw, name):
    with pytest.raises(ValueError, match=f"^SimTracker: {name}: "):
        SimTracker(_Plant(), **kw)
