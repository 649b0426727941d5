"""The bench loop's callbacks that feed a :class:`~calib.view.broadcast.Broadcaster`.

- :class:`TrackFeed` — ``progress(k, F, state)`` of :func:`calib.track.run.track_stream`
  (``calib track --view``, ``calib view --replay``): a frame message at most
  :data:`DISPLAY_RATE_HZ` times a second of wall time (and always the last frame). A page
  draws at most that often anyway; building and serialising a message for each of thousands
  of frames a second would cost the loop time, so the frames in between are *skipped* (counted
  in :attr:`TrackFeed.skipped`: the bench keeps them all, the page shows the newest).
- :class:`CollectFeed` — ``progress(n_done, n_configs, info)`` of
  :func:`calib.bench.collect.collect`: the progress after each configuration and its burst
  (the mean of its readings under the validity rule a file's bursts are read with —
  :func:`calib.data.frames.live_burst`: saturated and overflowed readings left out — the
  background less when this session captured one; the sensors with a reading left out marked
  saturated; the tracker's pose).
- :class:`Pacer` — a replay at ``speed`` × the recorded pace: waits after each frame until the
  next one is due (the solver's own time per frame is measured before, so it is not changed).

A feed never raises into the loop: what goes wrong is counted (``errors``) and said at the end.
"""

from __future__ import annotations

import math
import time

import numpy as np

from calib.data.frames import live_burst
from calib.view.broadcast import Broadcaster
from calib.view.messages import array_plane, end_message, frame_message, progress_message, reason_names
from pirnet.geometry import SensorArray

DISPLAY_RATE_HZ = 25.0  # frames a second built for the page, at most


class TrackFeed:
    """``track_stream``'s progress callback feeding ``broadcaster`` (module description).
    ``flags``: the frame's flag bits by name (:data:`calib.track.run.TRACK_FLAGS`);
    ``tracker``: the tracker's poses at the frames' times (F, 6) or None."""

    def __init__(self, broadcaster: Broadcaster, array: SensorArray, flags: dict, *, tracker=None,
                 rate_hz: float = DISPLAY_RATE_HZ, clock=time.perf_counter) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.b, self.array, self.flags = broadcaster, array, flags
        self.plane = array_plane(array.positions)
        self.tracker = None if tracker is None else np.asarray(tracker, dtype=float)
        self.period = 1.0 / rate_hz
        self.clock = clock
        self._last = -math.inf
        self.frames = 0  # frames the loop reported
        self.shown = 0  # frames built and published
        self.skipped = 0  # frames between two published ones
        self.errors = 0
        self.last_error: str | None = None

    def __call__(self, k: int, F: int, st: dict) -> None:
        self.frames += 1
        now = self.clock()
        if now - self._last < self.period and k < F - 1:
            self.skipped += 1
            return
        self._last = now
        try:
            pf = st.get("pose_filtered")
            filtered = pf is not None and bool(np.isfinite(pf).all())
            self.b.publish(frame_message(
                self.array, self.plane, st["B"], k=k, t_s=st["t_s"], valid=st.get("valid"),
                pose=pf if filtered else st["pose"],
                tracker=None if self.tracker is None or k >= len(self.tracker) else self.tracker[k],
                reasons=reason_names(st["reasons"], self.flags), latency_s=st["latency_s"], n_frames=F,
                extra={"filtered": filtered, "rate_hz": _finite(st.get("rate_hz")), "processed": st.get("processed"),
                       "solver_dropped": st.get("dropped")}))
            self.shown += 1
        except Exception as e:  # the view must never stop the loop
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"

    def finish(self, *, stopped: str | None = None) -> None:
        """The end: ``stopped`` says why when the loop did not run to its end."""
        st = self.b.stats()
        self.b.publish(end_message(state="stopped" if stopped else "done", reason=stopped, shown=self.shown,
                                   published=st["published"], dropped=st["max_dropped"]))


class CollectFeed:
    """``collect``'s progress callback feeding ``broadcaster`` (module description);
    ``done_at_start``: configurations already in the file (a resumed run)."""

    def __init__(self, broadcaster: Broadcaster, array: SensorArray, *, done_at_start: int = 0,
                 clock=time.monotonic) -> None:
        self.b, self.array = broadcaster, array
        self.plane = array_plane(array.positions)
        self.done_at_start = int(done_at_start)
        self.clock = clock
        self.t0 = clock()
        self.last: dict = {"done": self.done_at_start, "total": 0, "retakes": 0, "saturated": 0, "frames_lost": 0}
        self.errors = 0
        self.last_error: str | None = None

    def start(self, total: int) -> None:
        """Before the first move: configuration ``done_at_start + 1`` of ``total``."""
        self.last["total"] = int(total)
        self._progress("collecting")

    def _progress(self, state: str, stopped: str | None = None) -> None:
        L = self.last
        self.b.publish(progress_message(L["done"], L["total"], elapsed_s=self.clock() - self.t0, retakes=L["retakes"],
                                        saturated=L["saturated"], frames_lost=L["frames_lost"],
                                        done_at_start=self.done_at_start, state=state, stopped=stopped))

    def __call__(self, done: int, total: int, info: dict) -> None:
        try:
            self.last.update(done=int(done), total=int(total), retakes=int(info.get("retakes", 0)),
                             saturated=int(info.get("saturated", 0)), frames_lost=int(info.get("frames_lost", 0)))
            self._progress("collecting" if done < total else "done")
            if info.get("burst_T") is not None:  # its mean as the file's bursts are read (calib.data.frames)
                bg = info.get("background_T")
                mean, valid, sat = live_burst(info["burst_T"], self.array.full_scale_T, overflow=info.get("overflow"),
                                              background_T=bg)
                self.b.publish(frame_message(self.array, self.plane, mean, k=done - 1, t_s=self.clock() - self.t0,
                                             valid=valid, saturated=sat, tracker=info.get("pose"), n_frames=total,
                                             extra={"config": int(done), "background_subtracted": bg is not None}))
        except Exception as e:  # never into the collection
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"

    def finish(self, *, stopped: str | None = None) -> None:
        self._progress("stopped" if stopped else "done", stopped)
        st = self.b.stats()
        self.b.publish(end_message(state="stopped" if stopped else "done", reason=stopped,
                                   shown=self.last["done"] - self.done_at_start, published=st["published"],
                                   dropped=st["max_dropped"]))


class Pacer:
    """A progress callback that holds a replay to ``speed`` × the recorded times ``t_s``: after
    frame k it waits until frame k + 1 is due."""

    def __init__(self, t_s, speed: float, *, clock=time.perf_counter, sleep=time.sleep) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.t = np.asarray(t_s, dtype=float)
        self.speed = float(speed)
        self.clock, self.sleep = clock, sleep
        self._start: float | None = None

    def __call__(self, k: int, F: int, st: dict | None = None) -> None:
        now = self.clock()
        if self._start is None:
            self._start = now - (self.t[k] - self.t[0]) / self.speed
        if k + 1 >= len(self.t):
            return
        due = self._start + (self.t[k + 1] - self.t[0]) / self.speed
        while now < due:
            self.sleep(min(due - now, 0.05))
            now = self.clock()


def chain(*callbacks):
    """One progress callback calling each of ``callbacks`` (None ones left out) in turn."""
    cbs = [c for c in callbacks if c is not None]

    def call(*a):
        for c in cbs:
            c(*a)

    return call


def _finite(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)
