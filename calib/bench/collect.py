"""The burst loop: move, settle, record a burst with the tracker pose, check it, write it.

For every configuration of a plan: the robot moves to the target (the whole plan was checked
against the safety envelope before the first move), the array link drops what arrived during
the move and discards ``settle_s`` of readings, then a burst of ``samples_per_config``
consecutive frames is read between two tracker windows. The burst is retaken when the tracked
body moved during it or too many frames were lost; saturation is counted and recorded (it is
a property of the pose, a retake would not help). Each configuration is flushed to the
dataset before the next move, so a fault loses at most the configuration in progress.

A protective stop, a lost tracker, a vanished serial port or Ctrl-C end the run cleanly: the
robot is stopped, the file keeps every complete configuration, and the returned
:class:`CollectResult` says what happened and how to resume (``--resume``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from calib.bench.connect import Bench, SimFaults, open_bench
from calib.bench.devices.array_link import ArrayLinkError, Burst
from calib.bench.devices.robot.envelope import park_tcp_target, plan_tcp_targets
from calib.bench.devices.robot.faults import RobotFault
from calib.bench.devices.tracker.base import TrackerError, TrackerLost, average_pose
from calib.bench.devices.tracker.registration import average_magnet_pose
from calib.config.bench import BenchConfig, registration_values
from calib.config.plan import DEFAULT_PLAN, Plan, load_plan
from calib.data.dataset import DatasetError
from calib.data.writer import DatasetWriter
from calib.errors import UserError
from calib.messages import one_line
from pirnet.pose import matrix_to_quat, quat_to_matrix

EXTRA_DATASETS = {
    "overflow": ((None, None), np.bool_),  # (S, N): the sensor's OVL flag on that reading
    "target_pose": ((6,), np.float64),  # the plan's target (array frame)
    "retakes": ((), np.int64),
    "lost_frames": ((), np.int64),
    "body_quat_wxyz": ((4,), np.float64),  # tracked body orientation, array frame (gives the roll)
}


class BurstRejected(Exception):
    """A burst failed its checks; it is retaken."""


@dataclass
class CollectResult:
    out: str
    n_total: int
    n_done: int  # configurations in the file now
    n_new: int  # written by this session
    retakes: int = 0
    saturated_readings: int = 0
    frames_lost: int = 0
    link_stats: dict = field(default_factory=dict)
    stopped: str | None = None  # why the run stopped early (None: complete)
    retake_reasons: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.stopped is None and self.n_done == self.n_total


def plan_digest(plan: Plan) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(plan.poses, dtype=np.float64).tobytes())
    h.update(f"{plan.samples_per_config}|{plan.settle_s}|{','.join(plan.background)}".encode())
    return h.hexdigest()


class _Session:
    """One connected bench writing into one dataset."""

    def __init__(self, cfg: BenchConfig, plan: Plan, bench: Bench, writer: DatasetWriter,
                 t_offset: float) -> None:
        self.cfg, self.plan, self.bench, self.w = cfg, plan, bench, writer
        self.t_offset = t_offset
        self._mcu0: int | None = None
        self._mcu_last = 0
        self._wraps = 0
        self.background_T: np.ndarray | None = None  # (N, 3) this session's background capture, mean

    # time of a burst since the run started: the MCU clock, unwrapped across bursts
    def _times(self, burst: Burst) -> np.ndarray:
        raw = np.round(burst.mcu_time_s * 1e6).astype(np.int64)
        first = int(raw[0]) % (1 << 32)
        if self._mcu0 is None:
            self._mcu0 = first
        elif first < self._mcu_last:
            self._wraps += 1
        self._mcu_last = first
        base = self._wraps * (1 << 32) + first - self._mcu0
        return self.t_offset + (base + (raw - raw[0])) * 1e-6

    def settle(self, seconds: float) -> None:
        link = self.bench.link
        link.flush_input()
        f0 = link.read_frame()
        while True:
            f = link.read_frame()
            if ((f.mcu_time_us - f0.mcu_time_us) % (1 << 32)) * 1e-6 >= seconds:
                return

    def _tracker_window(self):
        tr, body, n = self.bench.tracker, self.cfg.tracker_body, self.cfg.collect.tracker_window
        samples = tr.read_window(body, n=n)
        good = [s for s in samples if s.valid]
        if len(good) < max(2, n // 4):
            raise TrackerLost(f"tracker: body {body!r} lost ({len(good)} of {n} samples valid)",
                              body_id=body)
        return good

    def burst(self, n: int):
        """A checked burst: (Burst, pose, pose_std); raises BurstRejected for a retake."""
        c = self.cfg.collect
        pre = self._tracker_window()
        burst = self.bench.link.read_burst(n, timeout_s=max(c.burst_timeout_s, 3.0 * n / self.cfg.rate_hz))
        post = self._tracker_window()
        reg = self.cfg.registration
        p_pre = average_magnet_pose(reg, pre)[0]
        p_post = average_magnet_pose(reg, post)[0]
        moved = float(np.linalg.norm(p_post[:3] - p_pre[:3]))
        if moved > c.tracker_motion_tol_m:
            raise BurstRejected(f"tracker moved {moved * 1e3:.2f} mm during the burst")
        if burst.lost > c.max_lost_frames:
            raise BurstRejected(f"{burst.lost} frames lost in the burst")
        pose, std = average_magnet_pose(reg, pre + post)
        q = average_pose(pre + post).quat_wxyz
        body_q = matrix_to_quat(reg.tracker_to_array.R @ quat_to_matrix(q))
        return burst, pose, std, body_q

    def background(self, tcp_park: np.ndarray, operator) -> None:
        """A capture with the magnet off the tool: even parked 0.45 m away the ring magnet
        puts ~0.7 µT on the array, twenty times a burst mean's noise."""
        self.bench.robot.move_to(tcp_park)
        self.bench.set_magnet_present(False, operator)
        try:
            self.settle(self.plan.settle_s)
            b = self.bench.link.read_burst(self.plan.background_samples,
                                           timeout_s=max(self.cfg.collect.burst_timeout_s,
                                                         3.0 * self.plan.background_samples / self.cfg.rate_hz))
        finally:
            self.bench.set_magnet_present(True, operator)
        self.w.write_background(b.B_T, self._times(b))
        self.background_T = np.nanmean(np.asarray(b.B_T, dtype=np.float64), axis=0)


def plan_targets(cfg: BenchConfig, plan: Plan) -> tuple[np.ndarray, np.ndarray]:
    """The UR targets of ``plan`` (C, 6) and of the bench's park pose (6,), the whole plan and
    the park pose checked against the bench's safety envelope (the one check ``calib
    collect`` and ``calib simulate`` make before any work):
    :class:`~calib.bench.devices.robot.envelope.EnvelopeError` for the plan,
    :class:`~calib.bench.devices.robot.envelope.ParkPoseError` for the park pose."""
    tcp_base, _ = plan_tcp_targets(plan.poses, cfg.geometry, cfg.envelope, speed=cfg.speed_m_s, accel=cfg.accel_m_s2)
    return tcp_base, park_tcp_target(cfg.park_pose, cfg.geometry, cfg.envelope, source=str(cfg.path))


def collect(
    cfg: BenchConfig,
    plan: Plan,
    out: str,
    *,
    resume: bool = False,
    overwrite: bool = False,
    faults: SimFaults | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    operator: Callable[[str], None] | None = None,
) -> CollectResult:
    """Run (or resume) a collection; returns what was done. Faults do not raise: they end
    the run and are reported in ``result.stopped``. A plan outside the envelope raises
    :class:`~calib.bench.devices.robot.envelope.EnvelopeError` before anything moves. ``operator(message)``
    asks the person at a real bench to do something (take the magnet off for a background
    capture) and returns when they have."""
    tcp_base, tcp_park = plan_targets(cfg, plan)  # before anything is connected or moved
    digest = plan_digest(plan)
    if resume:
        # before the writer opens the file: resuming rewrites the root attributes, plan_sha256
        # included, so a check after that would always pass
        _check_same_plan(out, digest)
    writer = DatasetWriter(
        out, array=cfg.array, magnet=cfg.magnet, n_samples=plan.samples_per_config,
        source="sim" if cfg.kind == "sim" else "bench",
        attrs={"bench": cfg.name, "magnet_id": cfg.magnet_id, "array_id": cfg.array_id,
               "plan": plan.name, "plan_sha256": digest, "bench_config": cfg.path,
               # the registration the poses were recorded with (a diagnosed correction applies to it)
               "registration": json.dumps(registration_values(cfg)),
               # pose_std is the scatter of this many tracker samples (its mean's error: /√n)
               "pose_std_n_samples": 2 * cfg.collect.tracker_window,
               "n_planned": int(plan.n_configs),  # a partial run says how far it got
               # where the plan came from, so that --resume can find it again
               **({"plan_file": str(plan.source)} if plan.source else {})},
        resume=resume, overwrite=overwrite,
        optional={"valid", "pose_std", "temperature", "tcp"},
    )
    try:
        return _run(cfg, plan, out, writer, tcp_base, tcp_park, digest, faults, progress, operator)
    finally:
        writer.close()


def _run(cfg, plan, out, writer, tcp_base, tcp_park, digest, faults, progress, operator) -> CollectResult:
    f = writer.h5
    if writer.n_written == 0 and "overflow" not in f["configs"]:
        for name, (tail, dtype) in EXTRA_DATASETS.items():
            shape = (plan.samples_per_config, cfg.array.n) if name == "overflow" else tail
            writer.add_config_dataset(name, shape, dtype)
    done0 = writer.n_written
    t_offset = 0.0
    if done0:
        t_offset = float(f["configs/t"][done0 - 1, -1]) + 1.0
    elif "background" in f and f["background/t"].shape[0]:
        t_offset = float(f["background/t"][()].max()) + 1.0
    res = CollectResult(out, plan.n_configs, done0, 0)
    S = plan.samples_per_config
    try:
        bench = open_bench(cfg, faults)
    except (RobotFault, TrackerError, ArrayLinkError) as e:
        res.stopped = f"could not connect the bench: {e}"
        return res
    with bench:
        ses = _Session(cfg, plan, bench, writer, t_offset)
        try:
            if "before" in plan.background and not f.attrs.get("background_before_done", False):
                ses.background(tcp_park, operator)
                writer.set_attr("background_before_done", True)
            for i in range(done0, plan.n_configs):
                reached = bench.robot.move_to(tcp_base[i])
                for attempt in range(cfg.collect.max_retakes + 1):
                    ses.settle(plan.settle_s)
                    try:
                        burst, pose, std, body_q = ses.burst(S)
                        break
                    except BurstRejected as e:
                        res.retake_reasons.append(f"configuration {i}: {e}")
                        if attempt == cfg.collect.max_retakes:
                            raise RuntimeError(
                                f"configuration {i}: burst rejected {attempt + 1} times ({e}); "
                                "check that the arm holds still and the link is clean") from None
                        res.retakes += 1
                writer.append(pose, burst.B_T, ses._times(burst), valid=np.ones(S, bool),
                              pose_std=std, temperature=burst.temperature_C, tcp=reached,
                              overflow=burst.overflow, target_pose=plan.poses[i],
                              retakes=attempt, lost_frames=burst.lost, body_quat_wxyz=body_q)
                res.n_new += 1
                res.n_done = writer.n_written
                res.saturated_readings += int(burst.overflow.sum())
                res.frames_lost += burst.lost
                if progress:  # the burst's readings (sensor axes, T) for a live view (calib collect --view)
                    progress(res.n_done, plan.n_configs, {"retakes": res.retakes,
                                                          "saturated": res.saturated_readings,
                                                          "frames_lost": res.frames_lost, "burst_T": burst.B_T,
                                                          "overflow": burst.overflow, "pose": pose,
                                                          "background_T": ses.background_T})
            if "after" in plan.background and not f.attrs.get("background_after_done", False):
                ses.background(tcp_park, operator)
                writer.set_attr("background_after_done", True)
        except (RobotFault, TrackerError, ArrayLinkError, RuntimeError) as e:
            bench.robot.stop()
            res.stopped = one_line(e)
        except KeyboardInterrupt:
            bench.robot.stop()
            res.stopped = "interrupted (Ctrl-C)"
        res.link_stats = bench.link.stats.as_dict() if bench.link is not None else {}
        res.n_done = writer.n_written
    return res


class NotACollectionRun(ValueError):
    """A file --resume cannot continue: it was not written by calib collect."""


def plan_of_run(out: str) -> Plan:
    """The plan a collection run in ``out`` was collected with, for ``--resume`` without
    ``--plan``: the plan file it records (``/@plan_file``) when that file still has the same
    hash, else the plan of ``procedures/plans/`` with that hash. :class:`NotACollectionRun`
    when the file was not written by ``calib collect``; ValueError (one line) when its plan
    cannot be found."""
    from calib.config.loader import PROCEDURES_DIR
    from calib.config.plan import load_plan

    with h5py.File(out, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    digest = attrs.get("plan_sha256")
    if not digest:
        raise NotACollectionRun(f"{out}: not a collection run (no /@plan_sha256: written by calib simulate or "
                                "calib import?), so it cannot be resumed")
    candidates = [attrs["plan_file"]] if attrs.get("plan_file") else []
    candidates += sorted(str(q) for q in (Path(PROCEDURES_DIR) / "plans").glob("*.toml"))
    for c in candidates:
        try:
            plan = load_plan(c)
        except Exception:
            continue
        if plan_digest(plan) == digest:
            return plan
    raise ValueError(f"{out} was collected with plan {attrs.get('plan', '?')!r} (sha256 {digest[:12]}…), "
                     "which is neither the file it records nor one of procedures/plans/: give it with --plan")


def check_request(out: Path, *, resume: bool, overwrite: bool) -> None:
    """``calib collect``'s --resume and --overwrite against each other and --out, before the
    bench is read."""
    if resume and overwrite:
        raise UserError("--resume continues --out and --overwrite replaces it: give one of them")
    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; give a file name")
    if resume and not out.is_file():
        raise UserError(f"--out {out}: no such file to resume (leave out --resume to start a new run)")
    if out.exists() and not (resume or overwrite):
        if not _is_collection_run(out):
            raise UserError(f"--out {out}: file exists; pass --overwrite to replace it (calib collect did "
                            "not write it, so it cannot be resumed)")
        raise UserError(f"--out {out}: file exists; add --resume to continue that run, or --overwrite "
                        "to start a new one")


def _is_collection_run(path: Path) -> bool:
    """Whether ``path`` is an HDF5 file that calib collect wrote (it records its plan's hash)."""
    try:
        with h5py.File(path, "r") as f:
            return "plan_sha256" in f.attrs
    except (OSError, ValueError):
        return False


def plan_to_collect(out: Path, plan: Path | None, *, resume: bool) -> tuple[Plan, Path, bool]:
    """The plan ``calib collect`` runs and its file: ``plan`` (default
    procedures/plans/paper-288.toml), or when resuming without one the run's own
    (:func:`plan_of_run`); and whether it is the run's own. A file to resume must be a
    collection run."""
    if resume:
        try:
            found = plan_of_run(str(out))
        except NotACollectionRun as e:
            raise UserError(f"--out {e}") from None
        except (OSError, ValueError) as e:
            if plan is None:
                raise UserError(str(e)) from None
        if plan is None:
            return found, Path(found.source), True
    plan = plan or DEFAULT_PLAN
    return load_plan(plan), plan, False


def _check_same_plan(out: str, digest: str) -> None:
    """Refuse to resume ``out`` when it was collected with another plan (DatasetError)."""
    if not os.path.isfile(out):
        return
    try:
        with h5py.File(out, "r") as f:
            have, name = f.attrs.get("plan_sha256"), f.attrs.get("plan", "?")
    except OSError:
        return  # not readable as HDF5: the writer reports it
    if isinstance(have, bytes):
        have = have.decode("utf-8", errors="replace")
    if isinstance(name, bytes):
        name = name.decode("utf-8", errors="replace")
    if have is not None and have != digest:
        raise DatasetError(f"{out}: /@plan_sha256: this run was collected with another plan "
                           f"({name}); resume it with the same plan file")

