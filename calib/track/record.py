"""Recording a live stream: the robot drives a trajectory while the array streams (issue 14).

:func:`record_stream` is the dynamic counterpart of :func:`calib.bench.collect.collect`, on
the same devices (:func:`calib.bench.connect.open_bench`: the simulated bench — the plant,
:class:`~calib.bench.devices.robot.sim.SimRobot`, the firmware emulator on a pseudo-terminal
read by :class:`~calib.bench.devices.array_link.ArrayLink`, the simulated tracker — or a
real one). In order:

1. **Before anything connects**, the whole trajectory is checked against the safety envelope
   (:func:`calib.config.trajectory.check_trajectory_envelope`: the plan check ``calib
   collect`` makes, on the poses at the tracker rate and the peak speed and acceleration),
   and mapped to the arm's servo path (:func:`~calib.bench.devices.robot.base.servo_path`:
   every target at 500 Hz through the envelope again, and the TCP's peak speed and
   acceleration against the caps); an :class:`~calib.bench.devices.robot.envelope.EnvelopeError`
   leaves nothing connected, moved or written. The park pose is checked as collect checks it.
2. A **background capture** with the magnet off the tool, parked, as collect takes one
   (:data:`BACKGROUND_SAMPLES` readings after :data:`SETTLE_S`; the operator takes the magnet
   off on a real bench), then the arm moves to the trajectory's first pose and settles.
3. The arm **drives the trajectory** (:meth:`Robot.follow
   <calib.bench.devices.robot.base.Robot.follow>`, in a worker thread: ur-rtde's servoL at
   the controller's rate on a UR, the plant's body on the emulator's clock on the simulated
   bench) while this thread reads every array frame (the link's resynchronisation, its
   counters) from the motion's start to its end, calls ``on_frame(k, t_s, B)`` for each, and
   gathers the tracker's samples on the tracker's own clock.
4. A second background capture after the motion (a complete run only).

**What the file holds** (``pirnet-calib/1``, the layout :mod:`calib.sim.stream` writes):
``/stream/B``, ``/stream/t`` — every frame of the motion, readings in tesla as the format
stores them (each sensor's own axes), times on the array's MCU clock (unwrapped, s; on the
simulated bench this is the plant's clock, the one its time-dependent effects are given
in); ``/stream/pose``, ``/stream/pose_t`` — the tracker's valid samples as magnet poses
(array frame, through the registration), stamped on the tracker's clock: on the simulated
bench ``t_tracker = t_array + [tracker] lag_s`` exactly; on a real bench the tracker's
``system_time`` shifted by one constant that puts its first sample at its host arrival
time on the array clock (root ``tracker_clock_offset_s``; the residual lag is what
:func:`pirnet.tracking.clock.estimate_lag` measures); ``/background`` — the captures;
``/configs`` — empty. Root attributes name the trajectory (``trajectory``,
``trajectory_file``, ``trajectory_sha256``, …), the rates, ``stream_start_s`` (the motion's
start on the array clock) and the link's and the tracker's counters over the stream
(``frames_lost``, ``crc_errors``, …, ``tracker_invalid_samples``), ``stopped`` (why it ended
early; empty when complete) and the lag estimated against the commanded motion
(``lag_estimate_s``, see :class:`StreamResult`).

**Atomic.** The file is built under a temporary name beside ``out`` and published when the
recording ends: complete, or stopped by Ctrl-C, a stop request, a robot fault (a protective
stop), a vanished link or a lost tracker — then with every frame up to then, a valid file,
and :attr:`StreamResult.stopped` says why in one line (the arm is stopped first). A run that
recorded no frame of the motion publishes nothing (``StreamResult.out`` is None). An
unexpected error (a bug) propagates and publishes nothing; a killed process leaves at most
the temporary ``.NAME.*.tmp`` beside ``out``, never a partial ``out``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shlex
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.bench.connect import Bench, SimFaults, open_bench
from calib.bench.devices.array_link import ArrayLinkError, Frame
from calib.bench.devices.robot.base import ServoPath, servo_path, stop_requested
from calib.bench.devices.robot.envelope import park_tcp_target
from calib.bench.devices.robot.faults import RobotFault
from calib.bench.devices.tracker.base import TrackerError
from calib.config.bench import BenchConfig, registration_values
from calib.config.trajectory import (
    BACKGROUND_SAMPLES,
    LEAD_IN_S,
    Trajectory,
    check_sim_rates,
    check_trajectory_envelope,
)
from calib.data.files import check_output
from calib.data.writer import DatasetWriter
from calib.interrupts import critical
from calib.messages import one_line
from calib.track.feeds import ArrayClock, LiveTrackerFeed, SimTrackerFeed

SETTLE_S = 0.1  # readings discarded after a move, before a capture or the motion (s)
START_LEAD_S = 0.2  # simulated bench: the motion starts at least this after the last reading produced
STARTUP_TIMEOUT_S = 10.0  # the arm must start the path within this (s)
_CLOCK_TOL_S = 5e-7  # half the MCU clock's microsecond: times this close are the same instant
_LINK_KEYS = ("frames_ok", "bytes_received", "bytes_discarded", "crc_errors", "header_errors", "duplicates",
              "frames_lost")


@dataclass
class StreamResult:
    """What :func:`record_stream` did.

    ``out``: the file written (None: no frame of the motion was recorded, no file).
    ``n_frames`` / ``n_planned``: frames in ``/stream`` and the trajectory's frames at the
    array's rate. ``t0_s``: the motion's start on the array clock (``/@stream_start_s``).
    ``n_tracker``: tracker poses in the file; ``tracker_invalid``: samples the tracker
    reported invalid (occluded), not written; ``tracker_missed``: samples missing from a
    real tracker's frame counter. ``link``: the array link's counters over the stream
    (``frames_lost``, ``crc_errors``, ``header_errors``, ``duplicates``, ``bytes_discarded``,
    ``frames_ok``, ``bytes_received``). ``lag``: the tracker clock's lag behind the array
    clock (``pirnet.tracking.clock.LagEstimate``), estimated from the tracker's poses against
    the commanded motion — the clocks' lag on the simulated bench, where the arm follows the
    array's clock; on a real bench it includes the arm's servo delay (``calib track`` can
    estimate it from the localized poses instead). ``stopped``: why the recording ended
    early (one line), None when complete. ``notes``: what the caller should know (rates
    that differ from the trajectory's, …).
    """

    out: str | None
    n_frames: int = 0
    n_planned: int = 0
    t0_s: float | None = None
    n_tracker: int = 0
    tracker_invalid: int = 0
    tracker_missed: int = 0
    n_background: int = 0
    overflow_frames: int = 0
    link: dict = field(default_factory=dict)
    lag: Any = None
    stopped: str | None = None
    notes: list[str] = field(default_factory=list)
    sensor_rate_hz: float = math.nan
    tracker_rate_hz: float = math.nan

    @property
    def complete(self) -> bool:
        return self.stopped is None and self.out is not None

    @property
    def frames_lost(self) -> int:
        return int(self.link.get("frames_lost", 0))

    @property
    def crc_errors(self) -> int:
        return int(self.link.get("crc_errors", 0))


# --------------------------------------------------------------------------------------
# the array's clock
# --------------------------------------------------------------------------------------


def bench_for_trajectory(cfg: BenchConfig, traj: Trajectory) -> tuple[BenchConfig, list[str]]:
    """The bench a trajectory is recorded on: a simulated bench's firmware and tracker run at
    the trajectory's rates (they are simulated: set as the trajectory asks); a real bench's
    run at their own (the host sends the MCU nothing: docs/serial-protocol.md), said in the
    notes when they differ from the trajectory's."""
    if cfg.kind == "sim":
        check_sim_rates(cfg, traj)
        return dataclasses.replace(cfg, rate_hz=float(traj.sensor_rate_hz),
                                   tracker_rate_hz=float(traj.tracker_rate_hz)), []
    notes = []
    if not math.isclose(cfg.rate_hz, traj.sensor_rate_hz, rel_tol=1e-6):
        notes.append(f"the array streams at its firmware's {cfg.rate_hz:g} Hz ({cfg.path}), not the "
                     f"trajectory's {traj.sensor_rate_hz:g} Hz")
    if not math.isclose(cfg.tracker_rate_hz, traj.tracker_rate_hz, rel_tol=1e-6):
        notes.append(f"the tracker streams at its own rate ({cfg.tracker_rate_hz:g} Hz in {cfg.path}), not "
                     f"the trajectory's {traj.tracker_rate_hz:g} Hz")
    return cfg, notes


def record_stream(cfg: BenchConfig, traj: Trajectory, out: str | os.PathLike, *, overwrite: bool = False,
                  progress: Callable[[int, int, dict], Any] | None = None,
                  on_frame: Callable[[int, float, np.ndarray], Any] | None = None, stop: Any = None,
                  faults: SimFaults | None = None, operator: Callable[[str], Any] | None = None,
                  background: tuple[str, ...] = ("before", "after"),
                  on_background: Callable[[str, np.ndarray, np.ndarray], Any] | None = None) -> StreamResult:
    """Drive ``traj`` on the bench ``cfg`` while the array streams, and write the recording
    to ``out`` (see the module). Returns what was done; faults and Ctrl-C do not raise: they
    end the recording (the arm stopped, what was recorded kept) and are in
    ``result.stopped``. Raises, before anything connects: EnvelopeError (the trajectory or
    the park pose leaves the envelope), OutputError (``out`` exists without ``overwrite``, or
    its folder is missing), :class:`~calib.config.trajectory.StreamError` (a simulated bench asked
    for rates it cannot give: :func:`bench_for_trajectory`).

    ``on_frame(k, t_s, B)`` is called in this thread for every frame of the motion: ``k``
    from 0, ``t_s`` its array-clock time (as in ``/stream/t``), ``B`` (N, 3) tesla (as in
    ``/stream/B``); keep it fast — the link buffers frames while it runs (a simulated
    bench's emulator waits; a real MCU's frames queue in the serial buffer and are counted
    as lost if it overflows). ``progress(k, n_planned, info)`` after each frame, ``info``
    with ``t_s``, ``frames_lost``, ``crc_errors``, ``tracker_samples``. ``stop`` (a
    ``threading.Event`` or a callable returning True) ends the recording early like Ctrl-C
    (``stopped = "stopped on request"``). ``faults`` are injected into a simulated bench
    (:class:`~calib.bench.connect.SimFaults`; the arm's moves count the park move, the move
    to the start and the path: ``protective_stop_at_move`` on the path's index stops the
    arm halfway through it). ``operator(message)`` asks the person at a real bench to take
    the magnet off and put it back (as collect does). ``background``: which captures to
    take (``"before"``, ``"after"``; the "after" one only when the motion completed);
    ``on_background(when, B, t)`` receives each capture as written (``B`` (S, N, 3) T, ``t``
    (S,) s): a live localizer subtracts the "before" one from the frames it is shown.
    """
    unknown = set(background) - {"before", "after"}
    if unknown:
        raise ValueError(f"record_stream: background: unknown capture(s) {sorted(unknown)} (before, after)")
    run_cfg, notes = bench_for_trajectory(cfg, traj)
    check_trajectory_envelope(traj, cfg)  # the plan check collect makes, before anything connects
    path = servo_path(traj.poses, traj.duration_s, cfg.geometry, cfg.envelope, name=traj.name)
    tcp_park = None
    if background:
        tcp_park = park_tcp_target(cfg.park_pose, cfg.geometry, cfg.envelope, source=str(cfg.path))
    out = os.fspath(out)
    check_output(out, overwrite=overwrite)
    # published whole: what was recorded when the motion ends (completed, stopped by a fault
    # or Ctrl-C: marked /@stream_complete = false), nothing if killed
    writer = DatasetWriter(out, array=cfg.array, magnet=cfg.magnet, n_samples=1,
                           source="sim" if cfg.kind == "sim" else "bench",
                           attrs=_root_attrs(run_cfg, traj), overwrite=overwrite, whole=True)
    try:
        rec = _Recording(run_cfg, traj, path, tcp_park, writer, background, operator, on_background)
        res = rec.run(faults, progress, on_frame, stop)
        res.notes[:0] = notes
        if res.n_frames == 0:
            res.out = None
            res.notes.append("no frame of the motion was recorded: no file written")
        else:
            writer.publish()
            res.out = out
    finally:
        writer.close()
    if rec.interrupted:  # the recording is kept whole: the Ctrl-C now
        raise KeyboardInterrupt
    return res


def recording_outcome(res: StreamResult, record: str | os.PathLike) -> list[tuple[str, int | None]]:
    """What ``calib track --record`` says of a recording, line by line, each with the exit
    code that ends the command there (None: go on and track it). Ctrl-C ends it (130) with
    what was kept; a fault that left frames tracks them, as before; nothing recorded ends it
    (3: the bench stopped)."""
    said = f"--record {record}"
    interrupted = bool(res.stopped) and "Ctrl-C" in str(res.stopped)
    if res.out is None:
        if interrupted:
            return [(f"interrupted (Ctrl-C) before the motion was recorded: nothing written to {said}", 130)]
        return [(f"[bold red]stopped:[/] {res.stopped or 'no frame recorded'}; no frame of the motion was "
                 f"recorded: nothing written to {said}", 3)]
    if interrupted:
        return [(f"interrupted (Ctrl-C): {res.n_frames} of {res.n_planned} frames kept in {record}, marked "
                 f"incomplete (calib track --replay {shlex.quote(str(record))} tracks them)", 130)]
    lines: list[tuple[str, int | None]] = [(f"recorded {record}", None)]
    if res.stopped:
        lines.append((f"[bold red]stopped:[/] {res.stopped}; the {res.n_frames} of {res.n_planned} frames "
                      f"recorded until then are kept in {record}", None))
    return lines


def _root_attrs(cfg: BenchConfig, traj: Trajectory) -> dict:
    effects = cfg.sim.effects if cfg.sim is not None else None
    interval = effects.moving_interval() if effects is not None else None
    sigma = cfg.tracker_sigma_m if cfg.tracker_sigma_m is not None else (
        cfg.sim.tracker_noise_m if cfg.sim is not None else None)
    return {
        "bench": f"{cfg.name} (calib stream, live)", "bench_config": cfg.path,
        "registration": json.dumps(registration_values(cfg)),
        "magnet_id": cfg.magnet_id, "array_id": cfg.array_id,
        "trajectory": traj.name, "trajectory_kind": traj.kind, "trajectory_file": traj.source,
        "trajectory_sha256": traj.sha256, "stream_duration_s": float(traj.duration_s),
        "sensor_rate_hz": float(cfg.rate_hz), "tracker_rate_hz": float(cfg.tracker_rate_hz),
        "stream_planned_frames": int(round(traj.duration_s * cfg.rate_hz)),
        "tracker_sigma_m": sigma,
        "sim_tracker_lag_s": float(cfg.tracker_lag_s) if cfg.kind == "sim" else None,
        "sim_seed": int(cfg.sim.seed) if cfg.sim is not None else None,
        "interference_interval_s": None if interval is None else np.asarray(interval, float),
    }


class _Recording:
    """One connected bench recording one trajectory into one writer."""

    def __init__(self, cfg: BenchConfig, traj: Trajectory, path: ServoPath, tcp_park, writer: DatasetWriter,
                 background: tuple[str, ...], operator, on_background=None) -> None:
        self.cfg, self.traj, self.path, self.tcp_park = cfg, traj, path, tcp_park
        self.w, self.background_when, self.operator = writer, background, operator
        self.on_background = on_background
        self.interrupted = False  # a Ctrl-C came while the recording was written
        self.clock = ArrayClock()
        self.res = StreamResult(None, n_planned=int(round(traj.duration_s * cfg.rate_hz)),
                                sensor_rate_hz=float(cfg.rate_hz), tracker_rate_hz=float(cfg.tracker_rate_hz))
        self.B: list[np.ndarray] = []
        self.t: list[float] = []
        self.host: list[float] = []
        self.when: list[float] = []  # each frame's time on the robot's clock
        self.over: list[bool] = []
        self.feed: SimTrackerFeed | LiveTrackerFeed | None = None

    # ------------------------------------------------------------------ steps
    def settle(self, bench: Bench, seconds: float) -> None:
        link = bench.link
        link.flush_input()
        f0 = link.read_frame()
        self.clock.at(f0.mcu_time_us)
        while True:
            f = link.read_frame()
            self.clock.at(f.mcu_time_us)
            if ((f.mcu_time_us - f0.mcu_time_us) % (1 << 32)) * 1e-6 >= seconds:
                return

    def capture_background(self, bench: Bench, when: str) -> None:
        """Parked, magnet off the tool (as collect takes a capture)."""
        bench.robot.move_to(self.tcp_park)
        bench.set_magnet_present(False, self.operator)
        try:
            self.settle(bench, SETTLE_S)
            b = bench.link.read_burst(BACKGROUND_SAMPLES, timeout_s=max(
                self.cfg.collect.burst_timeout_s, 3.0 * BACKGROUND_SAMPLES / self.cfg.rate_hz))
        finally:
            bench.set_magnet_present(True, self.operator)
        t = self.clock.burst_times(b.mcu_time_s)
        self.w.write_background(b.B_T, t)
        self.res.n_background += 1
        if self.on_background is not None:
            self.on_background(when, b.B_T, t)

    def run(self, faults, progress, on_frame, stop) -> StreamResult:
        res = self.res
        try:
            bench = open_bench(self.cfg, faults)
        except (RobotFault, TrackerError, ArrayLinkError) as e:
            res.stopped = f"could not connect the bench: {one_line(e)}"
            return res
        with bench:
            link0 = bench.link.stats.as_dict()
            try:
                if "before" in self.background_when:
                    self.capture_background(bench, "before")
                bench.robot.move_to(self.path.tcp_base[0])
                self.settle(bench, SETTLE_S)
                link0 = bench.link.stats.as_dict()
                self.stream(bench, progress, on_frame, stop)
                if res.stopped is None and "after" in self.background_when:
                    self.capture_background(bench, "after")
            except (RobotFault, TrackerError, ArrayLinkError) as e:
                bench.robot.stop()
                res.stopped = res.stopped or one_line(e)
            except KeyboardInterrupt:
                bench.robot.stop()
                res.stopped = res.stopped or "interrupted (Ctrl-C)"
            link1 = bench.link.stats.as_dict()
            res.link = {k: int(link1[k] - link0[k]) for k in _LINK_KEYS}
            try:
                with critical():  # a Ctrl-C while the frames are written waits until they are whole …
                    self.write(bench)
            except KeyboardInterrupt:
                self.interrupted = True  # … and is raised once they are published (record_stream)
        return res

    def stream(self, bench: Bench, progress, on_frame, stop) -> None:
        """The motion: the arm follows the path in a worker thread; this thread reads the
        frames of [t0, t0 + duration) on the robot's clock and the tracker's samples."""
        res, cfg, robot = self.res, self.cfg, bench.robot
        sim_clock = getattr(robot, "clock", "host") == "array"
        self.feed = SimTrackerFeed(bench, cfg.tracker_lag_s) if sim_clock else LiveTrackerFeed(bench)
        box: dict[str, Any] = {}
        started = threading.Event()
        halt = threading.Event()

        def on_start(t0: float) -> None:
            box["t0"] = t0
            started.set()

        def drive() -> None:
            try:
                box["result"] = robot.follow(self.path, start_s=start_s, stop=halt, started=on_start)
            except BaseException as e:  # handed to the recording loop
                box["error"] = e
            finally:
                started.set()

        start_s = None
        if sim_clock:  # the simulated bench: at LEAD_IN_S as calib.sim.stream does, when it can,
            # on a frame (the emulator's frames are at k / rate on the plant's clock)
            earliest = max(LEAD_IN_S, bench.plant.time_s + START_LEAD_S)
            start_s = math.ceil(earliest * cfg.rate_hz - 1e-6) / cfg.rate_hz
        worker = threading.Thread(target=drive, name="robot follow", daemon=True)
        worker.start()
        try:
            wait = STARTUP_TIMEOUT_S + 1e-4 * len(self.path)  # the driver checks every target first
            if not started.wait(wait):
                raise RobotFault(f"the arm did not start the trajectory within {wait:.0f} s",
                                 "check the robot, then run again")
            if "error" in box and "t0" not in box:
                raise box["error"]
            t0 = box["t0"]
            self._read(bench, t0, sim_clock, box, worker, halt, progress, on_frame, stop)
        except BaseException:
            halt.set()
            raise
        finally:
            halt.set()
            worker.join(STARTUP_TIMEOUT_S)
            self.feed.finish()
        if "error" in box and res.stopped is None:
            raise box["error"]  # a fault: run() stops the arm and says why

    def _read(self, bench: Bench, t0: float, sim_clock: bool, box: dict, worker: threading.Thread,
              halt: threading.Event, progress, on_frame, stop) -> None:
        res, link = self.res, bench.link
        end = t0 + self.path.duration_s
        timeout = max(self.cfg.link_timeout_s, 5.0 / self.cfg.rate_hz)
        k = 0
        began = False
        fault_at: float | None = None
        while True:
            if stop_requested(stop):
                halt.set()
                res.stopped = "stopped on request"
                return
            if "error" in box and fault_at is None:
                fault_at = getattr(box["error"], "at_s", None)
                if fault_at is None:
                    return
                # frames read before the fault was reported but taken after it are not kept
                self._trim(fault_at)
            f: Frame = link.read_frame(timeout)
            t_arr = self.clock.at(f.mcu_time_us)
            when = t_arr if sim_clock else f.host_time  # the frame's time on the robot's clock
            if fault_at is not None and when >= fault_at - _CLOCK_TOL_S:
                return  # every frame up to the fault is kept
            if when < t0 - _CLOCK_TOL_S:
                continue
            if when >= end - _CLOCK_TOL_S or ("result" in box and not sim_clock and when > box["result"].t_end_s):
                return
            if not began:
                began = True
                res.t0_s = t_arr if not sim_clock else t0
                self.feed.begin(res.t0_s)
            B = f.counts.astype(np.float64) * f.lsb_T
            self.B.append(B)
            self.t.append(t_arr)
            self.host.append(f.host_time)
            self.when.append(when)
            self.over.append(bool(np.any(f.overflow)))
            self.feed.advance(t_arr)
            if on_frame is not None:
                on_frame(k, t_arr, B)
            k += 1
            if progress is not None:
                st = link.stats
                progress(k, res.n_planned, {"t_s": t_arr, "frames_lost": st.frames_lost,
                                            "crc_errors": st.crc_errors,
                                            "tracker_samples": len(self.feed.samples)})

    def _trim(self, fault_at: float) -> None:
        """Drop the frames taken at or after ``fault_at`` (robot clock), and the tracker's
        samples after the last frame kept."""
        n = len(self.when)
        while n and self.when[n - 1] >= fault_at - _CLOCK_TOL_S:
            n -= 1
        for buf in (self.B, self.t, self.host, self.when, self.over):
            del buf[n:]
        if self.t:
            self.feed.trim(self.t[-1])

    # ------------------------------------------------------------------ the file
    def write(self, bench: Bench) -> None:
        res, w = self.res, self.w
        res.n_frames = len(self.t)
        self.overflow = int(sum(self.over))
        res.overflow_frames = self.overflow
        if res.n_frames == 0:
            return
        t = np.asarray(self.t)
        B = np.stack(self.B)
        feed = self.feed
        good = [s for s in feed.samples if s.valid]
        res.tracker_invalid = len(feed.samples) - len(good)
        res.tracker_missed = feed.missed
        offset, how = feed.clock_offset(np.asarray(self.host), t)
        pose = pose_t = None
        if good:
            pose = self.cfg.registration.magnet_pose_from(np.stack([s.position_m for s in good]),
                                                          np.stack([s.quat_wxyz for s in good]))
            stamps = np.array([s.system_time if s.system_time is not None else s.host_time for s in good])
            pose_t = stamps - offset
            order = np.argsort(pose_t, kind="stable")
            pose, pose_t = pose[order], pose_t[order]
            res.n_tracker = len(good)
            res.lag = self._lag(t, pose_t, pose)
        w.write_stream(B, t, pose, pose_t)
        interval = self.cfg.sim.effects.moving_interval() if self.cfg.sim is not None else None
        if interval is not None and not math.isclose(res.t0_s, LEAD_IN_S, abs_tol=_CLOCK_TOL_S):
            res.notes.append(f"the moving instrument crosses the volume at {interval[0]:g}-{interval[1]:g} s on "
                             f"the plant's clock and the motion started at {res.t0_s:.3f} s, not at "
                             f"{LEAD_IN_S:g} s as in calib simulate: relative to the motion it passes "
                             f"{res.t0_s - LEAD_IN_S:.3f} s earlier")
        lag = res.lag
        attrs = {
            "stream_start_s": float(res.t0_s), "stream_frames": res.n_frames,
            "stream_complete": res.stopped is None, "stopped": res.stopped or "",
            "stream_overflow_frames": int(self.overflow),
            **{f"link_{k}": int(v) for k, v in res.link.items()},
            "frames_lost": res.frames_lost, "crc_errors": res.crc_errors,
            "tracker_samples": len(feed.samples), "tracker_invalid_samples": res.tracker_invalid,
            "tracker_missed_samples": res.tracker_missed,
            "tracker_clock": how, "tracker_clock_offset_s": float(offset),
            "robot_clock": getattr(bench.robot, "clock", "host"),
        }
        if lag is not None:
            attrs.update({"lag_estimate_s": float(lag.lag_s), "lag_uncertainty_s": float(lag.uncertainty_s),
                          "lag_correlation": float(lag.correlation), "lag_ok": bool(lag.ok),
                          "lag_note": lag.reason or "tracker poses against the commanded motion"})
        for key, value in attrs.items():
            w.set_attr(key, value)

    def _lag(self, t: np.ndarray, pose_t: np.ndarray, pose: np.ndarray):
        """The tracker clock's lag behind the array clock, from the tracker's positions against
        the commanded motion at the frame times (see :class:`StreamResult`)."""
        from pirnet.tracking.clock import estimate_lag

        commanded = self.traj.positions(t - self.res.t0_s)
        try:
            return estimate_lag(t, commanded, pose_t, pose[:, :3])
        except ValueError as e:  # too few samples (a run stopped at once)
            self.res.notes.append(f"clock lag not estimated: {one_line(e)}")
            return None


__all__ = ["record_stream", "recording_outcome", "StreamResult", "bench_for_trajectory", "SETTLE_S", "BACKGROUND_SAMPLES"]
