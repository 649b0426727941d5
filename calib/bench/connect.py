"""A bench: the three devices of a bench config, connected, simulated or real.

``open_bench(cfg)`` gives the same :class:`Bench` for ``kind = "sim"`` (one plant behind a
firmware emulator on a pseudo-terminal, a simulated arm and a simulated tracker) and for
``kind = "real"`` (the MCU on a serial port, a UR arm over ur-rtde, NOKOV or Qualisys).
Collection only talks to ``bench.link``, ``bench.robot`` and ``bench.tracker``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from calib.bench.devices.array_link import ArrayLink
from calib.bench.devices.firmware_emulator import FirmwareEmulator
from calib.bench.devices.robot.sim import SimRobot
from calib.bench.devices.robot.ur import URRobot
from calib.bench.devices.tracker.nokov import NokovTracker
from calib.bench.devices.tracker.qualisys import QualisysTracker
from calib.bench.devices.tracker.sim import SimTracker
from calib.config.bench import BenchConfig
from calib.config.sim import EffectConfig
from calib.sim.plant import Plant
from calib.sim.world import SimWorld, sim_world


@dataclass
class SimFaults:
    """Faults injected into the simulated bench (tests and fault drills)."""

    protective_stop_at_move: int | None = None
    connection_lost_at_move: int | None = None
    tracker_lose_after_samples: int | None = None
    tracker_dropout_prob: float = 0.0
    link_vanish_after_frames: int | None = None
    link_corrupt_prob: float = 0.0
    link_drop_prob: float = 0.0
    link_duplicate_prob: float = 0.0
    link_garbage_prob: float = 0.0


@dataclass
class Bench:
    cfg: BenchConfig
    link: Any
    robot: Any
    tracker: Any
    plant: Plant | None = None
    emulator: FirmwareEmulator | None = None
    world: SimWorld | None = None  # the simulated bench's true registrations
    _closed: bool = field(default=False, repr=False)

    def set_magnet_present(self, present: bool, operator: Callable[[str], None] | None) -> None:
        """Take the magnet off the tool for a background capture, or put it back.

        On the simulated bench the plant does it; on a real bench the operator does, and
        ``operator(message)`` must return once they have (None: no operator, refuse)."""
        if self.plant is not None:
            self.plant.set_magnet_present(present)
            return
        what = ("Put the magnet back on the tool" if present else
                "Take the magnet off the tool (the arm is at the park pose)")
        if operator is None:
            raise RuntimeError(f"a background capture needs the operator: {what.lower()}; run "
                               "calib collect interactively")
        operator(what)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fn in (getattr(self.robot, "stop", None), getattr(self.robot, "close", None),
                   getattr(self.tracker, "close", None), getattr(self.link, "close", None),
                   getattr(self.emulator, "stop", None)):
            if fn is None:
                continue
            try:
                fn()
            except Exception:  # closing must not hide the error that brought us here
                pass

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_plant(cfg: BenchConfig, effects: EffectConfig | None = None, world: SimWorld | None = None,
               run: int = 0) -> Plant:
    """The plant of the simulated bench ``cfg`` (its effects, or ``effects``), in its true
    world (:func:`calib.sim.world.sim_world`); ``run``: which run of the bench (its own noise)."""
    world = world or sim_world(cfg)
    return Plant(cfg.array, cfg.magnet, cfg.sim.effects if effects is None else effects, seed=cfg.sim.seed,
                 range_gauss=cfg.range_gauss, tracker_to_array=world.tracker_to_array,
                 magnet_error_body=world.magnet_error_body, run=run)


def open_bench(cfg: BenchConfig, faults: SimFaults | None = None) -> Bench:
    """Build and connect the devices; the caller closes the bench."""
    if cfg.kind == "sim":
        return _open_sim(cfg, faults or SimFaults())
    if faults is not None:
        raise ValueError("faults can only be injected into a simulated bench")
    return _open_real(cfg)


def _open_sim(cfg: BenchConfig, f: SimFaults) -> Bench:
    world = sim_world(cfg)
    plant = make_plant(cfg, world=world)
    seed = cfg.sim.seed
    emu = FirmwareEmulator(plant, rate_hz=cfg.rate_hz, realtime=False, seed=seed + 1,
                           corrupt_prob=f.link_corrupt_prob, drop_prob=f.link_drop_prob,
                           duplicate_prob=f.link_duplicate_prob, garbage_prob=f.link_garbage_prob,
                           vanish_after_frames=f.link_vanish_after_frames)
    bench = Bench(cfg, None, None, None, plant, emu, world)
    try:
        link = ArrayLink(emu.port, baudrate=cfg.link_baudrate, n_sensors=cfg.array.n,
                         timeout_s=cfg.link_timeout_s)
        bench.link = link
        emu.start()
        bench.robot = SimRobot(cfg.geometry, cfg.envelope, plant, cfg.sim.robot_repeatability_m,
                               seed=seed + 2, speed=cfg.speed_m_s, accel=cfg.accel_m_s2,
                               protective_stop_at_move=f.protective_stop_at_move,
                               connection_lost_at_move=f.connection_lost_at_move,
                               world_base_to_array=world.base_to_array)
        bench.robot.connect()
        bench.tracker = SimTracker(plant, cfg.registration, noise_pos_m=cfg.sim.tracker_noise_m,
                                   noise_rot_rad=cfg.sim.tracker_noise_rad, rate_hz=cfg.tracker_rate_hz,
                                   seed=seed + 3, dropout_prob=f.tracker_dropout_prob,
                                   lose_after_samples=f.tracker_lose_after_samples,
                                   body_id=cfg.tracker_body)
        bench.tracker.connect()
    except BaseException:
        bench.close()
        raise
    return bench


def _open_real(cfg: BenchConfig, *, link: bool = True, robot: str = "drive", tracker: bool = True) -> Bench:
    """The real devices asked for, connected (everything closed again if one fails)."""
    bench = Bench(cfg, None, None, None)
    try:
        if link:
            bench.link = ArrayLink(cfg.link_port, baudrate=cfg.link_baudrate, n_sensors=cfg.array.n,
                                   timeout_s=cfg.link_timeout_s)
        if robot != "none":
            bench.robot = URRobot(cfg.robot_host, cfg.geometry, cfg.envelope, speed=cfg.speed_m_s,
                                  accel=cfg.accel_m_s2, receive_only=robot == "read")
            bench.robot.connect()
        if tracker:
            bench.tracker = _real_tracker(cfg)
            bench.tracker.connect()
    except BaseException:
        bench.close()
        raise
    return bench


def open_for_registration(cfg: BenchConfig, *, robot: str = "none", tracker: bool = False) -> Bench:
    """The devices a registration needs, connected: ``robot`` ``"none"``, ``"read"`` (the
    receive interface only: the operator jogs the arm on the pendant while the command
    reads its TCP pose, and nothing can be sent) or ``"drive"`` (moves, checked against the
    envelope); the tracker when ``tracker``. The array is not read. A simulated bench opens
    whole (its devices share one plant)."""
    if robot not in ("none", "read", "drive"):
        raise ValueError(f"open_for_registration: robot must be none, read or drive, got {robot!r}")
    if cfg.kind == "sim":
        return open_bench(cfg)
    return _open_real(cfg, link=False, robot=robot, tracker=tracker)


def _real_tracker(cfg: BenchConfig) -> Any:
    if cfg.tracker_system == "nokov":
        return NokovTracker(cfg.tracker_address or "10.1.1.198")
    return QualisysTracker(cfg.tracker_address or "127.0.0.1")
