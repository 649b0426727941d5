"""Issue 26, the review's leftovers: the output lock held by the kernel, the view of a resumed
collection, the view's burst mean under the saturation rule, the park pose against the
envelope, the view and rollback as library calls, the HDF5 signature where the format puts it
— each asserting the exit code, the message and what is on disk afterwards."""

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
assert files.fcntl is None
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
