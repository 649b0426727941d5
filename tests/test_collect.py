"""calib.bench.collect on the simulated bench: a complete run, every fault, resume, a noisy link,
the safety envelope, plan checks on resume, and the `calib collect` command.

Every run uses a small 8-configuration plan (about 0.2-2 s each on the simulated bench).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import stop_collect_at
from typer.testing import CliRunner

import calib.bench.collect as collect_mod
from calib.bench.collect import EXTRA_DATASETS, collect, plan_digest
from calib.bench.connect import SimFaults
from calib.bench.devices.robot.envelope import EnvelopeError
from calib.cli import app
from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.plan import Plan, grid_plan_poses
from calib.data.dataset import DatasetError, read_dataset
from calib.data.frames import prepare_frames
from calib.localize import localize

runner = CliRunner()

GRID = dict(x_m=(-0.04, 0.04, 2), y_m=(-0.04, 0.04, 2), z_m=(0.07, 0.11, 2), axes_per_position=1,
            axis_polar_deg=(30, 150), seed=1)
N_CONFIGS = 8


def small_plan(**kw) -> Plan:
    poses = grid_plan_poses(GRID["x_m"], GRID["y_m"], GRID["z_m"], GRID["axes_per_position"],
                            GRID["axis_polar_deg"], seed=GRID["seed"])
    plan = Plan(name="t", poses=poses, samples_per_config=10, settle_s=0.1,
                background=("before", "after"), background_samples=10)
    return dataclasses.replace(plan, **kw) if kw else plan


@pytest.fixture(scope="module")
def cfg():
    return load_bench()


@pytest.fixture
def benches(monkeypatch):
    """Every bench collect() opens, so tests can look at the devices afterwards."""
    opened = []
    real = collect_mod.open_bench

    def spy(*a, **kw):
        b = real(*a, **kw)
        opened.append(b)
        return b

    monkeypatch.setattr(collect_mod, "open_bench", spy)
    return opened


def read_clean(path) -> object:
    """read_dataset, with any warning (e.g. IncompleteDataWarning) turned into a failure."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return read_dataset(str(path))


def h5_rows(path) -> dict:
    """The complete rows of every dataset of the file, as stored (dtype and bytes)."""
    with h5py.File(path, "r") as f:
        n = int(f.attrs["n_complete"])
        out = {"n": n, "configs": {k: f["configs"][k][:n] for k in f["configs"]}, "background": {}}
        if "background" in f:
            k = int(f["background"].attrs["n_complete"])
            out["background"] = {key: f["background"][key][:k] for key in ("B", "t")}
        out["attrs"] = {k: v for k, v in f.attrs.items()}
    return out


def assert_same_bits(a: np.ndarray, b: np.ndarray, what: str) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape, f"{what}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
    assert a.tobytes() == b.tobytes(), f"{what}: rows differ"


def assert_prefix_unchanged(before: dict, path, n: int, n_bg: int) -> None:
    """The first n configurations and n_bg background captures of ``path`` are bit for bit
    those of the snapshot ``before``."""
    now = h5_rows(path)
    assert set(now["configs"]) == set(before["configs"])
    for k, rows in before["configs"].items():
        assert_same_bits(now["configs"][k][:n], rows[:n], f"/configs/{k}")
    for k in ("B", "t"):
        if n_bg:
            assert_same_bits(now["background"][k][:n_bg], before["background"][k][:n_bg],
                             f"/background/{k}")


def assert_nothing_half_written(path: Path, n: int, n_bg: int) -> None:
    with h5py.File(path, "r") as f:
        assert int(f.attrs["n_complete"]) == n
        for k, d in f["configs"].items():
            assert d.shape[0] == n, f"/configs/{k} has {d.shape[0]} rows, n_complete is {n}"
        if n_bg:
            g = f["background"]
            assert int(g.attrs["n_complete"]) == n_bg
            assert g["B"].shape[0] == g["t"].shape[0] == n_bg
        else:
            assert "background" not in f or f["background"]["B"].shape[0] == 0
        assert "_stream_tmp" not in f
    # no temporary file left beside it
    assert sorted(os.listdir(path.parent)) == [path.name]


def assert_t_monotonic(ds) -> None:
    t = ds.t.ravel()
    assert np.all(np.diff(t) > 0), "t must increase over the whole file"
    # consecutive frames within a burst: one sample period apart
    np.testing.assert_allclose(np.diff(ds.t, axis=1), 0.01, atol=1e-6)
    if ds.background_B is not None and ds.background_B.shape[0] == 2:
        assert ds.background_t[0].max() < t.min()
        assert ds.background_t[1].min() > t.max()


def median_pos_err(path) -> float:
    return float(np.median(localize(read_clean(path)).pos_err_m))


def assert_comparable(err: float, baseline: float) -> None:
    assert abs(err - baseline) <= max(0.5 * baseline, 3e-4), \
        f"median position error {err * 1e3:.3f} mm vs {baseline * 1e3:.3f} mm uninterrupted"


class Snapshots:
    """A progress callback that copies the file after each configuration (what a crash at
    that moment would leave on disk); optionally raises KeyboardInterrupt after one."""

    def __init__(self, src: Path, folder: Path, interrupt_after: int | None = None):
        self.src, self.folder, self.interrupt_after = src, folder, interrupt_after
        folder.mkdir()
        self.calls: list[int] = []

    def __call__(self, done: int, total: int, info: dict) -> None:
        assert total == N_CONFIGS
        assert set(info) >= {"retakes", "saturated"}
        self.calls.append(done)
        shutil.copyfile(self.src, self.folder / f"{done}.h5")
        if self.interrupt_after is not None and done == self.interrupt_after:
            raise KeyboardInterrupt

    def at(self, done: int) -> Path:
        return self.folder / f"{done}.h5"


@pytest.fixture(scope="module")
def baseline(cfg, tmp_path_factory):
    """One uninterrupted run of the small plan."""
    path = tmp_path_factory.mktemp("baseline") / "run.h5"
    plan = small_plan()
    res = collect(cfg, plan, str(path))
    return {"path": path, "plan": plan, "res": res, "err": median_pos_err(path)}


# ------------------------------------------------------------------------------ 1. complete run


def test_uninterrupted_run_is_complete_and_consistent(cfg, baseline):
    res, plan, path = baseline["res"], baseline["plan"], baseline["path"]
    assert res.stopped is None and res.complete
    assert res.n_total == res.n_done == res.n_new == N_CONFIGS
    assert res.retakes == 0 and res.retake_reasons == []
    assert res.link_stats["frames_ok"] >= N_CONFIGS * 2 * plan.samples_per_config
    assert res.link_stats["crc_errors"] == res.link_stats["frames_lost"] == 0

    ds = read_clean(path)
    S, N = plan.samples_per_config, cfg.array.n
    assert ds.B.shape == (N_CONFIGS, S, N, 3)
    assert ds.background_B.shape == (2, plan.background_samples, N, 3)
    assert ds.attrs["source"] == "sim"
    assert ds.attrs["plan"] == "t" and ds.attrs["plan_sha256"] == plan_digest(plan)
    assert ds.attrs["bench"] == cfg.name
    assert ds.attrs["background_before_done"] and ds.attrs["background_after_done"]

    # the plan, in order, exactly
    assert_same_bits(ds.extras["target_pose"], np.asarray(plan.poses, np.float64), "target_pose")
    # the tracked pose: robot repeatability (0.03 mm) + tracker noise + registration
    pos_err = np.linalg.norm(ds.pose[:, :3] - plan.poses[:, :3], axis=1)
    cos = np.clip(np.sum(ds.pose[:, 3:] * plan.poses[:, 3:], axis=1), -1, 1)
    assert pos_err.max() < 1e-3, pos_err
    assert np.degrees(np.arccos(cos)).max() < 1.0
    # pose_std: scatter of the 40 tracker samples of each burst (σ 0.1 mm per sample)
    assert np.all((ds.pose_std[:, :3] > 0.5e-4) & (ds.pose_std[:, :3] < 2e-4)), ds.pose_std
    assert np.all(np.isfinite(ds.B)) and np.all(ds.valid)

    assert_t_monotonic(ds)
    # the readings follow the magnet: the nearest sensor sees a strong field, the background not
    # (the burst means are background subtracted)
    assert np.median(np.linalg.norm(prepare_frames(ds).B, axis=2).max(axis=1)) > 5e-5
    assert np.linalg.norm(ds.background_B[0].mean(0) - ds.background_B[1].mean(0), axis=1).max() < 5e-6

    ov = ds.extras["overflow"]
    assert ov.dtype == bool and ov.shape == (N_CONFIGS, S, N)
    assert int(ov.sum()) == res.saturated_readings
    assert ds.extras["retakes"].tolist() == [0] * N_CONFIGS
    assert ds.extras["lost_frames"].tolist() == [0] * N_CONFIGS
    assert set(ds.extras) == set(EXTRA_DATASETS)
    # the sim plant is realistic: the point-dipole LM is off by about a millimetre
    assert 2e-4 < baseline["err"] < 3e-3


def test_overflow_is_recorded_on_a_saturating_bench(tmp_path):
    # the same bench on the ±2 G range: the nearest sensors saturate at these heights
    text = DEFAULT_BENCH.read_text()
    assert "range_gauss = 8" in text
    bench = tmp_path / "sim-2g.toml"
    bench.write_text(text.replace("range_gauss = 8", "range_gauss = 2"))
    cfg2 = load_bench(bench)
    out = tmp_path / "run.h5"
    res = collect(cfg2, small_plan(), str(out))
    assert res.complete
    ds = read_clean(out)
    ov = ds.extras["overflow"]
    fs = cfg2.array.full_scale_T
    peak = np.abs(ds.B).max(axis=3)  # (C, S, N)
    assert ov.any() and res.saturated_readings == int(ov.sum()) > 0
    assert np.all(peak[ov] >= fs * (1 - 1e-6)), "an OVL reading must sit at full scale"
    assert np.all(peak <= fs * (1 + 1e-6))
    # saturation is a property of the pose, not a reason to retake
    assert res.retakes == 0 and ds.extras["retakes"].sum() == 0


# ------------------------------------------------------------------------------ 2. faults, resume

FAULTS = [
    # (fault, expected configurations in the file, expected 'before' captures, words of stopped)
    pytest.param(dict(protective_stop_at_move=0), 0, 0, ("protective stop",), id="pstop-park"),
    pytest.param(dict(protective_stop_at_move=4), 3, 1, ("protective stop", "move 4"), id="pstop-4"),
    pytest.param(dict(protective_stop_at_move=N_CONFIGS + 1), N_CONFIGS, 1, ("protective stop",),
                 id="pstop-after-park"),
    pytest.param(dict(connection_lost_at_move=3), 2, 1, ("connection",), id="connection-lost"),
    # 20 tracker samples before and after each burst: sample 100 is in config 2's second window
    pytest.param(dict(tracker_lose_after_samples=100), 2, 1, ("tracker", "lost"), id="tracker-lost"),
    pytest.param(dict(tracker_lose_after_samples=0), 0, 1, ("tracker", "lost"), id="tracker-lost-0"),
    # the emulator runs ahead of the reader, so how far a 150-frame link gets varies; a full
    # run reads more than 200 frames, so it always stops early
    pytest.param(dict(link_vanish_after_frames=150), None, None, ("vanished",), id="link-vanish"),
]


@pytest.mark.parametrize("fault, n_expected, n_bg_expected, words", FAULTS)
def test_fault_stops_cleanly_and_resume_completes(cfg, baseline, benches, tmp_path, fault,
                                                  n_expected, n_bg_expected, words):
    plan = small_plan()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    path = run_dir / "run.h5"
    snaps = Snapshots(path, tmp_path / "snap")

    res = collect(cfg, plan, str(path), faults=SimFaults(**fault), progress=snaps)

    assert res.stopped is not None and not res.complete
    for w in words:
        assert w in res.stopped, res.stopped
    assert "\n" not in res.stopped
    n = res.n_done
    if n_expected is not None:
        assert n == n_expected
    assert n < N_CONFIGS or fault == dict(protective_stop_at_move=N_CONFIGS + 1)
    assert res.n_new == n and snaps.calls == list(range(1, n + 1))
    assert benches[-1].robot.stops >= 1, "the arm must be stopped on a fault"

    with h5py.File(path, "r") as f:
        n_bg = int(f["background"].attrs["n_complete"]) if "background" in f else 0
        assert not f.attrs.get("background_after_done", False)
    if n_bg_expected is not None:
        assert n_bg == n_bg_expected
    if n:  # configurations are only taken after the 'before' capture
        assert n_bg == 1
    assert_nothing_half_written(path, n, n_bg)

    ds = read_clean(path)
    assert ds.n_configs == n
    assert_same_bits(ds.extras["target_pose"], plan.poses[:n].astype(np.float64), "target_pose")
    if n:
        # the file holds exactly what it held after configuration n, bit for bit, and that
        # on-disk copy was itself a valid dataset
        snap = snaps.at(n)
        assert read_clean(snap).n_configs == n
        before = h5_rows(snap)
        assert before["n"] == n
        assert_prefix_unchanged(before, path, n, n_bg)
    else:
        before = h5_rows(path)

    # resume without faults: the rest of the plan, nothing collected before is touched
    res2 = collect(cfg, plan, str(path), resume=True)
    assert res2.stopped is None and res2.complete, res2.stopped
    assert res2.n_done == N_CONFIGS and res2.n_new == N_CONFIGS - n
    assert_nothing_half_written(path, N_CONFIGS, 2)
    ds2 = read_clean(path)
    assert ds2.n_configs == N_CONFIGS
    assert_same_bits(ds2.extras["target_pose"], plan.poses.astype(np.float64), "target_pose")
    assert ds2.background_B.shape[0] == 2
    assert ds2.attrs["background_before_done"] and ds2.attrs["background_after_done"]
    assert_prefix_unchanged(before, path, n, n_bg)
    assert_t_monotonic(ds2)
    pos_err = np.linalg.norm(ds2.pose[:, :3] - plan.poses[:, :3], axis=1)
    assert pos_err.max() < 1e-3
    assert_comparable(median_pos_err(path), baseline["err"])


def test_ctrl_c_stops_cleanly_and_resume_completes(cfg, baseline, benches, tmp_path):
    plan = small_plan()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    path = run_dir / "run.h5"
    snaps = Snapshots(path, tmp_path / "snap", interrupt_after=3)

    res = collect(cfg, plan, str(path), progress=snaps)  # KeyboardInterrupt must not escape

    assert res.stopped is not None and "Ctrl-C" in res.stopped
    assert not res.complete and res.n_done == res.n_new == 3
    assert benches[-1].robot.stops >= 1
    assert_nothing_half_written(path, 3, 1)
    before = h5_rows(snaps.at(3))
    assert_prefix_unchanged(before, path, 3, 1)
    assert read_clean(path).n_configs == 3

    res2 = collect(cfg, plan, str(path), resume=True)
    assert res2.complete and res2.n_new == N_CONFIGS - 3
    ds = read_clean(path)
    assert_same_bits(ds.extras["target_pose"], plan.poses.astype(np.float64), "target_pose")
    assert ds.background_B.shape[0] == 2
    assert_prefix_unchanged(before, path, 3, 1)
    assert_t_monotonic(ds)
    assert_comparable(median_pos_err(path), baseline["err"])


def test_resume_twice_after_two_faults(cfg, tmp_path):
    """A run interrupted twice still ends with the whole plan once, in order."""
    plan = small_plan()
    path = tmp_path / "run.h5"
    r1 = collect(cfg, plan, str(path), faults=SimFaults(protective_stop_at_move=3))
    assert r1.n_done == 2
    # on resume the park move is skipped (before is done): move 0 is configuration 2
    r2 = collect(cfg, plan, str(path), resume=True, faults=SimFaults(connection_lost_at_move=3))
    assert r2.stopped and "connection" in r2.stopped and r2.n_done == 5 and r2.n_new == 3
    r3 = collect(cfg, plan, str(path), resume=True)
    assert r3.complete and r3.n_new == 3
    ds = read_clean(path)
    assert_same_bits(ds.extras["target_pose"], plan.poses.astype(np.float64), "target_pose")
    assert ds.background_B.shape[0] == 2
    assert_t_monotonic(ds)


# ------------------------------------------------------------------------------ 3. noisy link

NOISY = dict(link_corrupt_prob=0.05, link_garbage_prob=0.05, link_duplicate_prob=0.05,
             link_drop_prob=0.02)


def test_corrupted_serial_stream(cfg, baseline, tmp_path):
    path = tmp_path / "run.h5"
    res = collect(cfg, small_plan(), str(path), faults=SimFaults(**NOISY))
    assert res.complete, res.stopped
    ls = res.link_stats
    assert ls["crc_errors"] > 0 and ls["header_errors"] > 0
    assert ls["duplicates"] > 0 and ls["frames_lost"] > 0 and ls["bytes_discarded"] > 0

    ds = read_clean(path)
    fs = cfg.array.full_scale_T
    assert np.all(np.isfinite(ds.B)) and np.abs(ds.B).max() <= fs * (1 + 1e-6)
    assert np.all(np.isfinite(ds.background_B)) and np.abs(ds.background_B).max() <= fs * (1 + 1e-6)
    lost, retakes = ds.extras["lost_frames"], ds.extras["retakes"]
    assert np.all(lost >= 0) and np.all(lost <= cfg.collect.max_lost_frames)
    assert np.all(retakes >= 0) and np.all(retakes <= cfg.collect.max_retakes)
    assert int(retakes.sum()) == res.retakes == len(res.retake_reasons)
    assert int(lost.sum()) == res.frames_lost <= ls["frames_lost"]
    # a dropped, corrupted or swallowed frame is a gap in the samples' times, never a bad value
    steps = np.round(np.diff(ds.t, axis=1) / 0.01).astype(int)
    assert np.all(steps >= 1) and np.array_equal(steps.sum(axis=1) - (ds.n_samples - 1), lost)
    assert np.all(np.diff(ds.t.ravel()) > 0)
    assert_comparable(median_pos_err(path), baseline["err"])


def test_bursts_with_too_many_lost_frames_are_retaken(cfg, tmp_path):
    strict = dataclasses.replace(cfg, collect=dataclasses.replace(cfg.collect, max_lost_frames=0,
                                                                  max_retakes=20))
    path = tmp_path / "run.h5"
    res = collect(strict, small_plan(), str(path), faults=SimFaults(link_drop_prob=0.1))
    assert res.complete, res.stopped
    ds = read_clean(path)
    assert ds.extras["lost_frames"].tolist() == [0] * N_CONFIGS
    assert res.retakes > 0 and int(ds.extras["retakes"].sum()) == res.retakes
    assert len(res.retake_reasons) == res.retakes
    assert all("frames lost" in r for r in res.retake_reasons), res.retake_reasons
    # no gap inside any accepted burst
    np.testing.assert_allclose(np.diff(ds.t, axis=1), 0.01, atol=1e-6)


def test_too_many_retakes_stop_the_run_and_resume_completes(cfg, tmp_path):
    strict = dataclasses.replace(cfg, collect=dataclasses.replace(cfg.collect, max_lost_frames=0,
                                                                  max_retakes=0))
    path = tmp_path / "run.h5"
    plan = small_plan()
    res = collect(strict, plan, str(path), faults=SimFaults(link_drop_prob=0.5))
    assert res.stopped is not None and "rejected" in res.stopped and not res.complete
    assert res.n_done < N_CONFIGS
    assert read_clean(path).n_configs == res.n_done
    res2 = collect(cfg, plan, str(path), resume=True)
    assert res2.complete and read_clean(path).n_configs == N_CONFIGS


# ------------------------------------------------------------------------------ 4. envelope


def test_plan_below_clearance_is_refused_before_anything_happens(cfg, tmp_path, monkeypatch):
    def no_bench(*a, **kw):
        raise AssertionError("the bench must not be connected for a refused plan")

    monkeypatch.setattr(collect_mod, "open_bench", no_bench)
    poses = small_plan().poses.copy()
    poses[5, 2] = 0.03
    plan = small_plan(poses=poses)
    out = tmp_path / "run.h5"
    with pytest.raises(EnvelopeError) as ei:
        collect(cfg, plan, str(out))
    e = ei.value
    assert {v.index for v in e.violations} == {5}
    assert "#5" in str(e) and "1 of 8 targets" in str(e)
    assert not any(f"#{i} " in str(e) for i in (0, 1, 2, 3, 4, 6, 7))
    assert os.listdir(tmp_path) == []  # no file, no temporary file


def test_envelope_is_checked_on_resume_too(cfg, tmp_path, monkeypatch):
    plan = small_plan()
    out = tmp_path / "run.h5"
    collect(cfg, plan, str(out), faults=SimFaults(protective_stop_at_move=3))
    before = h5_rows(out)
    poses = plan.poses.copy()
    poses[5, 2] = 0.03
    monkeypatch.setattr(collect_mod, "open_bench", lambda *a, **k: pytest.fail("connected"))
    with pytest.raises(EnvelopeError):
        collect(cfg, small_plan(poses=poses), str(out), resume=True)
    assert_prefix_unchanged(before, out, 2, 1)
    assert h5_rows(out)["attrs"]["plan_sha256"] == before["attrs"]["plan_sha256"]


# ------------------------------------------------------------------------------ 5. resume checks


def test_resume_with_another_plan_is_refused(cfg, tmp_path, monkeypatch):
    plan = small_plan()
    out = tmp_path / "run.h5"
    r = collect(cfg, plan, str(out), faults=SimFaults(protective_stop_at_move=4))
    assert r.n_done == 3
    before = h5_rows(out)
    monkeypatch.setattr(collect_mod, "open_bench", lambda *a, **k: pytest.fail("connected"))
    others = [
        small_plan(name="other", poses=grid_plan_poses(GRID["x_m"], GRID["y_m"], GRID["z_m"], 1,
                                                       GRID["axis_polar_deg"], seed=2)),
        small_plan(settle_s=0.2),  # same poses, other burst settings
    ]
    for other in others:
        with pytest.raises(DatasetError) as ei:
            collect(cfg, other, str(out), resume=True)
        assert "plan_sha256" in str(ei.value) and str(out) in str(ei.value)
        assert "\n" not in str(ei.value)
        # the refused resume changed nothing, not even the plan recorded in the file
        after = h5_rows(out)
        assert after["n"] == 3
        assert after["attrs"]["plan_sha256"] == plan_digest(plan)
        assert after["attrs"]["plan"] == "t"
        assert_prefix_unchanged(before, out, 3, 1)
    assert sorted(os.listdir(tmp_path)) == ["run.h5"]


def test_new_run_on_existing_file_is_refused_and_overwrite_replaces_it(cfg, tmp_path):
    plan = small_plan()
    out = tmp_path / "run.h5"
    collect(cfg, plan, str(out), faults=SimFaults(protective_stop_at_move=3))
    with pytest.raises(DatasetError, match="exists"):
        collect(cfg, plan, str(out))
    assert read_clean(out).n_configs == 2
    res = collect(cfg, plan, str(out), overwrite=True)
    assert res.complete and res.n_new == N_CONFIGS and read_clean(out).n_configs == N_CONFIGS


def test_resuming_a_complete_file_writes_nothing(cfg, baseline, benches, tmp_path):
    path = tmp_path / "run.h5"
    shutil.copyfile(baseline["path"], path)
    before = h5_rows(path)
    res = collect(cfg, baseline["plan"], str(path), resume=True)
    assert res.complete and res.stopped is None
    assert res.n_done == N_CONFIGS and res.n_new == 0 and res.retakes == 0
    after = h5_rows(path)
    assert after["n"] == N_CONFIGS
    assert_prefix_unchanged(before, path, N_CONFIGS, 2)
    assert after["background"]["B"].shape[0] == 2
    for b in benches:  # if a bench was connected at all, the arm never moved
        assert b.robot is None or b.robot.n_moves == 0


# ------------------------------------------------------------------------------ 6. CLI


def write_plan_toml(path: Path, *, poses=None) -> Path:
    """The small plan as a plan file (its [plan.grid]), or the given poses as plan.poses_m."""
    g = GRID
    head = ('[plan]\nname = "t"\nsamples_per_config = 10\nsettle_s = 0.1\n'
            'background = ["before", "after"]\nbackground_samples = 10\n')
    if poses is None:
        tail = (f"[plan.grid]\nx_m = {list(g['x_m'])}\ny_m = {list(g['y_m'])}\nz_m = {list(g['z_m'])}\n"
                f"axes_per_position = {g['axes_per_position']}\n"
                f"axis_polar_deg = {[float(a) for a in g['axis_polar_deg']]}\nseed = {g['seed']}\n")
    else:
        tail = "poses_m = [" + ", ".join(repr([float(x) for x in p]) for p in poses) + "]\n"
    path.write_text(head + tail)
    return path


def cli(*args):
    return runner.invoke(app, ["collect", "--bench", str(DEFAULT_BENCH), *map(str, args)])


def one_line(output: str) -> str:
    lines = [ln for ln in output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, output
    assert "Traceback" not in output
    return lines[0]


def error_line(output: str) -> str:
    """The one 'error:' line of a refusal that comes after the run's header and progress bar."""
    errors = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in output, output
    return errors[0]


def test_cli_plan_file_matches_the_python_plan(tmp_path):
    from calib.config.plan import load_plan

    p = load_plan(write_plan_toml(tmp_path / "plan.toml"))
    assert plan_digest(p) == plan_digest(small_plan())


def test_cli_collect_refuses_an_existing_file(tmp_path):
    plan = write_plan_toml(tmp_path / "plan.toml")
    out = tmp_path / "run.h5"
    res = cli("--plan", plan, "--out", out)
    assert res.exit_code == 0, res.output
    assert read_clean(out).n_configs == N_CONFIGS
    stamp = (out.stat().st_mtime_ns, out.read_bytes())

    res = cli("--plan", plan, "--out", out)
    assert res.exit_code == 2, res.output
    line = one_line(res.output)
    assert str(out) in line and "--resume" in line and "--overwrite" in line
    assert (out.stat().st_mtime_ns, out.read_bytes()) == stamp

    res = cli("--plan", plan, "--out", out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert read_clean(out).n_configs == N_CONFIGS


def test_cli_collect_on_a_file_it_did_not_write_offers_only_overwrite(tmp_path):
    """A file calib collect did not write (a simulated run, not HDF5 at all) cannot be
    resumed: the refusal says so and offers --overwrite alone."""
    plan = write_plan_toml(tmp_path / "plan.toml")
    sim = tmp_path / "sim.h5"
    with h5py.File(sim, "w") as f:
        f.attrs["schema"] = "pirnet-dataset/1"  # an HDF5 file without the run's plan hash
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    for out in (sim, text):
        stamp = out.read_bytes()
        res = cli("--plan", plan, "--out", out)
        assert res.exit_code == 2, res.output
        line = one_line(res.output)
        assert f"{out}: file exists; pass --overwrite" in line and "calib collect did not write it" in line
        assert "--resume" not in line
        assert out.read_bytes() == stamp


def test_cli_fault_exits_3_with_a_resume_hint_then_resume_completes(tmp_path, monkeypatch):
    plan = write_plan_toml(tmp_path / "plan.toml")
    out = tmp_path / "run.h5"
    real = collect_mod.collect

    def faulty(*a, **kw):
        return real(*a, faults=SimFaults(protective_stop_at_move=4), **kw)

    monkeypatch.setattr(collect_mod, "collect", faulty)
    res = cli("--plan", plan, "--out", out)
    assert res.exit_code == 3, res.output
    assert "protective stop" in res.output and "--resume" in res.output
    assert "Traceback" not in res.output
    assert read_clean(out).n_configs == 3

    monkeypatch.setattr(collect_mod, "collect", real)
    res = cli("--plan", plan, "--out", out, "--resume")
    assert res.exit_code == 0, res.output
    assert "8/8" in res.output
    assert read_clean(out).n_configs == N_CONFIGS


def test_cli_ctrl_c_exits_130(tmp_path, monkeypatch):
    plan = write_plan_toml(tmp_path / "plan.toml")
    out = tmp_path / "run.h5"
    stop_collect_at(monkeypatch, 3)
    res = cli("--plan", plan, "--out", out)
    assert res.exit_code == 130, res.output
    assert "--resume" in res.output
    assert read_clean(out).n_configs == 3


def test_cli_refuses_a_plan_outside_the_envelope(tmp_path):
    poses = small_plan().poses.copy()
    poses[5, 2] = 0.03
    plan = write_plan_toml(tmp_path / "bad.toml", poses=poses)
    out = tmp_path / "out" / "run.h5"
    res = cli("--plan", plan, "--out", out)
    assert res.exit_code == 2, res.output
    line = error_line(res.output)
    assert "#5" in line and "bad.toml" in line and "envelope" in line
    assert not out.exists()


def test_cli_refuses_to_resume_with_another_plan(tmp_path):
    plan = write_plan_toml(tmp_path / "plan.toml")
    out = tmp_path / "run.h5"
    assert cli("--plan", plan, "--out", out).exit_code == 0
    poses = small_plan().poses.copy()
    poses[0, :2] += 0.01
    other = write_plan_toml(tmp_path / "other.toml", poses=poses)
    res = cli("--plan", other, "--out", out, "--resume")
    assert res.exit_code == 2, res.output
    assert "plan_sha256" in error_line(res.output)
    assert read_clean(out).attrs["plan_sha256"] == plan_digest(small_plan())


def test_cli_resume_takes_the_plan_from_the_file_and_refuses_what_it_cannot_resume(tmp_path, monkeypatch):
    """--resume without --plan continues with the run's own plan; --resume --overwrite, a
    missing file and a file calib simulate wrote are refused in one line, nothing touched."""
    plan = write_plan_toml(tmp_path / "plan.toml")
    out = tmp_path / "run.h5"
    real = collect_mod.collect
    monkeypatch.setattr(collect_mod, "collect",
                        lambda *a, **kw: real(*a, faults=SimFaults(protective_stop_at_move=4), **kw))
    assert cli("--plan", plan, "--out", out).exit_code == 3
    monkeypatch.setattr(collect_mod, "collect", real)
    stamp = out.read_bytes()

    res = cli("--out", out, "--resume", "--overwrite")
    assert res.exit_code == 2 and "give one of them" in one_line(res.output) and out.read_bytes() == stamp
    res = cli("--out", tmp_path / "typo.h5", "--resume")
    assert res.exit_code == 2 and "no such file to resume" in one_line(res.output)
    assert not (tmp_path / "typo.h5").exists()

    res = runner.invoke(app, ["validate", str(out)])  # a partial run is valid, and says how far it got
    assert res.exit_code == 0 and "incomplete: 3/8 configurations" in " ".join(res.output.split())

    res = cli("--out", out, "--resume")  # no --plan: the file's own
    assert res.exit_code == 0, res.output
    assert f"resuming with the run's own plan: {plan}" in " ".join(res.output.split())
    assert read_clean(out).n_configs == N_CONFIGS
    res = runner.invoke(app, ["validate", str(out)])
    assert res.exit_code == 0 and "incomplete" not in res.output

    sim = tmp_path / "sim.h5"
    assert runner.invoke(app, ["simulate", "--out", str(sim), "--plan", str(plan)]).exit_code == 0
    stamp = sim.read_bytes()
    res = cli("--out", sim, "--resume", "--plan", plan)
    assert res.exit_code == 2 and "not a collection run" in one_line(res.output) and sim.read_bytes() == stamp
