"""calib view: the messages (the field's arrows, the sensors' states, the error in mm, the
collection's time left), the broadcaster (a page that never reads never slows or stops the
loop), the server (read only, the bind rule, the token, the Host and Origin checks) and the
commands (calib view --replay, calib track --view, calib collect --view with Ctrl-C)."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from helpers import line_trajectory, stop_collect_at
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import DEFAULT_BENCH
from calib.errors import UserError
from calib.view.broadcast import Broadcaster
from calib.view.feeds import CollectFeed, Pacer, TrackFeed
from calib.view.messages import (
    array_plane,
    field_level,
    frame_message,
    progress_message,
    setup_message,
)
from calib.view.server import Bind, ViewServer, bind_rule
from pirnet.dipole import dipole_field
from pirnet.geometry import SensorArray

runner = CliRunner()

LINE = line_trajectory("view-line")


@pytest.fixture(scope="module")
def grid():
    return SensorArray.grid(5, 5, 0.04, full_scale_T=8e-4)


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    """A 2 s stream of a line at 100 Hz on the default simulated bench (200 frames)."""
    from calib.config.bench import load_bench
    from calib.config.trajectory import load_trajectory
    from calib.sim.stream import simulate_stream

    d = tmp_path_factory.mktemp("view")
    (d / "line.toml").write_text(LINE)
    return simulate_stream(d / "s.h5", load_bench(), load_trajectory(d / "line.toml"))


# ------------------------------------------------------------------------------ 1. messages


def test_a_known_field_gives_its_arrow_its_normal_part_and_its_magnitude(grid):
    plane = array_plane(grid.positions)
    assert np.allclose(plane["normal"], [0, 0, 1]) and np.allclose(plane["e1"], [1, 0, 0])
    B = np.zeros((25, 3))
    B[7] = [3e-5, 4e-5, -2e-5]
    m = frame_message(grid, plane, B, k=0, t_s=0.0)
    s = m["sensors"][7]
    assert np.allclose(s["inplane_T"], [3e-5, 4e-5]) and s["normal_T"] == pytest.approx(-2e-5)
    assert s["magnitude_T"] == pytest.approx(np.sqrt(29) * 1e-5) and s["state"] == "ok"
    # a sensor turned 90° about z reads its x along the array's y: the arrow is drawn in the array frame
    R = np.repeat(np.eye(3)[None], 25, axis=0)
    R[7] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    turned = SensorArray(grid.positions, rotations=R, grid_shape=(5, 5), full_scale_T=8e-4)
    B2 = np.zeros((25, 3))
    B2[7] = [1e-5, 0, 0]
    s2 = frame_message(turned, plane, B2, k=0, t_s=0.0)["sensors"][7]
    assert np.allclose(s2["inplane_T"], [0, 1e-5], atol=1e-18)


def test_a_magnet_above_the_array_makes_the_arrows_point_under_it_and_colours_rise_with_the_field(grid):
    """A dipole pointing up (+z) 60 mm over the centre: its field closes back along the plane
    towards the point under it, points up there, and is strongest at the centre."""
    pose = np.array([0.0, 0.0, 0.06, 0.0, 0.0, 1.0])
    B = dipole_field(pose[None], grid.positions, moment=1.0)[0]
    m = frame_message(grid, array_plane(grid.positions), B, k=3, t_s=0.1, pose=pose)
    centre = m["sensors"][12]
    assert centre["normal_T"] > 0 and np.hypot(*centre["inplane_T"]) < 1e-3 * centre["magnitude_T"]
    for i, s in enumerate(m["sensors"]):
        if i != 12:
            towards = -grid.positions[i, :2] / np.linalg.norm(grid.positions[i, :2])
            assert np.dot(s["inplane_T"], towards) > 0.99 * np.hypot(*s["inplane_T"]), i
    levels = [s["level"] for s in m["sensors"]]
    assert levels[12] == max(levels) and min(levels) < levels[12]
    assert m["sensors"][12]["color"] != m["sensors"][0]["color"]
    assert m["magnet"]["position_m"] == pytest.approx([0, 0, 0.06]) and m["tracker"] is None and m["error"] is None
    assert list(field_level([1e-7, 1e-6, 8e-4, 1.0], 1e-6, 8e-4)) == [0.0, 0.0, 1.0, 1.0]


def test_saturated_and_invalid_sensors_are_marked(grid):
    B = np.full((25, 3), 2e-5)
    valid = np.ones((25, 3), dtype=bool)
    valid[3, 2] = False  # one axis at full scale: left out by the validity rule
    B[5, 1] = np.nan  # nothing read
    m = frame_message(grid, array_plane(grid.positions), B, k=0, t_s=0.0, valid=valid)
    states = [s["state"] for s in m["sensors"]]
    assert states[3] == "saturated" and states[5] == "invalid" and states.count("ok") == 23
    assert m["sensors"][5]["B_T"] is None and m["sensors"][3]["B_T"] is not None
    sat = np.zeros(25, dtype=bool)
    sat[9] = True  # a burst's overflow flag
    assert frame_message(grid, array_plane(grid.positions), np.full((25, 3), 2e-5), k=0, t_s=0,
                         saturated=sat)["sensors"][9]["state"] == "saturated"
    json.dumps(m, allow_nan=False)  # no NaN on the wire


def test_the_error_between_estimate_and_tracker_is_their_distance_and_angle(grid):
    a = np.radians(10.0)
    est = np.array([0.010, 0.000, 0.100, 0.0, 0.0, 1.0])
    trk = np.array([0.013, 0.004, 0.100, np.sin(a), 0.0, np.cos(a)])
    m = frame_message(grid, array_plane(grid.positions), np.zeros((25, 3)), k=0, t_s=0.0, pose=est, tracker=trk,
                      reasons=["poor_fit"], latency_s=4e-4)
    assert m["error"]["position_m"] * 1e3 == pytest.approx(5.0)  # a 3-4-5 triangle, in mm
    assert m["error"]["axis_deg"] == pytest.approx(10.0)
    assert m["quality"] == {"ok": False, "reasons": ["poor_fit"]} and m["latency_s"] == 4e-4
    lost = frame_message(grid, array_plane(grid.positions), np.zeros((25, 3)), k=0, t_s=0.0, pose=np.full(6, np.nan),
                         tracker=trk)
    assert lost["magnet"] is None and lost["error"] is None


def test_progress_says_the_time_left_at_this_sessions_pace():
    p = progress_message(4, 10, elapsed_s=20.0, retakes=1)
    assert p["config"] == 5 and p["time_left_s"] == pytest.approx(30.0) and p["retakes"] == 1
    resumed = progress_message(4, 10, elapsed_s=20.0, done_at_start=2)  # 2 done in 20 s, 6 to go
    assert resumed["time_left_s"] == pytest.approx(60.0)
    assert progress_message(0, 10, elapsed_s=3.0)["time_left_s"] is None


def test_setup_lists_every_sensor_with_its_label_and_place(grid):
    s = setup_message(grid, source="x", kind="stream", n_frames=7)
    assert len(s["sensors"]) == 25 and s["sensors"][24]["label"] == "24"
    assert s["sensors"][0]["position_m"] == pytest.approx(list(grid.positions[0]))
    assert s["field_range_T"] == [1e-6, 8e-4]


# ------------------------------------------------------------------------------ 2. the broadcaster


def test_a_page_that_never_reads_neither_blocks_nor_breaks_publish(grid):
    import asyncio

    b = Broadcaster(queue_size=2)
    loop = asyncio.new_event_loop()  # never run: this page never takes anything
    try:
        slow = b.connect(loop)
        msg = frame_message(grid, array_plane(grid.positions), np.full((25, 3), 1e-5), k=0, t_s=0.0)
        t0 = time.perf_counter()
        for k in range(2000):
            msg["k"] = k
            b.publish(msg)
        took = time.perf_counter() - t0
        assert took < 5.0  # generous: ~50 µs each; a blocking publish would never return
        assert len(slow.frames) == 2 and slow.dropped == 1998
        assert [json.loads(t)["k"] for t in slow.frames] == [1998, 1999]  # the newest kept
        b.publish({"type": "frame", "bad": float("nan")})  # cannot be JSON: counted, not raised
        assert b.errors == 1
        late = b.connect(loop)  # a page that connects later gets the latest state at once
        assert json.loads(late.frames[-1])["k"] == 1999
        st = b.stats()
        assert st["published"] == 2000 and st["clients"] == 2 and st["dropped"] == 1998
    finally:
        loop.close()
    b.publish(msg)  # their loop is closed: still no exception
    b.disconnect(slow)
    assert b.stats()["max_dropped"] >= 1998


def test_a_real_page_that_stops_reading_loses_frames_not_the_loop(grid):
    """A websocket client that reads the setup and then nothing (it never acknowledges a frame):
    the loop publishes 3000 frames without waiting; that page's frames are dropped and counted;
    another page gets the newest."""
    from websockets.sync.client import connect

    b = Broadcaster(queue_size=2)
    b.publish(setup_message(grid, source="t", kind="stream"))
    with ViewServer(b, Bind("127.0.0.1", 0, None)) as srv, \
            connect(f"ws://127.0.0.1:{srv.port}/ws", max_size=None, close_timeout=0.5) as stalled:
        assert json.loads(stalled.recv(timeout=5))["type"] == "setup"
        B = np.random.default_rng(0).normal(0, 1e-4, (25, 3))
        msg = frame_message(grid, array_plane(grid.positions), B, k=0, t_s=0.0)
        worst = 0.0
        for k in range(3000):
            msg["k"] = k
            t0 = time.perf_counter()
            b.publish(msg)
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 1.0  # never waits for the page
        deadline = time.monotonic() + 10
        while b.stats()["dropped"] < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert b.stats()["dropped"] >= 100
        with connect(f"ws://127.0.0.1:{srv.port}/ws", max_size=None) as fresh:
            got = [json.loads(fresh.recv(timeout=5)) for _ in range(3)]
        assert [m["type"] for m in got] == ["setup", "frame", "stats"] and got[1]["k"] == 2999
        assert got[2]["dropped"] == 0  # the fresh page lost nothing


# ------------------------------------------------------------------------------ 3. the server's rules


def _get(url, **headers):
    req = urllib.request.Request(url, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def test_the_bind_rule_loopback_by_default_a_token_for_any_other_address():
    assert bind_rule(None, 0) == Bind("127.0.0.1", 0, None)
    assert bind_rule("::1", 0).token is None and bind_rule("localhost", 0).token is None
    a, b = bind_rule("0.0.0.0", 0), bind_rule("0.0.0.0", 0)
    assert a.token and len(a.token) >= 20 and a.token != b.token and a.url().endswith(f"?token={a.token}")
    with pytest.raises(UserError, match="--view-host 'example.org'"):
        bind_rule("example.org", 0, host_option="--view-host")
    with pytest.raises(UserError, match="needs a token"):  # the server itself refuses a bare non-local bind
        ViewServer(Broadcaster(), Bind("0.0.0.0", 0, None)).start()


def test_with_a_token_every_request_needs_it_and_the_page_only_reads(grid):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    b = Broadcaster()
    b.publish(setup_message(grid, source="t", kind="stream"))
    with ViewServer(b, Bind("127.0.0.1", 0, "s3cret-token")) as srv:
        base = f"http://127.0.0.1:{srv.port}"
        assert _get(base + "/")[0] == 403 and _get(base + "/?token=wrong")[0] == 403
        assert _get(base + "/static/view.js")[0] == 403
        status, page = _get(base + "/?token=s3cret-token")
        assert status == 200 and 'src="static/view.js?token=s3cret-token"' in page
        assert _get(base + "/static/view.js?token=s3cret-token")[0] == 200
        with pytest.raises(InvalidStatus) as e:
            connect(f"ws://127.0.0.1:{srv.port}/ws")
        assert e.value.response.status_code == 403
        with connect(f"ws://127.0.0.1:{srv.port}/ws?token=s3cret-token") as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "setup"
        # nothing to command: no other route, no other method
        req = urllib.request.Request(base + "/?token=s3cret-token", data=b"x", method="POST")
        with pytest.raises(urllib.error.HTTPError) as post:
            urllib.request.urlopen(req, timeout=5)
        assert post.value.code == 405
        assert _get(base + "/static/..%2Fserver.py?token=s3cret-token")[0] == 404
        assert _get(base + "/move?token=s3cret-token")[0] == 404


def test_on_loopback_a_rebound_name_and_another_origin_are_refused(grid):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    b = Broadcaster()
    with ViewServer(b, Bind("127.0.0.1", 0, None)) as srv:
        base = f"http://127.0.0.1:{srv.port}"
        status, page = _get(base + "/")
        assert status == 200 and "calib view" in page and "__TOKEN_QUERY__" not in page
        assert _get(base + "/", Host=f"evil.example:{srv.port}")[0] == 403
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{srv.port}/ws", origin="http://evil.example")
        with connect(f"ws://127.0.0.1:{srv.port}/ws", origin=f"http://127.0.0.1:{srv.port}"):
            pass


def test_a_port_in_use_is_one_line_naming_the_option():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(UserError, match=f"--view-port {port}: cannot listen"):
            ViewServer(Broadcaster(), Bind("127.0.0.1", port, None), port_option="--view-port").start()


@pytest.mark.parametrize("args, words", [
    (["view", "--replay", "S", "--host", "example.org"], ["--host", "IP address"]),
    (["view"], ["--replay"]),
    (["track", "--replay", "S", "--json", "-", "--view-host", "0.0.0.0"], ["--view-host", "add --view"]),
    (["track", "--replay", "S", "--json", "-", "--keep-open"], ["--keep-open", "add --view"]),
    (["collect", "--out", "X", "--view-port", "9000"], ["--view-port", "add --view"]),
    (["view", "--replay", "S", "--speed", "0"], ["--speed"]),
])
def test_the_commands_refuse_in_one_line_naming_the_option(args, words, stream, tmp_path):
    args = [str(stream) if a == "S" else str(tmp_path / "x.h5") if a == "X" else a for a in args]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    for w in words:
        assert w in r.output, (w, r.output)
    if "--speed" not in args:  # (an out-of-range value is typer's own usage error, a box)
        assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1, r.output


# ------------------------------------------------------------------------------ 4. feeds and commands


def test_the_track_feed_shows_at_the_display_rate_and_always_the_last_frame(grid):
    b = Broadcaster()
    clock = iter(np.arange(0, 10, 0.001))  # 1 ms a frame: 1000 frames/s
    feed = TrackFeed(b, grid, {"poor_fit": 2}, rate_hz=25.0, clock=lambda: next(clock))
    st = {"t_s": 0.0, "pose": np.array([0, 0, 0.1, 0, 0, 1.0]), "pose_filtered": None, "latency_s": 1e-3,
          "reasons": 2, "processed": 1, "dropped": 0, "rate_hz": 1000.0, "B": np.full((25, 3), 1e-5), "valid": None}
    for k in range(1000):
        feed(k, 1000, st)
    assert feed.frames == 1000 and 24 <= feed.shown <= 27 and feed.shown + feed.skipped == 1000
    last = json.loads(b._latest["frame"])
    assert last["k"] == 999 and last["quality"]["reasons"] == ["poor_fit"]
    feed(0, 1, {"t_s": 0.0})  # a state without B: counted, never raised
    assert feed.errors == 1


def test_the_pacer_holds_the_recorded_pace():
    now = [0.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    p = Pacer(np.array([0.0, 0.5, 1.0]), 2.0, clock=lambda: now[0], sleep=sleep)
    p(0, 3)
    assert now[0] == pytest.approx(0.25)  # frame 1 is due 0.5 s / 2 later
    p(1, 3)
    assert now[0] == pytest.approx(0.5)
    p(2, 3)
    assert now[0] == pytest.approx(0.5)


def test_view_replay_runs_to_the_end_and_says_what_the_pages_got(stream):
    r = runner.invoke(app, ["view", "--replay", str(stream), "--port", "0", "--speed", "1000"])
    assert r.exit_code == 0, r.output
    assert "view: http://127.0.0.1:" in r.output and "this machine only" in r.output
    assert "replayed 200 frames" in r.output and "dropped for slow pages" in r.output


def test_track_view_tracks_as_without_it(stream, tmp_path, monkeypatch):
    sessions = _spy_sessions(monkeypatch)
    plain, viewed = tmp_path / "a.json", tmp_path / "b.json"
    assert runner.invoke(app, ["track", "--replay", str(stream), "--json", str(plain)]).exit_code == 0
    r = runner.invoke(app, ["track", "--replay", str(stream), "--json", str(viewed), "--view", "--view-port", "0"])
    assert r.exit_code == 0, r.output
    assert "view: http://127.0.0.1:" in r.output
    a, b = json.loads(plain.read_text()), json.loads(viewed.read_text())
    assert a["processed"] == b["processed"] == 200 and a["pos_err_mm"] == b["pos_err_mm"]
    (s,) = sessions
    frames = s.received("frame")
    assert len(frames) >= 2 and frames[-1]["k"] == 199  # the last frame is always shown
    beside = [f for f in frames if f["tracker"] is not None]  # (none past the tracker's last sample)
    assert len(beside) >= len(frames) - 1 and all(f["error"]["position_m"] < 0.005 for f in beside)
    assert s.received("end")[-1]["state"] == "done"


class _Watcher:
    """A page stand-in: a websocket client that records every message a session sends."""

    def __init__(self, session):
        from websockets.sync.client import connect

        self.session = session
        self.messages: list[dict] = []
        self.ws = connect(f"ws://127.0.0.1:{session.server.port}/ws", max_size=None).__enter__()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        from websockets.exceptions import ConnectionClosed

        try:
            for text in self.ws:
                m = json.loads(text)
                self.messages.append(m)
                if m["type"] == "frame":
                    with contextlib.suppress(ConnectionClosed):  # (the server may be closing: read on)
                        self.ws.send("ack")  # as the page does once it has drawn a frame
        except ConnectionClosed:
            pass

    def received(self, kind):
        self.thread.join(timeout=5)  # the server closes the connection when the command ends
        return [m for m in self.messages if m["type"] == kind]


def _spy_sessions(monkeypatch):
    """Every view a command starts, each with a page connected from its start."""
    import calib.view.session as view_session

    seen = []
    real = view_session.start_view

    def spy(*a, **kw):
        s = real(*a, **kw)
        seen.append(_Watcher(s))
        deadline = time.monotonic() + 5
        while s.broadcaster.stats()["clients"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        return s

    monkeypatch.setattr(view_session, "start_view", spy)  # every command's view is started there
    return seen


PLAN = """[plan]
name = "view-tiny"
samples_per_config = 5
settle_s = 0.1
background = ["before"]
background_samples = 5

[plan.grid]
x_m = [-0.04, 0.04, 2]
y_m = [-0.04, 0.04, 2]
z_m = [0.08, 0.1, 2]
axes_per_position = 1
axis_polar_deg = [30.0, 150.0]
seed = 1
"""


def test_collect_view_shows_the_whole_run_then_ctrl_c_stops_it_as_without_the_view(tmp_path, monkeypatch):
    from calib.data.dataset import read_dataset

    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    sessions = _spy_sessions(monkeypatch)
    out = tmp_path / "run.h5"
    r = runner.invoke(app, ["collect", "--bench", str(DEFAULT_BENCH), "--plan", str(plan), "--out", str(out),
                            "--view", "--view-port", "0"])
    assert r.exit_code == 0, r.output
    progress = sessions[0].received("progress")
    dones = [p["done"] for p in progress]
    assert dones == sorted(dones) and set(dones) == set(range(9)) and progress[-1]["state"] == "done"
    bursts = sessions[0].received("frame")
    assert [f["config"] for f in bursts] == list(range(1, 9))
    assert all(f["tracker"] is not None and f["background_subtracted"] for f in bursts)
    assert sessions[0].received("end")[-1]["state"] == "done"

    stop_collect_at(monkeypatch, 3)
    out2 = tmp_path / "run2.h5"
    r = runner.invoke(app, ["collect", "--bench", str(DEFAULT_BENCH), "--plan", str(plan), "--out", str(out2),
                            "--view", "--view-port", "0"])
    assert r.exit_code == 130, r.output
    assert "--resume" in r.output and read_dataset(str(out2)).n_configs == 3
    end = sessions[1].received("end")[-1]
    assert end["state"] == "stopped" and "Ctrl-C" in end["reason"]
    last = sessions[1].received("progress")[-1]
    assert last["state"] == "stopped" and last["done"] == 3


def test_the_collect_feed_never_raises_into_the_collection(grid):
    feed = CollectFeed(Broadcaster(), grid)
    feed(1, 8, {"retakes": 0, "burst_T": "not an array"})
    assert feed.errors == 1


def test_view_replay_of_a_collected_run_shows_every_configuration_with_its_recorded_pose(tmp_path, monkeypatch):
    from calib.data.dataset import read_dataset

    plan, run = tmp_path / "plan.toml", tmp_path / "run.h5"
    plan.write_text(PLAN)
    assert runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(run)]).exit_code == 0
    sessions = _spy_sessions(monkeypatch)
    r = runner.invoke(app, ["view", "--replay", str(run), "--port", "0", "--speed", "1000"])
    assert r.exit_code == 0, r.output
    assert "replayed 8 configurations" in r.output
    frames = sessions[0].received("frame")
    assert [f["k"] for f in frames] == list(range(8))  # every one, in order, however fast
    recorded = read_dataset(str(run)).pose
    for f in frames:
        assert f["tracker"]["position_m"] == pytest.approx(list(recorded[f["k"], :3]))
        assert f["error"]["position_m"] < 0.005 and f["quality"]["ok"]
    assert sessions[0].received("end")[-1]["state"] == "done"
