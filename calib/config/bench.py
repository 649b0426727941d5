"""Bench configs (``procedures/bench/*.toml``): what the bench is made of, validated on load.

A config names the array, the magnet, the three devices (array link, robot, tracker) with
their registrations and the robot's safety envelope, how bursts are checked, and — for a
simulated bench — the plant's effects. ``kind = "sim"`` builds the simulated devices from
the same tables; a user with hardware swaps in ``kind = "real"`` and the device addresses,
and nothing else changes. Every problem is one line naming the file, key and problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.config.devices import Registration, RobotGeometry, SafetyEnvelope
from calib.config.loader import PROCEDURES_DIR, ProcedureError, Table, load_toml_extending
from calib.config.registrations import REGISTRATIONS, Fiducials, RegistrationRecord, parse_fiducials, parse_records
from calib.config.sim import DEFAULT_ON, EFFECTS, QMC5883L_RANGES, RENAMED, EffectConfig, unknown_effect_message
from pirnet.geometry import MAGNET_SHAPES, MagnetSpec, SensorArray

DEFAULT_BENCH = PROCEDURES_DIR / "bench" / "sim.toml"


@dataclass(frozen=True)
class CollectSettings:
    max_retakes: int = 3
    tracker_window: int = 20  # tracker samples averaged before and after each burst
    tracker_motion_tol_m: float = 2e-4  # body moved more than this during a burst: retake
    max_lost_frames: int = 5  # frames missing from a burst's sequence before a retake
    burst_timeout_s: float = 5.0


@dataclass(frozen=True)
class SimSettings:
    seed: int = 2026
    effects: EffectConfig = field(default_factory=EffectConfig)
    tracker_noise_m: float = 1e-4
    tracker_noise_rad: float = 8.7e-4
    robot_repeatability_m: float = 3e-5
    record_pose_std: bool = True  # False: the simulated tracker does not record its scatter
    # [sim.registration_error]: registration name -> (translation m, rotation rad) by which this
    # file's registration misses the simulated truth (directions drawn from the seed)
    registration_error: dict[str, tuple[float, float]] = field(default_factory=dict)
    # the registrations the errors apply to (calib register pins them on its first edit, so
    # that editing the registrations never moves the simulated world): key -> UR pose vector
    as_built: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class BenchConfig:
    path: str
    name: str
    kind: str  # "sim" or "real"
    array: SensorArray
    range_gauss: int
    rate_hz: float
    magnet: MagnetSpec
    magnet_id: str
    array_id: str
    link_port: str
    link_baudrate: int
    link_timeout_s: float
    robot_host: str
    geometry: RobotGeometry
    envelope: SafetyEnvelope
    speed_m_s: float
    accel_m_s2: float
    park_pose: np.ndarray  # magnet pose (array frame) for background captures
    tracker_system: str
    tracker_address: str
    tracker_body: str
    tracker_rate_hz: float
    registration: Registration
    # the tracker's position error per axis (m) of a recorded pose, where the tracker does
    # not record its scatter ([tracker] sigma_m; None: not stated)
    tracker_sigma_m: float | None
    collect: CollectSettings
    sim: SimSettings | None
    # how far the tracker's clock runs behind the array's ([tracker] lag_s): a pose taken at
    # array time t carries the tracker timestamp t + lag_s (simulated streams apply it;
    # pirnet.tracking.clock.estimate_lag measures it)
    tracker_lag_s: float = 0.0
    # the array's fiducials ([fiducials]) the registrations touch; None: the file has none
    fiducials: Fiducials | None = None
    # the robot's touch probe tip in the TCP frame ([robot] probe_tip_tcp_m)
    robot_probe_tip_tcp_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # the tracker's pointer body ([tracker] probe_id) and its tip in that body's frame
    tracker_probe_id: str | None = None
    tracker_probe_tip_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # what calib register recorded ([registrations.<name>])
    registrations: dict[str, RegistrationRecord] = field(default_factory=dict)


def _array(t: Table) -> tuple[SensorArray, int, float]:
    t.unknown({"rows", "cols", "pitch_m", "positions_m", "sensor_model", "range_gauss", "rate_hz"})
    rng = t.get("range_gauss", int, 8, choices=tuple(QMC5883L_RANGES))
    _, fs, lsb = QMC5883L_RANGES[rng]
    model = t.get("sensor_model", str, "QMC5883L")
    if "positions_m" in t.data:
        try:
            pos = np.asarray(t.data["positions_m"], dtype=float)
        except (TypeError, ValueError):
            raise t.fail("positions_m", "expected a list of [x, y, z]") from None
        if pos.ndim != 2 or pos.shape[1] != 3 or not np.isfinite(pos).all():
            raise t.fail("positions_m", "expected a list of [x, y, z]")
        arr = SensorArray(pos, sensor_model=model, full_scale_T=fs, lsb_T=lsb)
    else:
        arr = SensorArray.grid(t.get("rows", int, 5, lo=1), t.get("cols", int, 5, lo=1),
                               t.get("pitch_m", float, 0.04, lo=1e-4), sensor_model=model,
                               full_scale_T=fs, lsb_T=lsb)
    return arr, rng, t.get("rate_hz", float, 100.0, lo=1.0, hi=1000.0)


def _magnet(t: Table) -> tuple[MagnetSpec, str]:
    t.unknown({"shape", "outer_diameter_m", "inner_diameter_m", "length_m", "count", "grade",
               "remanence_T", "moment_Am2", "magnet_id"})
    try:
        spec = MagnetSpec(
            shape=t.get("shape", str, "ring", choices=MAGNET_SHAPES),
            outer_diameter_m=t.get("outer_diameter_m", float, 0.010),
            inner_diameter_m=t.get("inner_diameter_m", float, 0.0),
            length_m=t.get("length_m", float, 0.010),
            count=t.get("count", int, 1, lo=1),
            grade=t.get("grade", str, "N45"),
            remanence_T=t.get("remanence_T", float, None) if "remanence_T" in t.data else None,
            moment_Am2=t.get("moment_Am2", float, None) if "moment_Am2" in t.data else None,
        )
        spec.nominal_moment_Am2  # noqa: B018 - validates remanence / grade
    except ValueError as e:
        raise t.fail("shape", str(e)) from None
    return spec, t.get("magnet_id", str, f"{spec.shape}-{spec.grade}")


def _sim(t: Table) -> SimSettings:
    t.unknown({"seed", "tracker_noise_m", "tracker_noise_rad", "robot_repeatability_m", "effects",
               "record_pose_std", "registration_error"})
    e = t.table("effects", required=False)
    renamed = sorted(set(e.data) & set(RENAMED))
    if renamed:
        raise e.fail(renamed[0], f"renamed to {RENAMED[renamed[0]]}")
    e.unknown(set(EFFECTS) | {"enabled"})
    enabled = e.data.get("enabled", sorted(DEFAULT_ON))
    if not isinstance(enabled, list) or not all(isinstance(x, str) for x in enabled):
        raise e.fail("enabled", "expected a list of effect names")
    bad = sorted(set(enabled) - set(EFFECTS))
    if bad:
        raise e.fail("enabled", unknown_effect_message(bad[0]))
    params = {}
    for name in EFFECTS:
        if name in e.data:
            sub = e.table(name)
            sub.unknown(set(EFFECTS[name]))
            vals = {}
            for k, default in EFFECTS[name].items():
                if isinstance(default, list):
                    vals[k] = sub.vector(k, len(default), default).tolist()
                else:
                    vals[k] = sub.get(k, float, float(default))
            params[name] = vals
    return SimSettings(
        seed=t.get("seed", int, 2026),
        effects=EffectConfig(set(enabled), params),
        tracker_noise_m=t.get("tracker_noise_m", float, 1e-4, lo=0.0),
        tracker_noise_rad=t.get("tracker_noise_rad", float, 8.7e-4, lo=0.0),
        robot_repeatability_m=t.get("robot_repeatability_m", float, 3e-5, lo=0.0),
        record_pose_std=t.get("record_pose_std", bool, True),
        **_registration_error(t.table("registration_error", required=False)),
    )


#: [sim.registration_error] keys that pin the registrations the errors apply to
AS_BUILT_KEYS = ("base_to_array", "tracker_to_array")


def _registration_error(t: Table) -> dict:
    """``[sim.registration_error]``: ``<name> = [translation_m, rotation_deg]`` per registration
    (docs/registration.md), and the pinned ``base_to_array`` / ``tracker_to_array``."""
    t.unknown(set(REGISTRATIONS) | set(AS_BUILT_KEYS))
    err = {}
    for name in REGISTRATIONS:
        if name in t.data:
            v = t.vector(name, 2)
            if v[0] < 0 or v[0] > 0.05 or v[1] < 0 or v[1] > 10.0:
                raise t.fail(name, f"expected [translation_m in [0, 0.05], rotation_deg in [0, 10]], got {v.tolist()}")
            err[name] = (float(v[0]), float(np.radians(v[1])))
    built = {k: t.vector(k, 6) for k in AS_BUILT_KEYS if k in t.data}
    return {"registration_error": err, "as_built": built}


def load_bench(path: str | Path = DEFAULT_BENCH) -> BenchConfig:
    root = load_toml_extending(path)
    root.unknown({"bench", "array", "magnet", "link", "robot", "tracker", "collect", "sim", "fiducials",
                  "registrations"})
    b = root.table("bench")
    b.unknown({"name", "kind", "description", "array_id"})
    kind = b.get("kind", str, choices=("sim", "real"))
    array, range_gauss, rate = _array(root.table("array"))
    magnet, magnet_id = _magnet(root.table("magnet"))

    ln = root.table("link")
    ln.unknown({"port", "baudrate", "timeout_s"})
    port = ln.get("port", str, "emulator" if kind == "sim" else ...)
    if kind == "real" and port == "emulator":
        raise ln.fail("port", "a real bench needs the serial device, e.g. /dev/ttyUSB0")

    r = root.table("robot")
    r.unknown({"host", "base_to_array", "array_in_base", "magnet_offset_tcp_m", "magnet_axis_tcp",
               "speed_m_s", "accel_m_s2", "park_pose_m", "envelope", "probe_tip_tcp_m"})
    try:
        geometry = RobotGeometry.from_dict(r.data, where=f"{r.file}: robot")
        env_tab = r.table("envelope")
        envelope = SafetyEnvelope.from_dict(env_tab.data, where=f"{r.file}: robot.envelope")
    except ValueError as e:
        msg = str(e)
        raise ProcedureError(msg if msg.startswith(r.file) else f"{r.file}: {msg}") from None
    park = r.vector("park_pose_m", 6, [0.0, 0.0, 0.45, 0.0, 0.0, 1.0])
    if not np.isclose(np.linalg.norm(park[3:]), 1.0, atol=1e-6):
        raise r.fail("park_pose_m", "the axis (last 3 numbers) must be a unit vector")

    tr = root.table("tracker")
    tr.unknown({"system", "address", "body_id", "rate_hz", "tracker_to_array", "body_to_magnet", "sigma_m",
                "lag_s", "probe_id", "probe_tip_m"})
    system = tr.get("system", str, "sim" if kind == "sim" else ..., choices=("sim", "nokov", "qualisys"))
    if (system == "sim") != (kind == "sim"):
        raise tr.fail("system", f"a {kind} bench cannot use tracker system {system!r}")
    try:
        registration = Registration.from_dict(tr.data, where=f"{tr.file}: tracker")
    except ValueError as e:
        raise ProcedureError(str(e)) from None

    c = root.table("collect", required=False)
    c.unknown({"max_retakes", "tracker_window", "tracker_motion_tol_m", "max_lost_frames",
               "burst_timeout_s"})
    collect = CollectSettings(
        max_retakes=c.get("max_retakes", int, 3, lo=0),
        tracker_window=c.get("tracker_window", int, 20, lo=1),
        tracker_motion_tol_m=c.get("tracker_motion_tol_m", float, 2e-4, lo=0.0),
        max_lost_frames=c.get("max_lost_frames", int, 5, lo=0),
        burst_timeout_s=c.get("burst_timeout_s", float, 5.0, lo=0.01),
    )
    sim = _sim(root.table("sim", required=False)) if kind == "sim" else None
    if kind == "real" and "sim" in root.data:
        raise root.fail("sim", "a real bench has no [sim] table")
    return BenchConfig(
        path=str(path), name=b.get("name", str, Path(path).stem), kind=kind,
        array=array, range_gauss=range_gauss, rate_hz=rate, magnet=magnet, magnet_id=magnet_id,
        array_id=b.get("array_id", str, f"{array.n}-sensor {array.sensor_model}"),
        link_port=port, link_baudrate=ln.get("baudrate", int, 921600, lo=1200),
        link_timeout_s=ln.get("timeout_s", float, 1.0, lo=0.01),
        robot_host=r.get("host", str, "sim" if kind == "sim" else ...),
        geometry=geometry, envelope=envelope,
        speed_m_s=r.get("speed_m_s", float, 0.1, lo=1e-4), accel_m_s2=r.get("accel_m_s2", float, 0.5, lo=1e-4),
        park_pose=park, tracker_system=system, tracker_address=tr.get("address", str, ""),
        tracker_body=tr.get("body_id", str, "magnet"), tracker_rate_hz=tr.get("rate_hz", float, 380.0, lo=1.0),
        registration=registration,
        tracker_sigma_m=tr.get("sigma_m", float, None, lo=0.0, hi=0.01) if "sigma_m" in tr.data else None,
        collect=collect, sim=sim,
        tracker_lag_s=tr.get("lag_s", float, 0.0, lo=-1.0, hi=1.0),
        fiducials=parse_fiducials(root.table("fiducials")) if "fiducials" in root.data else None,
        robot_probe_tip_tcp_m=_tip(r, "probe_tip_tcp_m"),
        tracker_probe_id=tr.get("probe_id", str, None) if "probe_id" in tr.data else None,
        tracker_probe_tip_m=_tip(tr, "probe_tip_m"),
        registrations=parse_records(root.table("registrations", required=False)),
    )


def _tip(t: Table, key: str) -> np.ndarray:
    """A probe tip offset (m), at most 0.5 m from its frame's origin."""
    v = t.vector(key, 3, [0.0, 0.0, 0.0])
    if np.linalg.norm(v) > 0.5:
        raise t.fail(key, f"a probe tip {np.linalg.norm(v):.3f} m from its frame is not a probe")
    return v


def registration_values(cfg: BenchConfig) -> dict[str, list[float]]:
    """The bench's three registrations as numbers (SI; transforms as UR pose vectors), as a
    dataset records them (root attribute ``registration``) so that a correction found on the
    data can be told to belong to this registration."""
    reg = cfg.registration
    return {"base_to_array": cfg.geometry.base_to_array.to_pose6().tolist(),
            "tracker_to_array": reg.tracker_to_array.to_pose6().tolist(),
            "magnet_offset_body_m": reg.magnet_offset_body_m.tolist(),
            "magnet_axis_body": reg.magnet_axis_body.tolist()}
