"""The clocks and the tracker feeds of a live recording (:mod:`calib.track.record`): the
array's MCU clock unwrapped (:class:`ArrayClock`), the simulated tracker read on the array's
clock (:class:`SimTrackerFeed`) and a real tracker drained on its own thread in windows of
:data:`TRACKER_WINDOW_S` (:class:`LiveTrackerFeed`)."""

from __future__ import annotations

import math
import threading

import numpy as np

from calib.bench.connect import Bench
from calib.bench.devices.tracker.base import RigidBodySample, TrackerError

TRACKER_WINDOW_S = 0.2  # a real tracker is drained in windows of this length (s)


class ArrayClock:
    """The MCU's 32-bit microsecond clock, unwrapped across every frame read (s)."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._wraps = 0

    def at(self, mcu_time_us: int) -> float:
        raw = int(mcu_time_us) % (1 << 32)
        if self._last is not None and raw < self._last:
            self._wraps += 1
        self._last = raw
        return (self._wraps * (1 << 32) + raw) * 1e-6

    def burst_times(self, mcu_time_s: np.ndarray) -> np.ndarray:
        """Times of a burst (its ``mcu_time_s``, unwrapped from its first frame's raw value)."""
        rel = np.asarray(mcu_time_s, float) - float(mcu_time_s[0])
        first = self.at(int(round(float(mcu_time_s[0]) * 1e6)) % (1 << 32))
        t = first + rel
        self.at(int(round(float(mcu_time_s[-1]) * 1e6)) % (1 << 32))
        return t


# --------------------------------------------------------------------------------------
# the tracker, on its own clock
# --------------------------------------------------------------------------------------


class SimTrackerFeed:
    """The simulated tracker, sampled on its own clock in step with the array's frames: its
    frames are at ``k / rate`` on the tracker clock (``t_array + lag``), each seeing the body
    where the plant has it at that instant (:meth:`Plant.tracker_clock`), with the simulated
    tracker's noise and faults."""

    def __init__(self, bench: Bench, lag_s: float) -> None:
        self.tracker = bench.tracker
        self.body = bench.cfg.tracker_body
        self.view = bench.plant.tracker_clock(lag_s)
        self.tracker.plant = self.view  # SimTracker samples what the view shows it
        self.lag = float(lag_s)
        self.rate = float(self.tracker.rate_hz)
        self._k: int | None = None
        self._t_from = math.inf
        self.samples: list[RigidBodySample] = []
        self.missed = 0

    def begin(self, t0_array: float) -> None:
        self._t_from = t0_array + self.lag
        self._k = int(math.ceil(self._t_from * self.rate - 1e-9))

    def advance(self, t_array: float) -> None:
        """Every tracker frame up to the instant the array frame at ``t_array`` was taken."""
        if self._k is None:
            return
        until = t_array + self.lag
        while self._k / self.rate <= until + 1e-12:
            self.view.time_s = self._k / self.rate
            self.samples.extend(self.tracker.read_window(self.body, n=1))
            self._k += 1

    def finish(self) -> None:
        pass

    def trim(self, t_array: float) -> None:
        """Forget the samples taken after the array frame at ``t_array``."""
        limit = t_array + self.lag + 1e-12
        self.samples = [s for s in self.samples if s.system_time <= limit]

    def clock_offset(self, frames_host: np.ndarray, frames_t: np.ndarray) -> tuple[float, str]:
        return 0.0, "simulated: the tracker's clock reads t_array + [tracker] lag_s"


class LiveTrackerFeed:
    """A real tracker drained in a thread, in windows of :data:`TRACKER_WINDOW_S`, from the
    motion's start; a failure (the stream stopped, the body lost for ``lost_after_s``) is
    kept in :attr:`error` for the recording loop."""

    def __init__(self, bench: Bench) -> None:
        self.tracker = bench.tracker
        self.body = bench.cfg.tracker_body
        self.samples: list[RigidBodySample] = []
        self.error: BaseException | None = None
        self.missed = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def begin(self, t0_array: float) -> None:
        self._thread = threading.Thread(target=self._run, name="tracker feed", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last_frame = None
        try:
            while not self._stop.is_set():
                for s in self.tracker.read_window(self.body, duration_s=TRACKER_WINDOW_S):
                    if s.frame is not None:
                        if last_frame is not None and s.frame > last_frame + 1:
                            self.missed += s.frame - last_frame - 1
                        last_frame = s.frame
                    self.samples.append(s)
        except TrackerError as e:
            self.error = e

    def advance(self, t_array: float) -> None:
        if self.error is not None:
            raise self.error

    def trim(self, t_array: float) -> None:
        pass  # a real tracker's samples are kept as they came: its clock is not the array's

    def finish(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(TRACKER_WINDOW_S + 2.0)

    def clock_offset(self, frames_host: np.ndarray, frames_t: np.ndarray) -> tuple[float, str]:
        """The constant that puts the first sample's tracker time at its host arrival time on
        the array clock (the array clock at a host time: the nearest frame's, shifted)."""
        first = next((s for s in self.samples if s.system_time is not None), None)
        if first is None or frames_host.size == 0:
            return 0.0, "host arrival times (the tracker gives no timestamps)"
        i = int(np.argmin(np.abs(frames_host - first.host_time)))
        t_array = float(frames_t[i] + (first.host_time - frames_host[i]))
        return float(first.system_time - t_array), ("the tracker's system_time shifted so that its first "
                                                    "sample lands at its host arrival time on the array clock")


# --------------------------------------------------------------------------------------
# the recording
# --------------------------------------------------------------------------------------
