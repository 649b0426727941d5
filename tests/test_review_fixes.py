"""Issue 26, the review's leftovers: the output lock held by the kernel, the view of a resumed
collection, the view's burst mean under the saturation rule, the park pose against the
envelope, the view and rollback as library calls, the HDF5 signature where the format puts it
— each asserting the exit code, the message and what is on disk afterwards."""

import pytest
from typer.testing import CliRunner

from calib.cli import app

runner = CliRunner()


def _text(res) -> str:
    return " ".join(res.output.split())


def test_simulate_refuses_a_stream_beyond_the_sensor_rate_before_making_a_folder(tmp_path):
    """A trajectory the simulated bench cannot record (a StreamError) is an input: one line,
    exit 2, said before --out's folder is made (nothing made, nothing to take back)."""
    fast = tmp_path / "fast.toml"
    fast.write_text("""[trajectory]
kind = "circle"
duration_s = 1.0
sensor_rate_hz = 400.0
ramp_s = 0.2
[trajectory.circle]
centre_m = [0.0, 0.0, 0.10]
radius_m = 0.03
turns = 0.5
[trajectory.axis]
law = "tangent"
""")
    res = runner.invoke(app, ["simulate", "--plan", str(fast), "--out", str(tmp_path / "new" / "s.h5")])
    assert res.exit_code == 2, res.output
    assert "trajectory.sensor_rate_hz: 400 Hz is beyond the QMC5883L" in _text(res)
    assert "made the folder" not in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fast.toml"]


# ------------------------------------------------------------------ the output lock is the kernel's
def test_a_lock_whose_pid_runs_but_holds_nothing_is_taken_over(tmp_path):
    """The lock is flock's, not the pid's: a lock file left by a killed writer whose pid now
    belongs to another running process is taken over, with a note; the run is whole and
    nothing is left beside it."""
    import subprocess
    import sys

    from test_reliability import _plan

    from calib.data.files import lock_path

    plan = _plan(tmp_path, "p.toml")
    out = tmp_path / "s.h5"
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])  # its number reused
    try:
        lock_path(out).write_text(f"{other.pid} calib simulate\n2026-01-01 00:00:00\n")
        res = runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(out)])
        assert res.exit_code == 0, res.output
        assert (f"note: --out {out}: took over the lock of process {other.pid} (calib simulate), which no longer "
                "holds it") in _text(res)
    finally:
        other.kill()
        other.wait()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml", "s.h5"]


def test_a_command_holds_the_kernels_lock_on_its_output_while_it_runs(tmp_path):
    """Inside a command the lock file is flocked (another process cannot take it) and names
    this process; at the end the file is gone and the lock free."""
    import os
    import subprocess
    import sys

    from calib.data.files import command_scope, lock_path, own_output

    out = tmp_path / "x.h5"
    probe = ("import fcntl, os, sys\n"
             "fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)\n"
             "try:\n    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n    print('held')\n"
             "else:\n    print('free')\n")

    def other_sees() -> str:
        return subprocess.run([sys.executable, "-c", probe, str(lock_path(out))], capture_output=True, text=True,
                              check=True).stdout.strip()

    with command_scope("calib simulate"):
        own_output(out, "--out x.h5")
        assert lock_path(out).read_text().startswith(f"{os.getpid()} calib simulate\n")
        assert other_sees() == "held"
    assert not lock_path(out).exists()
    assert other_sees() == "free"


def test_without_fcntl_the_lock_files_pid_is_the_rule(tmp_path):
    """Where fcntl cannot be imported, calib.data.files still imports and locks by the pid
    rule: the lock made, a live writer's lock refused, a dead one's taken over, released."""
    import subprocess
    import sys

    code = r"""
import os, subprocess, sys
sys.modules["fcntl"] = None  # as on a system without it: import fcntl raises ImportError
from pathlib import Path
import calib.data.files as files
import calib.data.ownership as ownership
assert ownership.fcntl is None
out = Path(sys.argv[1]) / "x.h5"
lock = files.lock_path(out)
notes = []
with files.command_scope("calib one", note=notes.append):
    files.own_output(out, "--out x.h5")
    assert lock.read_text().startswith(f"{os.getpid()} calib one\n")
assert not lock.exists()
live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
lock.write_text(f"{live.pid} calib two\n")
try:
    with files.command_scope("calib three"):
        files.own_output(out, "--out x.h5")
    raise SystemExit("not refused")
except files.OutputBusy as e:
    assert f"being written by process {live.pid} (calib two)" in str(e), e
live.kill(); live.wait()
with files.command_scope("calib four", note=notes.append):
    files.own_output(out, "--out x.h5")
assert notes == [f"--out x.h5: took over the lock of process {live.pid} (calib two), which is no longer running; "
                 "what it left is checked as usual"], notes
assert not lock.exists()
print("ok")
"""
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


# ------------------------------------------------------------------ the view's burst mean: the file's rule
def test_the_collect_views_burst_mean_leaves_out_saturated_readings_as_the_file_is_read():
    """A burst with readings at full scale (no OVL flag) and one flagged overflowed: the mean
    the page gets is the mean a file's burst is read with (calib.data.frames: those readings
    left out), and those sensors are marked saturated."""
    import numpy as np

    from calib.data.frames import SATURATION_MARGIN, burst_means, saturated_readings
    from calib.view.broadcast import Broadcaster
    from calib.view.feeds import CollectFeed
    from pirnet.geometry import SensorArray

    fs = 8e-4
    grid = SensorArray.grid(5, 5, 0.04, full_scale_T=fs)
    rng = np.random.default_rng(3)
    burst = rng.normal(20e-6, 1e-6, size=(5, grid.n, 3))
    burst[1, 0, 2] = fs  # clipped at full scale, the chip did not say so
    burst[3, 4, 0] = SATURATION_MARGIN * fs
    ovl = np.zeros((5, grid.n), bool)
    ovl[2, 7] = True  # flagged: all three axes of that reading left out
    bg = rng.normal(0.0, 1e-6, size=(grid.n, 3))
    b = Broadcaster()
    seen = []
    b.publish = seen.append
    feed = CollectFeed(b, grid)
    feed(1, 8, {"retakes": 0, "burst_T": burst, "overflow": ovl, "background_T": bg})
    assert feed.errors == 0, feed.last_error
    frame = next(m for m in seen if m["type"] == "frame")
    valid = np.isfinite(burst)[None] & ~saturated_readings(burst[None], fs, ovl[None])
    want, _ = burst_means(burst[None] - bg, valid)
    got = np.array([s["B_T"] for s in frame["sensors"]])
    assert np.allclose(got, grid.to_array_frame(want[0]), rtol=0, atol=1e-12)
    assert abs(got[0, 2]) < 100e-6  # not pulled towards the full scale
    states = [s["state"] for s in frame["sensors"]]
    assert [i for i, st in enumerate(states) if st == "saturated"] == [0, 4, 7]


# ------------------------------------------------------------------ collect --view --resume
def test_collect_view_of_a_resumed_run_counts_the_configurations_on_disk_as_done(tmp_path, monkeypatch):
    """A run stopped at 3 of 8, resumed with --view: the page starts at configuration 4 of 8,
    and the time left is at this session's pace (its own configurations only)."""
    import pytest
    from helpers import stop_collect_at
    from test_view import PLAN, _spy_sessions

    from calib.config.bench import DEFAULT_BENCH
    from calib.data.dataset import read_dataset

    plan, out = tmp_path / "plan.toml", tmp_path / "run.h5"
    plan.write_text(PLAN)
    real = stop_collect_at(monkeypatch, 3)
    argv = ["collect", "--bench", str(DEFAULT_BENCH), "--plan", str(plan), "--out", str(out)]
    assert runner.invoke(app, argv).exit_code == 130
    monkeypatch.setattr("calib.bench.collect.collect", real)
    sessions = _spy_sessions(monkeypatch)
    r = runner.invoke(app, [*argv, "--resume", "--view", "--view-port", "0"])
    assert r.exit_code == 0, r.output
    assert read_dataset(str(out)).n_configs == 8
    progress = sessions[0].received("progress")
    first = progress[0]
    assert (first["done"], first["config"], first["n_configs"], first["time_left_s"]) == (3, 4, 8, None)
    later = [p for p in progress if 3 < p["done"] < 8]
    assert later
    for p in later:  # (8 − done) at the pace of the done − 3 this session collected
        assert p["time_left_s"] == pytest.approx((8 - p["done"]) * p["elapsed_s"] / (p["done"] - 3))
    assert sessions[0].received("end")[-1]["shown"] == 5


# ------------------------------------------------------------------ the view as library calls
def test_start_and_finish_view_as_library_calls():
    """start_view serves the setup and says where; finish_view tells the pages how the work
    ended, shuts the server down and says what the pages got; stopped_by says why."""
    import urllib.request

    from calib.view.messages import setup_message
    from calib.view.session import finish_view, start_view, stopped_by
    from pirnet.geometry import SensorArray

    said: list[str] = []
    setup = setup_message(SensorArray.grid(2, 2, 0.04), source="a test", kind="collect", n_configs=4)
    session = start_view(setup, host=None, port=0, say=said.append)
    assert said == [f"view: {session.url} (this machine only; the page only watches)"]
    with urllib.request.urlopen(session.url, timeout=5) as page:
        assert page.status == 200
    published = []
    session.broadcaster.publish = published.append
    finish_view(session, stopped=stopped_by(KeyboardInterrupt()), say=said.append)
    assert published[-1]["type"] == "end" and published[-1]["state"] == "stopped"
    assert published[-1]["reason"] == "interrupted (Ctrl-C)"
    assert said[-1].startswith("view: ") and "frames sent to" in said[-1]
    assert stopped_by(ValueError("bad\nthing")) == "failed: bad thing"
    try:
        urllib.request.urlopen(session.url, timeout=2)
        raise AssertionError("the server still answers")
    except OSError:
        pass
    finish_view(None, stopped="x", say=said.append)  # no view: nothing said
    assert len(said) == 2


# ------------------------------------------------------------------ the park pose against the envelope
@pytest.mark.parametrize("command", ["simulate", "collect"])
def test_a_park_pose_outside_the_envelope_is_refused_before_any_work(tmp_path, command):
    """The bench's park pose (where the magnet waits for the background captures) is checked
    against the safety envelope with the plan, by calib simulate as by calib collect: one line
    naming the bench file's park_pose_m, exit 2, no folder made, nothing written."""
    from test_reliability import _plan

    from calib.config.bench import DEFAULT_BENCH

    plan = _plan(tmp_path, "p.toml")
    bench = tmp_path / "parked-high.toml"
    bench.write_text(f'extends = "{DEFAULT_BENCH}"\n\n[robot]\npark_pose_m = [0.0, 0.0, 0.9, 1.0, 0.0, 0.0]\n')
    res = runner.invoke(app, [command, "--bench", str(bench), "--plan", str(plan),
                              "--out", str(tmp_path / "new" / "run.h5")])
    assert res.exit_code == 2, res.output
    text = _text(res)
    assert f"{bench}: park_pose_m refused:" in text and "safety envelope" in text
    assert text.startswith("error:") and len(res.output.strip().splitlines()) <= 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml", "parked-high.toml"]


# ------------------------------------------------------------------ the rollback and the whole-run rule as library calls
def test_prepare_outputs_records_the_folders_it_makes_and_take_back_folders_removes_the_empty_ones(tmp_path):
    from calib.data.files import prepare_outputs
    from calib.data.ownership import command_scope, take_back_folders

    (tmp_path / "old").mkdir()
    outs = [(tmp_path / "a" / "b" / "x.json", "--json"), (tmp_path / "old" / "c" / "y.h5", "--out"),
            (tmp_path / "kept" / "z.png", "--plot")]
    with command_scope("calib test") as scope:
        made = prepare_outputs(outs)
        assert made == [tmp_path / "a" / "b", tmp_path / "old" / "c", tmp_path / "kept"]
        (tmp_path / "kept" / "z.png").write_bytes(b"written")  # one output got written
        removed = take_back_folders(scope)
    assert sorted(removed) == sorted([tmp_path / "a" / "b", tmp_path / "a", tmp_path / "old" / "c"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept", "old"]  # a folder there before is kept
    assert (tmp_path / "kept" / "z.png").read_bytes() == b"written" and not any((tmp_path / "old").iterdir())
    assert scope.made_folders == []


def test_require_all_complete_refuses_or_makes_the_note_a_caveat_of_the_command(tmp_path):
    import shutil

    import h5py
    from test_reliability import _plan

    from calib.data.completeness import IncompleteRunError, require_all_complete
    from calib.data.files import json_text
    from calib.data.ownership import command_scope

    plan, run = _plan(tmp_path, "p.toml"), tmp_path / "run.h5"
    assert runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(run)]).exit_code == 0
    half = tmp_path / "half.h5"
    shutil.copy(run, half)
    with h5py.File(half, "a") as f:
        f.attrs["n_planned"], f.attrs["n_complete"] = 16, 8
    with command_scope("calib test"):
        with pytest.raises(IncompleteRunError, match="incomplete run \\(8/16 configurations\\)"):
            require_all_complete([run, None, half])
        assert '"caveats"' not in json_text({"a": 1})
        notes = require_all_complete([run, None, half], allow_incomplete=True)
        assert notes == [f"built on an incomplete run: {half} has 8/16 configurations (--allow-incomplete)"]
        assert '"caveats"' in json_text({"a": 1}) and notes[0] in json_text({"a": 1})


# ------------------------------------------------------------------ one function each
def test_flag_meanings_are_one_text_for_localize_track_and_accept():
    from calib.localize import QUALITY, QUALITY_MEANING, flag_meanings
    from calib.track.run import TRACK_FLAG_MEANING

    m = flag_meanings(QUALITY)
    assert list(m) == list(QUALITY) and m["no_signal"] == "the readings carry no magnet: their RMS is under 5× the noise"
    assert m["poor_fit"] == "the model leaves over 5% of the field unexplained"
    t = flag_meanings(["far", "gated"], TRACK_FLAG_MEANING)
    assert t["far"] == m["far"] == "the estimate is over 0.5 m from the array" and "χ² gate" in t["gated"]
    assert set(QUALITY_MEANING) <= set(TRACK_FLAG_MEANING)


def test_torch_threads_sets_and_gives_back_the_count_however_the_block_ends():
    import torch

    from calib.machine import torch_threads

    before = torch.get_num_threads()
    with torch_threads(0) as n:  # at least one
        assert n == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("the work failed")
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("said,give", [("--out d", "a folder"), ("--out demo", "a folder for the demo")])
def test_check_folder_output_refuses_a_file_at_the_name_or_on_the_way(tmp_path, said, give):
    from calib.data.files import OutputError, check_folder_output

    f = tmp_path / "f"
    f.write_text("x")
    assert check_folder_output(tmp_path / "new" / "d", said, give=give) == tmp_path / "new" / "d"
    assert not (tmp_path / "new").exists()  # checked, not made
    with pytest.raises(OutputError, match=f"^{said}: is a file; give {give}$"):
        check_folder_output(f, said, give=give)
    with pytest.raises(OutputError, match=f"^{said}: {f} is a file, not a folder$"):
        check_folder_output(f / "sub" / "d", said, give=give)
