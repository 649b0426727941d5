"""calib view in a real browser (headless Chromium over the DevTools Protocol, tests/cdp.py):
the page loads with no console error and asks for nothing but its own server; within 2 s of a
replay's start it shows one arrow per sensor and a magnet that moves; a closed tab and a new
one get frames again; the end of the replay is shown."""

from __future__ import annotations

import json
import threading
import time

import pytest
from helpers import line_trajectory, needs_browser

from calib.reports.browser import find_browser
from calib.view import ViewSession, bind_rule, open_replay, run_replay
from pirnet import lm

LINE = line_trajectory("view-browser-line")

MAGNET = "(document.getElementById('magnet') || {getAttribute: () => null}).getAttribute('data-position')"


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    from calib.config.bench import load_bench
    from calib.config.trajectory import load_trajectory
    from calib.sim.stream import simulate_stream

    d = tmp_path_factory.mktemp("view-browser")
    (d / "line.toml").write_text(LINE)
    return simulate_stream(d / "s.h5", load_bench(), load_trajectory(d / "line.toml"))


@needs_browser
def test_the_page_shows_a_replay_live_and_survives_a_closed_tab(stream):
    from cdp import Browser

    rep = open_replay(stream)
    rep.method.solve(rep.B[0], rep.noise_T, rep.valid[0], lm.LMOptions())  # the kernels loaded before the clock
    session = ViewSession(rep.setup(), bind_rule(None, 0)).start()
    origin = f"http://127.0.0.1:{session.server.port}/"
    replay = threading.Thread(target=lambda: (run_replay(rep, session, speed=0.5), session.finish()), daemon=True)
    try:
        with Browser(find_browser()) as b:
            tab = b.new_tab(session.url)
            ready = tab.wait_for("window.calibView && window.calibView.connected && window.calibView.sensors", 10)
            assert ready == 25, "the page never received the array"
            assert tab.eval("document.querySelectorAll('[data-sensor]').length") == 25

            started = time.monotonic()
            replay.start()
            first = tab.wait_for(f"window.calibView.framesReceived > 0 && {MAGNET}", 2.0)
            assert first, "no frame within 2 s of the replay's start"
            moved = tab.wait_for(f"{MAGNET} !== {json.dumps(first)} && {MAGNET}",
                                 max(0.0, 2.0 - (time.monotonic() - started)))
            assert moved and time.monotonic() - started <= 2.5, "the magnet did not move within 2 s"
            assert tab.eval("document.querySelectorAll('[data-sensor]').length") == 25
            drawn = tab.eval("Array.from(document.querySelectorAll('[data-sensor]')).filter(e => e.getAttribute('d')).length")
            assert drawn >= 20, f"only {drawn} of 25 arrows drawn"
            state = tab.eval("({n: window.calibView.framesReceived, t: window.calibView.lastFrameTime})")
            assert state["n"] >= 2 and state["t"] > 0
            errors, requests = tab.console_errors(), tab.requests() + tab.websockets()

            tab.close()  # a closed tab: the server lets it go, the replay goes on
            gone = time.monotonic() + 5
            while session.broadcaster.stats()["clients"] and time.monotonic() < gone:
                time.sleep(0.05)
            assert session.broadcaster.stats()["clients"] == 0
            again = b.new_tab(session.url)
            assert again.wait_for("window.calibView && window.calibView.framesReceived >= 3", 5.0), \
                "a reopened tab gets no frames"
            assert again.wait_for("window.calibView.state === 'done'", 10.0), "the end was not shown"
            errors += again.console_errors()
            requests += again.requests() + again.websockets()
    finally:
        if replay.is_alive():
            replay.join(timeout=20)
        session.close()
    assert not errors, errors
    outside = [u for u in requests if not (u.startswith(origin) or u.startswith(origin.replace("http", "ws", 1))
                                           or u.startswith("data:"))]
    assert not outside, f"requests to other places than the view's server: {outside}"
    assert any(u.startswith(origin + "static/view.js") for u in requests)
