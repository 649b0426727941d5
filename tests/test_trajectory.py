"""Trajectory plans, simulated streams and the clocks' lag (issue 14, part A)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calib.bench.connect import make_plant
from calib.bench.devices.robot.envelope import EnvelopeError
from calib.config.bench import load_bench
from calib.config.loader import PROCEDURES_DIR, ProcedureError
from calib.config.trajectory import (
    KINDS,
    LEAD_IN_S,
    TRAJECTORIES_DIR,
    StreamError,
    check_trajectory_envelope,
    is_trajectory_file,
    load_trajectory,
    progression,
    trajectory_as_plan,
)
from calib.data.dataset import read_dataset, validate_file
from calib.data.files import OutputError, sha256_file
from calib.sim.stream import digitize, simulate_stream, stream_truth
from pirnet import lm
from pirnet.forward import DipoleModel
from pirnet.tracking.clock import estimate_lag, poses_at

SHIPPED = sorted(TRAJECTORIES_DIR.glob("*.toml"))
SIM = PROCEDURES_DIR / "bench" / "sim.toml"
INTERFERENCE = PROCEDURES_DIR / "bench" / "sim-interference.toml"


@pytest.fixture(scope="module")
def bench():
    return load_bench(SIM)


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def circle_file(tmp_path: Path, *, duration=2.0, radius=0.04, turns=0.5, extra="", name="c.toml",
                sensor=200.0, law='law = "tangent"') -> Path:
    return write(tmp_path, name, f"""
[trajectory]
kind = "circle"
duration_s = {duration}
sensor_rate_hz = {sensor}
ramp_s = 0.4
{extra}
[trajectory.circle]
centre_m = [0.0, 0.0, 0.10]
radius_m = {radius}
turns = {turns}
[trajectory.axis]
{law}
""")


def line_file(tmp_path: Path, *, duration=8.0, passes=8, name="l.toml") -> Path:
    return write(tmp_path, name, f"""
[trajectory]
kind = "line"
duration_s = {duration}
ramp_s = 0.5
[trajectory.line]
start_m = [-0.04, -0.02, 0.09]
end_m = [0.04, 0.02, 0.11]
passes = {passes}
[trajectory.axis]
law = "fixed"
axis = [1.0, 0.0, 0.0]
""")


def peak_accel(traj, rate_hz: float) -> float:
    t = np.linspace(0.0, traj.duration_s, int(traj.duration_s * rate_hz) + 1)
    h = t[1] - t[0]
    p = traj.positions(t)
    return float(np.linalg.norm((p[2:] - 2 * p[1:-1] + p[:-2]) / h**2, axis=1).max())


# --------------------------------------------------------------------------------------
# the shipped trajectories
# --------------------------------------------------------------------------------------


def test_every_kind_is_shipped():
    assert all(is_trajectory_file(p) for p in SHIPPED)
    assert not is_trajectory_file(PROCEDURES_DIR / "plans" / "test-120.toml")
    kinds = {load_trajectory(p).kind for p in SHIPPED}
    assert kinds == set(KINDS)
    assert {p.stem for p in SHIPPED} >= {"hold", "line", "circle", "lissajous", "withdrawal", "interference"}


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_trajectory_fits_the_bench(path, bench):
    traj = load_trajectory(path)
    assert traj.sha256 == sha256_file(path) and traj.source == str(path)
    assert traj.sensor_rate_hz <= 200.0  # the QMC5883L's maximum
    t = traj.sample_times(traj.tracker_rate_hz)
    assert t.size == round(traj.duration_s * traj.tracker_rate_hz)
    assert traj.sample_times(traj.sensor_rate_hz).size == round(traj.duration_s * traj.sensor_rate_hz)
    poses = traj.poses(t)
    assert np.allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, atol=1e-12)
    # the default bench's workspace: ±80 mm laterally, 60-140 mm above the array
    assert np.all(np.abs(poses[:, :2]) <= 0.080 + 1e-12)
    assert np.all((poses[:, 2] >= 0.060 - 1e-12) & (poses[:, 2] <= 0.140 + 1e-12))
    check_trajectory_envelope(traj, bench)  # poses, moves, peak speed and acceleration
    # smooth: a finite acceleration does not grow when sampled ten times finer (a jump in
    # velocity would: its second difference is Δv / h)
    a1, a10 = peak_accel(traj, 1000.0), peak_accel(traj, 10000.0)
    assert a10 <= 1.05 * a1 + 1e-9
    assert a1 <= bench.envelope.max_accel_m_s2
    # at rest at both ends
    assert np.linalg.norm(traj.velocity([0.0, traj.duration_s]), axis=1).max() < 1e-4


def test_documented_path_lengths():
    lengths = {p.stem: load_trajectory(p).path_length_m() for p in SHIPPED}
    assert lengths["withdrawal"] == pytest.approx(0.185, abs=0.005)  # the in vivo 18.5 cm
    assert lengths["hold"] == 0.0
    assert lengths["circle"] == pytest.approx(2 * 2 * math.pi * 0.05, rel=1e-4)  # 2 turns, r 50 mm
    assert lengths["line"] == pytest.approx(6 * np.linalg.norm([0.12, 0.08, 0.04]), rel=1e-4)


def test_withdrawal_is_slow_wavy_and_along_its_tangent(tmp_path):
    path = TRAJECTORIES_DIR / "withdrawal.toml"
    traj = load_trajectory(path)
    t = np.linspace(traj.ramp_s, traj.duration_s - traj.ramp_s, 2000)
    v = traj.velocity(t)
    axes = traj.poses(t)[:, 3:]
    cosang = np.sum(axes * v, axis=1) / np.linalg.norm(v, axis=1)
    assert cosang.min() > 0.9999  # the axis is the direction of travel
    assert traj.max_speed_m_s() < 0.01  # slow: under 1 cm/s
    # wavy: ±1 mm, 5 waves about the smooth centreline through the waypoints
    flat = load_trajectory(write(tmp_path, "flat.toml", path.read_text().replace(
        "wave_amplitude_m = 0.001", "wave_amplitude_m = 0.0")))
    tt = np.linspace(0.0, traj.duration_s, 20001)
    d = traj.positions(tt) - flat.positions(tt)
    dist = np.linalg.norm(d, axis=1)
    assert dist.max() == pytest.approx(1e-3, rel=1e-3)
    side = np.sign(d[:, 2])[dist > 1e-5]
    assert np.count_nonzero(np.diff(side)) == 9  # 5 waves: 10 half waves


# --------------------------------------------------------------------------------------
# the motion laws
# --------------------------------------------------------------------------------------


def test_progression_is_smooth_and_monotone():
    T, r = 10.0, 1.5
    t = np.linspace(-1.0, T + 1.0, 24001)
    s = progression(t, T, r)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0, abs=1e-15)
    assert np.all(np.diff(s) >= -1e-15)
    h = t[1] - t[0]
    v = np.gradient(s, h)
    # at rest at both ends: s grows as t³ from the start (zero speed and acceleration)
    assert progression(1e-3, T, r) / 1e-3 < 1e-5 and (1 - progression(T - 1e-3, T, r)) / 1e-3 < 1e-5
    mid = (t > r) & (t < T - r)
    assert np.allclose(v[mid][5:-5], 1.0 / (T - r), rtol=1e-6)  # constant speed in between
    a = np.diff(s, 2) / h**2
    assert np.abs(a).max() < 1.1 * math.pi / (2 * r) / (T - r)  # the cosine ramp's peak, no spike


def test_axis_laws(tmp_path):
    c = load_trajectory(circle_file(tmp_path, duration=4.0))
    t = np.linspace(0.5, 3.5, 200)
    v = c.velocity(t)
    assert np.allclose(np.sum(c.poses(t)[:, 3:] * v, 1) / np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
    f = load_trajectory(circle_file(tmp_path, law='law = "fixed"\naxis = [0.0, 2.0, 0.0]', name="f.toml"))
    assert np.allclose(f.poses(t)[:, 3:], [0.0, 1.0, 0.0])
    tb = load_trajectory(circle_file(tmp_path, duration=4.0, name="t.toml", law="""law = "tumble"
axis = [1.0, 0.0, 0.0]
about = [0.0, 0.6, 0.8]
sweep_deg = 120.0"""))
    ax = tb.poses(np.linspace(0.0, 4.0, 401))[:, 3:]
    assert np.allclose(np.linalg.norm(ax, axis=1), 1.0)
    assert np.allclose(ax @ np.array([0.0, 0.6, 0.8]), 0.0, atol=1e-12)  # turns about `about`
    # the axis at the end has turned by 120° in the plane normal to `about`
    assert math.degrees(math.acos(float(ax[0] @ ax[-1]))) == pytest.approx(120.0, abs=1e-6)
    assert tb.max_angular_rate_deg_s() < 1.1 * 120.0 / (4.0 - 0.4)  # smooth, no jumps


def test_line_turns_smoothly(tmp_path):
    traj = load_trajectory(line_file(tmp_path, duration=8.0, passes=4))
    p = traj.positions(traj.sample_times(1000.0))
    d = np.linalg.norm(p - [-0.04, -0.02, 0.09], axis=1)
    L = np.linalg.norm([0.08, 0.04, 0.02])
    assert d.max() == pytest.approx(L, rel=1e-6) and d.min() == pytest.approx(0.0, abs=1e-9)
    assert peak_accel(traj, 10000.0) <= 1.05 * peak_accel(traj, 1000.0)
    assert traj.path_length_m() == pytest.approx(4 * L, rel=1e-4)


# --------------------------------------------------------------------------------------
# refusals name the file and the key
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("edit, key", [
    (lambda s: s.replace("radius_m = 0.04", "radius_m = 0.04\nradius_mm = 40"), "trajectory.circle.radius_mm"),
    (lambda s: s.replace("duration_s = 2.0", "duration_s = -1.0"), "trajectory.duration_s"),
    (lambda s: s.replace("ramp_s = 0.4", "ramp_s = 1.5"), "trajectory.ramp_s"),
    (lambda s: s.replace('kind = "circle"', 'kind = "spiral"'), "trajectory.kind"),
    (lambda s: s.replace("[trajectory.circle]", "[trajectory.line]"), "trajectory.line"),
    (lambda s: s.replace('law = "tangent"', 'law = "fixed"'), "trajectory.axis.axis"),
    (lambda s: s.replace('law = "tangent"', 'law = "wobble"'), "trajectory.axis.law"),
    (lambda s: s.replace("sensor_rate_hz = 200.0", "sensor_rate_hz = 0.0"), "trajectory.sensor_rate_hz"),
    (lambda s: s + "\n[extra]\n", "extra"),
])
def test_refusals_name_file_and_key(tmp_path, edit, key):
    good = circle_file(tmp_path)
    bad = write(tmp_path, "bad.toml", edit(good.read_text()))
    with pytest.raises(ProcedureError) as e:
        load_trajectory(bad)
    msg = str(e.value)
    assert msg.startswith(f"{bad}: {key}"), msg
    assert "\n" not in msg


def test_hold_refuses_a_moving_axis(tmp_path):
    p = write(tmp_path, "h.toml", """
[trajectory]
kind = "hold"
duration_s = 1.0
[trajectory.hold]
position_m = [0.0, 0.0, 0.1]
[trajectory.axis]
law = "tangent"
""")
    with pytest.raises(ProcedureError, match=r"h\.toml: trajectory\.axis\.law: a hold"):
        load_trajectory(p)


def test_tangent_refused_where_the_path_stops(tmp_path):
    p = write(tmp_path, "s.toml", """
[trajectory]
kind = "lissajous"
duration_s = 4.0
[trajectory.lissajous]
centre_m = [0.0, 0.0, 0.1]
amplitude_m = [0.02, 0.0, 0.0]
cycles = [1.0, 0.0, 0.0]
[trajectory.axis]
law = "tangent"
""")
    with pytest.raises(ProcedureError, match=r"trajectory\.axis\.law: the path stops"):
        load_trajectory(p)


def test_envelope_refuses_what_collect_would(tmp_path, bench):
    wide = load_trajectory(circle_file(tmp_path, radius=0.20, name="wide.toml"))
    with pytest.raises(EnvelopeError, match="x="):
        check_trajectory_envelope(wide, bench)
    fast = load_trajectory(circle_file(tmp_path, duration=2.0, turns=3.0, name="fast.toml"))
    assert fast.max_speed_m_s() > bench.envelope.max_speed_m_s
    with pytest.raises(EnvelopeError, match="speed"):
        check_trajectory_envelope(fast, bench)
    plan = trajectory_as_plan(load_trajectory(circle_file(tmp_path)))
    assert plan.n_configs == 200 and np.allclose(np.linalg.norm(plan.poses[:, 3:], axis=1), 1.0)


# --------------------------------------------------------------------------------------
# simulated streams
# --------------------------------------------------------------------------------------


def test_stream_file_is_valid_and_timed(tmp_path, bench):
    from typer.testing import CliRunner

    from calib.cli import app

    traj = load_trajectory(circle_file(tmp_path))
    cfg = replace(bench, tracker_lag_s=0.023)
    out = tmp_path / "s.h5"
    seen = []
    simulate_stream(out, cfg, traj, progress=lambda i, n: seen.append((i, n)))
    assert validate_file(out) == []
    assert CliRunner().invoke(app, ["validate", str(out)]).exit_code == 0
    ds = read_dataset(out)
    st = ds.stream
    F = round(traj.duration_s * traj.sensor_rate_hz)
    G = round(traj.duration_s * traj.tracker_rate_hz)
    assert st["B"].shape == (F, 25, 3) and st["pose"].shape == (G, 6)
    assert ds.n_configs == 0 and ds.background_B.shape[0] == 2
    assert np.allclose(st["t"], LEAD_IN_S + np.arange(F) / traj.sensor_rate_hz)
    assert np.allclose(st["pose_t"], LEAD_IN_S + np.arange(G) / traj.tracker_rate_hz + 0.023)
    # backgrounds before and after the motion, on the same clock
    assert ds.background_t[0].max() < st["t"][0] and ds.background_t[1].min() > st["t"][-1]
    a = ds.attrs
    assert a["source"] == "sim" and a["trajectory_sha256"] == traj.sha256
    assert a["sensor_rate_hz"] == 200.0 and a["tracker_rate_hz"] == 100.0
    assert a["sim_tracker_lag_s"] == 0.023 and a["stream_start_s"] == LEAD_IN_S
    assert seen[-1] == (F, F)
    # the tracker's poses: the trajectory at (pose_t − lag) on the array clock, plus its noise
    truth = stream_truth(traj, st["pose_t"] - 0.023)
    d = st["pose"][:, :3] - truth[:, :3]
    assert np.std(d) == pytest.approx(bench.sim.tracker_noise_m, rel=0.1)
    assert abs(np.mean(d)) < 4 * bench.sim.tracker_noise_m / np.sqrt(d.size)
    # and not at the frame times: with the lag ignored they are off by v·lag
    off = st["pose"][:, :3] - stream_truth(traj, st["pose_t"])[:, :3]
    assert np.sqrt(np.mean(off**2)) > 3 * bench.sim.tracker_noise_m


def test_stream_readings_are_the_plants(tmp_path, bench):
    traj = load_trajectory(circle_file(tmp_path))
    out = simulate_stream(tmp_path / "s.h5", bench, traj)
    st = read_dataset(out).stream
    plant = make_plant(bench)  # the same hidden truth (the bench's seed)
    idx = np.arange(0, st["t"].size, 20)
    pred = np.stack([plant.readings_at(stream_truth(traj, [st["t"][k]]), float(st["t"][k]))[0] for k in idx])
    r = st["B"][idx] - pred
    sigma = bench.sim.effects["sensor_noise"]["sigma_T"]
    total = math.sqrt(sigma**2 + plant.lsb_T**2 / 12)  # noise and the ADC's rounding
    assert np.std(r) == pytest.approx(total, rel=0.1)
    assert abs(np.mean(r)) < 4 * total / np.sqrt(r.size)


def test_ideal_stream_is_exact_to_the_adc(tmp_path):
    bench = write(tmp_path, "adc.toml", f"""extends = "{SIM}"
[sim.effects]
enabled = ["adc"]
""")
    cfg = load_bench(bench)
    traj = load_trajectory(circle_file(tmp_path))
    out = simulate_stream(tmp_path / "i.h5", cfg, traj, ideal=True)
    st = read_dataset(out).stream
    plant = make_plant(cfg)
    pred = plant.readings_at(stream_truth(traj, st["t"]), 0.0)
    err = np.abs(st["B"].astype(np.float64) - pred)
    assert err.max() <= 0.5 * plant.lsb_T * (1 + 1e-6) + 1e-3 * plant.lsb_T  # float32 storage
    assert err.max() > 0.4 * plant.lsb_T  # and the rounding is there


def test_digitize_is_sample_counts(bench):
    cfg = replace(bench, sim=replace(bench.sim, effects=replace(bench.sim.effects,
                                                                enabled=set(bench.sim.effects.enabled) - {"sensor_noise"})))
    plant = make_plant(cfg)
    pose = np.array([0.03, -0.02, 0.065, 0.0, 0.6, 0.8])
    plant.set_magnet_pose_array(pose)
    want = plant.sample_tesla(5.0)[0]
    got, over = digitize(plant, plant.readings_at(pose[None], 5.0), None)
    assert np.array_equal(got[0], want) and not over.any()
    # and at full scale the OVL flag and the clipping are the same
    b = np.full((1, cfg.array.n, 3), 2.0 * plant.full_scale_T)
    B, over = digitize(plant, b, None)
    assert over.all() and np.allclose(B, plant.full_scale_T)


def test_stream_refusals(tmp_path, bench):
    traj = load_trajectory(circle_file(tmp_path))
    out = tmp_path / "s.h5"
    out.write_bytes(b"")
    with pytest.raises(OutputError, match="exists"):
        simulate_stream(out, bench, traj)
    fast = load_trajectory(circle_file(tmp_path, sensor=400.0, name="fast.toml"))
    with pytest.raises(StreamError, match="QMC5883L"):
        simulate_stream(tmp_path / "f.h5", bench, fast)
    with pytest.raises(StreamError, match="simulated bench"):
        simulate_stream(tmp_path / "r.h5", replace(bench, sim=None), traj)


def _lm_errors(path, traj):
    ds = read_dataset(path)
    B = ds.stream["B"].astype(np.float64) - ds.background_mean()
    res = lm.solve(DipoleModel.for_magnet(ds.array, ds.magnet), B, noise_T=2.5e-7)
    truth = stream_truth(traj, ds.stream["t"], ds.attrs["stream_start_s"])
    return ds, res, np.linalg.norm(res.pose[:, :3] - truth[:, :3], axis=1)


def test_interference_acts_only_inside_its_interval(tmp_path):
    # the shipped instrument (path, volume), crossing during 1.5-2.5 s of a 3-s stream
    bench = write(tmp_path, "intf.toml", f"""extends = "{INTERFERENCE}"
[sim.effects.moving_ferromagnetic]
t_start_s = {LEAD_IN_S + 1.0}
t_end_s = {LEAD_IN_S + 2.0}
""")
    traj = load_trajectory(circle_file(tmp_path, duration=3.0, radius=0.04, turns=0.3))
    plain = simulate_stream(tmp_path / "p.h5", load_bench(SIM), traj)
    intf = simulate_stream(tmp_path / "i.h5", load_bench(bench), traj)
    ds, _, err = _lm_errors(intf, traj)
    _, _, err0 = _lm_errors(plain, traj)
    t = ds.stream["t"]
    inside = (t >= LEAD_IN_S + 1.0) & (t <= LEAD_IN_S + 2.0)
    assert list(ds.attrs["interference_interval_s"]) == [LEAD_IN_S + 1.0, LEAD_IN_S + 2.0]
    # the same bench otherwise: identical frames outside the interval
    B0, B1 = read_dataset(plain).stream["B"], ds.stream["B"]
    assert np.array_equal(B0[~inside], B1[~inside])
    assert np.abs(B1[inside] - B0[inside]).max() > 1e-6
    assert np.array_equal(err[~inside], err0[~inside])
    assert err[inside].mean() > 2.0 * err0[inside].mean() and err[inside].mean() > 2e-3
    # each frame inside sees the instrument where it is at that frame's time
    plant = make_plant(load_bench(bench))
    idx = np.flatnonzero(inside)[::10]
    pred = np.stack([plant.readings_at(stream_truth(traj, [t[k]]), float(t[k]))[0] for k in idx])
    r = B1[idx] - pred
    total = math.hypot(plant.effects["sensor_noise"]["sigma_T"], plant.lsb_T / math.sqrt(12))
    assert np.std(r) == pytest.approx(total, rel=0.15)


@pytest.mark.slow
def test_shipped_interference_gives_lm_a_few_mm():
    traj = load_trajectory(TRAJECTORIES_DIR / "interference.toml")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        out = simulate_stream(Path(d) / "i.h5", load_bench(INTERFERENCE), traj)
        ds, _, err = _lm_errors(out, traj)
    t = ds.stream["t"]
    t0, t1 = ds.attrs["interference_interval_s"]
    inside = (t >= t0) & (t <= t1)
    # the middle third of the trajectory
    assert (t0 - LEAD_IN_S, t1 - LEAD_IN_S) == pytest.approx((traj.duration_s / 3, 2 * traj.duration_s / 3))
    assert 2.5e-3 < err[inside].mean() < 5e-3  # the paper's LM: 3.41 mm
    assert err[~inside].mean() < 1.6e-3


# --------------------------------------------------------------------------------------
# the clocks' lag
# --------------------------------------------------------------------------------------


def _smooth_motion(t, rng):
    f = rng.uniform(0.1, 1.5, size=(3, 4))
    ph = rng.uniform(0, 2 * np.pi, size=(3, 4))
    return 0.01 * np.stack([np.sin(2 * np.pi * f[i] * t[:, None] + ph[i]).sum(1) for i in range(3)], 1)


def test_lag_of_a_known_shift():
    rng = np.random.default_rng(4)
    ta = np.arange(0.0, 20.0, 1 / 200)
    tb = np.arange(0.3, 19.7, 1 / 100)
    lag = 0.0173
    pa = _smooth_motion(ta, np.random.default_rng(9)) + rng.normal(scale=3e-4, size=(ta.size, 3))
    pb = _smooth_motion(tb - lag, np.random.default_rng(9)) + rng.normal(scale=1e-4, size=(tb.size, 3))
    e = estimate_lag(ta, pa, tb, pb)
    assert e.ok and e.lag_s == pytest.approx(lag, abs=5e-4)
    assert 0 < e.uncertainty_s < 2e-3 and e.correlation > 0.9
    # the other way round: a behind b
    assert estimate_lag(tb, pb, ta, pa).lag_s == pytest.approx(-lag, abs=5e-4)


def test_lag_refusals():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 10.0, 0.005)
    hold = np.array([0.0, 0.0, 0.1]) + rng.normal(scale=3e-4, size=(t.size, 3))
    e = estimate_lag(t, hold, t, hold + rng.normal(scale=1e-4, size=hold.shape))
    assert not e.ok and math.isnan(e.lag_s) and "no motion" in e.reason
    m = _smooth_motion(t, np.random.default_rng(2))
    far = estimate_lag(t, m, t + 0.8, m, max_lag_s=0.5)  # a lag beyond the search range:
    assert not far.ok  # what peaks inside it is a weak, spurious match
    slow = np.stack([0.02 * np.sin(2 * np.pi * 0.05 * t), 0.01 * t, 0 * t], axis=1)
    edge = estimate_lag(t, slow, t + 0.8, slow, max_lag_s=0.5)
    assert not edge.ok and "edge" in edge.reason
    other = estimate_lag(t, m, t, _smooth_motion(t, np.random.default_rng(3)))
    assert not other.ok and "weakly" in other.reason
    with pytest.raises(ValueError, match="track b"):
        estimate_lag(t, m, t[:3], m[:3])


def test_lag_recovered_from_lm_poses_of_a_simulated_stream(tmp_path, bench):
    # a back-and-forth line (every point passed both ways: the dipole LM's position-dependent
    # bias cannot pass for a time shift) on the realistic bench, tracker 23 ms behind
    traj = load_trajectory(line_file(tmp_path))
    out = simulate_stream(tmp_path / "lag.h5", replace(bench, tracker_lag_s=0.023), traj)
    ds, res, err = _lm_errors(out, traj)
    assert err.mean() > 5e-4  # the LM is biased on this bench: the test is not an ideal one
    e = estimate_lag(ds.stream["t"], res.pose, ds.stream["pose_t"], ds.stream["pose"])
    assert e.ok, e.reason
    assert e.lag_s == pytest.approx(0.023, abs=2e-3)
    # the tracker's poses put on the array's clock with the estimate: the truth at the frames
    on_array = poses_at(ds.stream["t"], ds.stream["pose_t"], ds.stream["pose"], e.lag_s)
    truth = stream_truth(traj, ds.stream["t"])
    ok = np.isfinite(on_array[:, 0])
    assert ok.mean() > 0.99
    d = np.linalg.norm(on_array[ok, :3] - truth[ok, :3], axis=1)
    assert np.sqrt(np.mean(d**2)) < 2.5 * bench.sim.tracker_noise_m
    # and a stream with no lag gives none
    out0 = simulate_stream(tmp_path / "lag0.h5", bench, traj)
    ds0, res0, _ = _lm_errors(out0, traj)
    e0 = estimate_lag(ds0.stream["t"], res0.pose, ds0.stream["pose_t"], ds0.stream["pose"])
    assert abs(e0.lag_s) < 2e-3


def test_bench_tracker_lag_key(tmp_path, bench):
    assert bench.tracker_lag_s == 0.0
    p = write(tmp_path, "lag.toml", f'extends = "{SIM}"\n[tracker]\nlag_s = 0.023\n')
    assert load_bench(p).tracker_lag_s == 0.023
    bad = write(tmp_path, "bad.toml", f'extends = "{SIM}"\n[tracker]\nlag_s = 2.0\n')
    with pytest.raises(ProcedureError, match=r"bad\.toml: tracker\.lag_s: must be in \[-1\.0, 1\.0\]"):
        load_bench(bad)


def test_interference_bench_is_the_default_plus_the_instrument(bench):
    intf = load_bench(INTERFERENCE)
    assert intf.sim.seed == bench.sim.seed  # the same hidden truth
    assert intf.sim.effects.enabled == bench.sim.effects.enabled | {"moving_ferromagnetic"}
    traj = load_trajectory(TRAJECTORIES_DIR / "interference.toml")
    p = intf.sim.effects["moving_ferromagnetic"]
    # the middle third of interference.toml, on the array's clock
    assert (p["t_start_s"], p["t_end_s"]) == pytest.approx(
        (LEAD_IN_S + traj.duration_s / 3, LEAD_IN_S + 2 * traj.duration_s / 3))
    # crossing the array's middle, between the array and the magnet's path
    a, b = np.asarray(p["start_m"]), np.asarray(p["end_m"])
    closest = a + np.clip(-(a @ (b - a)) / ((b - a) @ (b - a)), 0, 1) * (b - a)
    assert np.linalg.norm(closest[:2]) < 1e-9
    assert 0 < a[2] < traj.poses([0.0])[0, 2]
