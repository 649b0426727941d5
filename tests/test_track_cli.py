"""`calib simulate --plan TRAJECTORY.toml`, `calib track` (replay and live) and the
anti-interference stage through the CLI and the library: streams, errors against the
tracker's poses, refusals in one line, sensors an interferer distorts left out."""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.data.dataset import read_dataset
from calib.data.frames import prepare_stream
from calib.track.run import RejectConfig, track_stream
from pirnet.dipole import dipole_field
from pirnet.metrics import position_error

runner = CliRunner()

LINE = """[trajectory]
name = "short-line"
kind = "line"
duration_s = {duration}
sensor_rate_hz = 100.0
tracker_rate_hz = 50.0
ramp_s = 0.5

[trajectory.line]
start_m = [-0.030, -0.020, {z0}]
end_m = [0.030, 0.020, 0.110]
passes = 2

[trajectory.axis]
law = "fixed"
axis = [0.0, 1.0, 0.0]
"""


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    d = tmp_path_factory.mktemp("track")
    traj = d / "short.toml"
    traj.write_text(LINE.format(duration=3.0, z0=0.090))
    out = d / "s.h5"
    r = runner.invoke(app, ["simulate", "--plan", str(traj), "--out", str(out)])
    assert r.exit_code == 0, r.output
    return d, traj, out


def test_simulate_a_trajectory_writes_a_stream_the_tracker_replays(stream, tmp_path):
    d, traj, rec = stream
    ds = read_dataset(str(rec))
    assert ds.stream["B"].shape == (300, 25, 3) and ds.stream["pose"].shape[0] == 150
    sf = prepare_stream(ds)  # the one preparation: background off, σ from the background captures
    assert sf.noise_T is not None and sf.noise_T.shape == (25, 3)
    assert np.allclose(sf.B, ds.stream["B"] - ds.background_mean())
    js, out = tmp_path / "s.json", tmp_path / "t.h5"
    r = runner.invoke(app, ["track", "--replay", str(rec), "--filter", "kalman", "--json", str(js), "--out", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads(js.read_text())
    assert s["schema"] == "pirnet-track-summary/1" and len(s["dataset_sha256"]) == 64
    assert s["processed"] == 300 and s["dropped"]["count"] == 0
    # against the tracker's poses: the dipole LM's millimetre, the filter no worse
    assert 0.05 < s["pos_err_mm"]["raw"]["mean"] < 5.0
    assert s["pos_err_mm"]["filtered"]["mean"] <= 1.05 * s["pos_err_mm"]["raw"]["mean"]
    from calib.config.trajectory import load_trajectory

    path_mm = load_trajectory(traj).path_length_m() * 1e3  # two passes of a 75 mm line
    for kind in ("raw", "filtered"):  # at 10 Hz, the track length is the path's, not the jitter's
        assert abs(s["track"][kind]["track_length_mm"] - path_mm) < 0.1 * path_mm
        assert s["track"][kind]["frechet_mm"] < 5.0
    with h5py.File(out) as f:
        assert f.attrs["schema"] == "pirnet-track/1" and f["pose"].shape == (300, 6)
        assert "pose_gt" in f


@pytest.mark.parametrize("args, words", [
    (["--filter", "kalman"], ["--out, --json or --plot"]),
    (["--rate-hz", "100", "--json", "-"], ["--rate-hz", "--realtime"]),
    (["--method", "resnet", "--json", "-"], ["--method", "lm, physics, loop, lut"]),
    (["--method", "loop", "--json", "-"], ["--model"]),
    (["--bench", "B.toml", "--json", "-"], ["not both"]),
])
def test_track_refuses_in_one_line_before_any_work(stream, args, words):
    _, _, rec = stream
    r = runner.invoke(app, ["track", "--replay", str(rec), *args])
    assert r.exit_code == 2, r.output
    assert all(w in r.output for w in words), r.output
    assert "Traceback" not in r.output and "frame 1/" not in r.output


def test_track_refuses_a_run_of_bursts_without_a_stream(tmp_path):
    run = tmp_path / "bursts.h5"
    plan = tmp_path / "p.toml"
    plan.write_text('[plan]\nname = "two"\nsamples_per_config = 3\n[plan.grid]\nx_m = [0.0, 0.02, 2]\n'
                    'y_m = [0.0, 0.0, 1]\nz_m = [0.09, 0.09, 1]\naxes_per_position = 1\n')
    assert runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(run)]).exit_code == 0
    r = runner.invoke(app, ["track", "--replay", str(run), "--json", "-"])
    assert r.exit_code == 2 and "no /stream to track" in r.output


def test_a_trajectory_outside_the_envelope_is_refused_before_anything_is_written(tmp_path):
    low = tmp_path / "low.toml"
    low.write_text(LINE.format(duration=2.0, z0=0.020))  # below the arm's clearance over the array
    r = runner.invoke(app, ["simulate", "--plan", str(low), "--out", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "low.toml" in r.output and not (tmp_path / "x.h5").exists()


def test_a_live_recording_is_tracked_as_it_came(stream, tmp_path):
    """calib track --bench --plan --record: the simulated bench drives the trajectory while
    the array streams; the recording is kept and tracked at the times its frames came."""
    _, traj, _ = stream
    rec, js = tmp_path / "live.h5", tmp_path / "live.json"
    r = runner.invoke(app, ["track", "--bench", "procedures/bench/sim.toml", "--plan", str(traj), "--record", str(rec),
                            "--json", str(js)])
    assert r.exit_code == 0, r.output
    s = json.loads(js.read_text())
    assert s["realtime"] and s["n_frames"] >= 290 and s["processed"] + s["dropped"]["count"] == s["n_frames"]
    assert s["pos_err_mm"]["raw"]["mean"] < 5.0
    assert read_dataset(str(rec)).stream["B"].shape[0] == s["n_frames"]


def test_sensors_an_interferer_distorts_are_left_out():
    """A soft-magnetic instrument is a local induced dipole: the sensors next to it are far off
    the magnet's model, the rest are not. Leaving them out (and solving again) brings the
    error down many-fold; on clean frames nothing is left out."""
    from calib.config.bench import load_bench
    from calib.localize import Method
    from pirnet.forward import DipoleModel

    cfg = load_bench()
    arr = cfg.array
    rng = np.random.default_rng(4)
    F = 40
    poses = np.column_stack([np.linspace(-0.02, 0.02, F), np.full(F, 0.01), np.full(F, 0.09),
                             np.tile([0.0, 0.0, 1.0], (F, 1))])
    moment = cfg.magnet.nominal_moment_Am2
    sigma = 2.5e-7
    clean = dipole_field(poses, arr.positions, moment) + rng.normal(scale=sigma, size=(F, arr.n, 3))
    near = arr.positions[0] + [0.0, 0.0, 0.015]  # an instrument 15 mm above the corner sensor
    src = np.tile(np.r_[near, 0.0, 0.0, 1.0], (F, 1))
    dirty = clean + dipole_field(src, arr.positions, 3e-4)  # ~20 µT at the nearest sensor
    m = Method("lm", "dipole LM", DipoleModel.for_magnet(arr, cfg.magnet))
    t = np.arange(F) / 100.0
    plain = track_stream(dirty, t, m, noise_T=sigma, center_m=arr.positions.mean(0))
    robust = track_stream(dirty, t, m, noise_T=sigma, center_m=arr.positions.mean(0), reject=RejectConfig())
    e0 = position_error(plain.pose, poses).mean()
    e1 = position_error(robust.pose, poses).mean()
    assert e1 < 0.3 * e0, (e0, e1)
    assert (robust.rejected_sensors >= 1).all()
    calm = track_stream(clean, t, m, noise_T=sigma, center_m=arr.positions.mean(0), reject=RejectConfig())
    assert calm.rejected_sensors.mean() < 0.2
    assert position_error(calm.pose, poses).mean() < 1.2 * position_error(
        track_stream(clean, t, m, noise_T=sigma, center_m=arr.positions.mean(0)).pose, poses).mean()


def test_the_track_step_without_the_command_line(stream, tmp_path):
    """calib.track.run.open_track + TrackRun.run: what calib track does, as a library call —
    the summary scored against the tracker's poses, the filtered track drawn beside the raw
    one, and a method without its material refused by the option's name before any work."""
    from calib.localize import MethodError
    from calib.track.run import open_track

    _, _, rec = stream
    tr = open_track(rec, "lm")
    assert tr.result is None and tr.method.label == "dipole LM"
    tr.run(kalman=True)
    s = tr.summary
    assert s["n_frames"] == 300 and s["dataset"] == str(rec) and len(s["dataset_sha256"]) == 64
    assert tr.pose_gt is not None and tr.pose_gt.shape == (300, 6)
    assert s["track"]["filtered"]["frechet_mm"] is not None
    assert list(tr.figure_poses()) == ["dipole LM", "dipole LM, filtered"]
    assert float(np.nanmedian(position_error(tr.result.pose, tr.pose_gt))) < 2e-3  # m: the dipole LM on a sim stream
    assert not tr.result.untrusted
    with pytest.raises(MethodError, match="--method physics needs --physics"):
        open_track(rec, "physics")
