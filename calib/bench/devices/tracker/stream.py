"""The thread-safe sample buffer behind the network adapters (NOKOV, Qualisys)."""

from __future__ import annotations

import threading
import time
from collections import deque

from calib.bench.devices.tracker.base import (
    DEFAULT_LOST_AFTER_S,
    RigidBodySample,
    TrackerBase,
    TrackerError,
    TrackerLost,
    check_window_args,
    lost_error,
)
from calib.config.devices import integer, number
from calib.messages import one_line

DEFAULT_BUFFER_LEN = 8192  # ~21 s at 380 fps


class StreamingTracker(TrackerBase):
    """Buffers samples pushed from a vendor callback thread; implements latest/read_window.

    Host time is ``time.monotonic()`` at arrival, on the same clock as the waits.
    """

    def __init__(self, lost_after_s: float = DEFAULT_LOST_AFTER_S, buffer_len: int = DEFAULT_BUFFER_LEN):
        super().__init__()
        self.lost_after_s = number(lost_after_s, f"{self.system}: lost_after_s", above=0.0)
        self._buffer_len = integer(buffer_len, f"{self.system}: buffer_len", lo=1)
        self._cond = threading.Condition()
        self._buf: dict[str, deque] = {}
        self._seq: dict[str, int] = {}
        self._last_valid: dict[str, RigidBodySample] = {}
        self._last_arrival: dict[str, float] = {}
        self._failure: str | None = None

    # called from the vendor's thread
    def _push(self, sample: RigidBodySample) -> None:
        with self._cond:
            b = sample.body_id
            q = self._buf.get(b)
            if q is None:
                q = self._buf[b] = deque(maxlen=self._buffer_len)
            seq = self._seq.get(b, 0) + 1
            self._seq[b] = seq
            q.append((seq, sample))
            self._last_arrival[b] = sample.host_time
            if sample.valid:
                self._last_valid[b] = sample
            self._cond.notify_all()

    def _fail(self, message: str) -> None:
        with self._cond:
            if self._failure is None:
                self._failure = one_line(message)
            self._cond.notify_all()

    def _raise_if_failed(self) -> None:
        if self._failure is not None:
            raise TrackerError(self._failure)

    def latest(self, body_id: str) -> RigidBodySample:
        self._require(body_id)
        deadline = None
        with self._cond:
            while True:
                self._raise_if_failed()
                now = time.monotonic()
                s = self._last_valid.get(body_id)
                if s is not None:
                    age = now - s.host_time
                    if age <= self.lost_after_s:
                        return s
                    raise lost_error(body_id, age)
                if deadline is None:  # never seen valid: wait for a first one
                    deadline = now + self.lost_after_s
                if now >= deadline:
                    raise lost_error(body_id, self.lost_after_s)
                self._cond.wait(deadline - now)

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]:
        check_window_args(duration_s, n, self._buffer_len)
        self._require(body_id)
        with self._cond:
            start_seq = self._seq.get(body_id, 0)
            t0 = time.monotonic()
            t_end = None if duration_s is None else t0 + duration_s
            while True:
                self._raise_if_failed()
                now = time.monotonic()
                got = self._seq.get(body_id, 0) - start_seq
                if n is not None and got >= n:
                    return self._tail(body_id, start_seq, n)
                if t_end is not None and now >= t_end:
                    out = [s for s in self._tail(body_id, start_seq, got) if s.host_time <= t_end]
                    if not out:
                        raise TrackerLost(
                            f"tracker: no frames of body {body_id!r} in {duration_s:.2f} s "
                            "(stream stopped, or body not streamed)", body_id=body_id)
                    return out
                last = max(self._last_arrival.get(body_id, t0), t0)
                if now - last > self.lost_after_s:
                    raise TrackerLost(
                        f"tracker: no frames of body {body_id!r} for {now - last:.2f} s "
                        "(stream stopped, or body not streamed)", body_id=body_id, age_s=now - last)
                wait = last + self.lost_after_s - now
                if t_end is not None:
                    wait = min(wait, t_end - now)
                self._cond.wait(max(wait, 1e-4))

    def _tail(self, body_id: str, start_seq: int, k: int) -> list[RigidBodySample]:
        q = self._buf.get(body_id, ())
        items = [(s_, x) for s_, x in q if s_ > start_seq][:k]
        if items and items[0][0] != start_seq + 1:
            raise TrackerError(
                f"tracker: buffer of {self._buffer_len} samples overflowed during the window "
                f"of body {body_id!r} (read_window too long?)")
        return [x for _, x in items]
