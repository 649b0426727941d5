"""`calib benchmark view`: does a page watching the bench slow the bench loop?

The loop is :func:`calib.track.run.track_stream` over a simulated stream of the default bench
(the line trajectory, shortened), at full speed (no pacing: the solver's own rate), timed in
three ways, interleaved and repeated (the median of each is kept):

- ``no_view`` — no progress callback at all;
- ``view_no_client`` — the view's server running on its thread and its feed called after
  every frame, no page connected;
- ``view_slow_client`` — the same with a page connected that takes one message every
  ``slow_read_s`` seconds (a slow browser or network): its frames are dropped, counted.

The ratios are each rate over ``no_view``'s (1.0: unchanged); on a shared machine they carry
the other processes' noise (``spread``: the range of the repeats over their median), so the
time the loop spends in the view's callback is measured too (``feed_share``: of the loop's wall
time) — the loop's own cost of the view, whatever else runs. The feed builds a message at
most :data:`calib.view.feeds.DISPLAY_RATE_HZ` times a second, which is what keeps the cost
small; a page's slowness never reaches the loop (:mod:`calib.view.broadcast`).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

SCHEMA = "pirnet-view-benchmark/1"
MODES = ("no_view", "view_no_client", "view_slow_client")


class _SlowPage:
    """A websocket client that reads one message every ``interval_s``."""

    def __init__(self, port: int, interval_s: float) -> None:
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}/ws", max_size=None, close_timeout=0.5).__enter__()
        self.interval_s = interval_s
        self.received = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                text = self.ws.recv(timeout=1.0)
                self.received += 1
                if '"type":"frame"' in text[:20]:
                    self.ws.send("ack")  # as the page does once it has drawn a frame (closed: the loop ends)
            except TimeoutError:
                continue
            except Exception:
                return
            self._stop.wait(self.interval_s)

    def close(self) -> None:
        self._stop.set()
        self.ws.close()
        self.thread.join(timeout=5)


def _run(rep, mode: str, slow_read_s: float) -> dict:
    from calib.track.run import TRACK_FLAGS, track_stream
    from calib.view import ViewSession, bind_rule

    if mode == "no_view":
        res = track_stream(rep.B, rep.t, rep.method, noise_T=rep.noise_T, valid=rep.valid)
        return {"rate_hz": len(rep.t) / res.wall_s}
    session = ViewSession(rep.setup(), bind_rule(None, 0)).start()
    page = None
    try:
        if mode == "view_slow_client":
            page = _SlowPage(session.server.port, slow_read_s)
            deadline = time.monotonic() + 5
            while session.broadcaster.stats()["clients"] == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
        feed = session.track_feed(rep.ds.array, TRACK_FLAGS, tracker=rep.tracker)
        spent = [0.0]

        def timed(k, F, state):  # the time the loop spends in the view's callback
            t0 = time.perf_counter()
            feed(k, F, state)
            spent[0] += time.perf_counter() - t0

        res = track_stream(rep.B, rep.t, rep.method, noise_T=rep.noise_T, valid=rep.valid, progress=timed)
        session.finish()
        st = session.broadcaster.stats()
        out = {"rate_hz": len(rep.t) / res.wall_s, "shown": feed.shown, "skipped": feed.skipped,
               "dropped": st["dropped"], "feed_errors": feed.errors + st["errors"],
               "feed_share": spent[0] / res.wall_s}
        if page is not None:
            out["received"] = page.received
        return out
    finally:
        if page is not None:
            page.close()
        session.close()


def benchmark_view(*, duration_s: float = 30.0, repeats: int = 5, slow_read_s: float = 0.25, seed: int | None = None,
                   progress=None) -> dict:
    """The three rates and their ratios (module description), one JSON-ready dict."""
    from calib.config.bench import load_bench
    from calib.config.trajectory import load_trajectory
    from calib.sim.stream import simulate_stream
    from calib.view import open_replay
    from calib.view.feeds import DISPLAY_RATE_HZ
    from pirnet import lm

    say = progress or (lambda s: None)
    line = Path(__file__).resolve().parents[2] / "procedures" / "trajectories" / "line.toml"
    traj = replace(load_trajectory(line), duration_s=float(duration_s))
    with tempfile.TemporaryDirectory(prefix="calib-view-bench-") as d:
        say("simulating the stream…")
        path = simulate_stream(Path(d) / "s.h5", load_bench(), traj, seed=seed)
        rep = open_replay(path)
    say("warming up the solver…")
    rep.method.solve(rep.B[:8], rep.noise_T, rep.valid[:8], lm.LMOptions())
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    for r in range(repeats):
        for mode in MODES:
            say(f"repeat {r + 1} of {repeats}: {mode}…")
            runs[mode].append(_run(rep, mode, slow_read_s))
    rate = {m: statistics.median(x["rate_hz"] for x in runs[m]) for m in MODES}
    slow = runs["view_slow_client"]
    return {
        "schema": SCHEMA,
        "frames": len(rep.t), "stream_s": float(rep.t[-1] - rep.t[0]), "repeats": int(repeats),
        "rate_hz": {m: round(v, 1) for m, v in rate.items()},
        "ratio": {m: round(rate[m] / rate["no_view"], 4) for m in MODES[1:]},
        "spread": {m: round(float(np.ptp([x["rate_hz"] for x in runs[m]]) / rate[m]), 4) for m in MODES},
        "feed_share": {m: round(statistics.median(x["feed_share"] for x in runs[m]), 5) for m in MODES[1:]},
        "display_rate_hz": DISPLAY_RATE_HZ,
        "slow_client": {"read_interval_s": slow_read_s,
                        "frames_shown": int(statistics.median(x["shown"] for x in slow)),
                        "frames_received": int(statistics.median(x["received"] for x in slow)),
                        "frames_dropped": int(statistics.median(x["dropped"] for x in slow))},
        "feed_errors": int(sum(x.get("feed_errors", 0) for m in MODES[1:] for x in runs[m])),
        "machine": {"cpu_count": os.cpu_count()},
    }
