"""Reliability, round three (issue 26): every output published whole or written resumably, owned
while written, nothing built on half the data, Ctrl-C exits 130 saying what was kept, numbers
refused by the option's name — each through the command line, with what is on disk after."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.data.files import OutputBusy, command_scope, lock_path, own_output
from calib.track.record import StreamResult, recording_outcome

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
CALIB = [sys.executable, "-m", "calib"]


def _plan(folder: Path, name: str, *, nx=2, ny=2, nz=2, samples=5) -> Path:
    s = (ROOT / "procedures/plans/test-120.toml").read_text()
    for a, b in (("x_m = [-0.072, 0.072, 5]", f"x_m = [-0.04, 0.04, {nx}]"),
                 ("y_m = [-0.075, 0.075, 6]", f"y_m = [-0.04, 0.04, {ny}]"),
                 ("z_m = [0.07, 0.13, 4]", f"z_m = [0.08, 0.1, {nz}]"),
                 ("samples_per_config = 50", f"samples_per_config = {samples}"),
                 ("background_samples = 50", "background_samples = 5")):
        assert a in s
        s = s.replace(a, b)
    p = folder / name
    p.write_text(s)
    return p


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """An 8-configuration plan, 5 readings each, and a run simulated from it."""
    d = tmp_path_factory.mktemp("tiny")
    plan = _plan(d, "tiny.toml")
    run = d / "run.h5"
    res = runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(run)])
    assert res.exit_code == 0, res.output
    return plan, run


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _text(res) -> str:
    return " ".join(res.output.split())


def lock_holder(out: Path, command: str) -> subprocess.Popen:
    """Another process writing ``out``: it holds the kernel's lock on ``out``'s lock file, its
    pid and ``command`` written in it, as calib.data.files.own_output takes it, until killed."""
    code = ("import fcntl, os, sys, time\n"
            "fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX)\n"
            "os.write(fd, f'{os.getpid()} {sys.argv[2]}\\n2026-01-01 00:00:00\\n'.encode())\n"
            "print('held', flush=True)\n"
            "time.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(lock_path(out)), command], stdout=subprocess.PIPE,
                              text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def _stray(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.endswith(".tmp") or n.endswith(".lock"))


# ------------------------------------------------------------------ temp files (defects 2, 3, 8)
def test_next_run_removes_a_dead_writers_temp_and_keeps_a_live_ones(tiny, tmp_path):
    plan, _ = tiny
    out = tmp_path / "out.h5"
    dead = tmp_path / f".out.h5.{_dead_pid()}.abcd1234.tmp"
    dead.write_bytes(b"\x89HDF\r\n\x1a\n" + b"0" * 36000)  # what a killed simulate/import/record left
    live_proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f".out.h5.{live_proc.pid}.efgh5678.tmp"
        live.write_bytes(b"being written")
        res = runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(out)])
        assert res.exit_code == 0, res.output
        assert not dead.exists() and live.exists()
        assert sorted(os.listdir(tmp_path)) == sorted(["out.h5", live.name])
    finally:
        live_proc.kill()
        live_proc.wait()


def test_import_after_a_killed_import_leaves_no_temp(tmp_path):
    """Defect 8: the next import removes the .out.h5.*.tmp a SIGKILL left."""
    table = ROOT / "procedures/import"
    mappings = sorted(table.glob("*.toml"))
    assert mappings
    out = tmp_path / "imp.h5"
    stale = tmp_path / f".imp.h5.{_dead_pid()}.zzzz9999.tmp"
    stale.write_bytes(b"x" * 1000)
    # any import on that output (even one refused for its input) cleans the dead writer's temp
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    res = runner.invoke(app, ["import", str(bad), "--mapping", str(mappings[0]), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert not stale.exists() and _stray(tmp_path) == []


def _wait_for(cond, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.01)
    return False


def _temps(folder: Path, name: str):
    return [n for n in os.listdir(folder) if n.startswith(f".{name}.") and n.endswith(".tmp")]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_simulate_interrupted_while_writing_leaves_no_cut_run(tmp_path, sig):
    """Defect 2: Ctrl-C or SIGKILL while simulate writes leaves nothing validate calls valid;
    Ctrl-C exits 130 with one line and no "Exception ignored"; the next run removes the temp."""
    plan = _plan(tmp_path, "p.toml", nx=5, ny=6, nz=4, samples=50)
    out = tmp_path / "s.h5"
    p = subprocess.Popen([*CALIB, "simulate", "--plan", str(plan), "--out", str(out)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert _wait_for(lambda: _temps(tmp_path, "s.h5") or out.exists() or p.poll() is not None)
    p.send_signal(sig)
    text, _ = p.communicate(timeout=60)
    if out.exists():  # only ever whole: the run had finished
        with h5py.File(out, "r") as f:
            assert int(f.attrs["n_complete"]) == 120
        pytest.skip("the run finished before the signal")
    if sig == signal.SIGINT:
        assert p.returncode == 130, text
        assert "interrupted (Ctrl-C): nothing written" in text and "Exception ignored" not in text
        assert "Traceback" not in text and _temps(tmp_path, "s.h5") == []
    else:
        assert _temps(tmp_path, "s.h5")  # what the killed run left …
    small = _plan(tmp_path, "small.toml")
    res = runner.invoke(app, ["simulate", "--plan", str(small), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert _temps(tmp_path, "s.h5") == [] and _stray(tmp_path) == []  # … removed by the next run


# ------------------------------------------------------------------ locks (defect 5)
def test_a_second_writer_is_refused_naming_the_first(tiny, tmp_path):
    plan, _ = tiny
    out = tmp_path / "c.h5"
    out.write_bytes(b"the first run's data")
    holder = lock_holder(out, "calib collect")
    try:
        for argv in (["collect", "--plan", str(plan), "--out", str(out), "--overwrite"],
                     ["simulate", "--plan", str(plan), "--out", str(out), "--overwrite"]):
            res = runner.invoke(app, argv)
            assert res.exit_code == 2, res.output
            assert f"--out {out}: being written by process {holder.pid} (calib collect)" in _text(res)
            assert len(res.output.strip().splitlines()) == 1
        assert out.read_bytes() == b"the first run's data" and lock_path(out).exists()
    finally:
        holder.kill()
        holder.wait()


def test_a_dead_writers_lock_is_taken_over_with_a_note(tiny, tmp_path):
    plan, _ = tiny
    out = tmp_path / "c.h5"
    pid = _dead_pid()
    lock_path(out).write_text(f"{pid} calib collect\n2026-01-01 00:00:00\n")
    res = runner.invoke(app, ["collect", "--plan", str(plan), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"note: --out {out}: took over the lock of process {pid} (calib collect)" in _text(res)
    assert out.is_file() and _stray(tmp_path) == []  # the lock is released when the command ends


def test_two_collects_on_one_out_one_is_refused(tmp_path):
    """Defect 5: two `collect --overwrite` on one --out: the second is refused while the first
    runs, and the first's run is whole."""
    plan = _plan(tmp_path, "p.toml", nx=5, ny=6, nz=4)
    out = tmp_path / "c.h5"
    first = subprocess.Popen([*CALIB, "collect", "--plan", str(plan), "--out", str(out), "--overwrite"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert _wait_for(lambda: out.exists() or first.poll() is not None)  # the first is writing
        assert first.poll() is None, first.communicate()[0]
        res = runner.invoke(app, ["collect", "--plan", str(plan), "--out", str(out), "--overwrite"])
        assert res.exit_code == 2, res.output
        assert f"being written by process {first.pid} (calib collect)" in _text(res)
        assert len(res.output.strip().splitlines()) == 1
        text, _ = first.communicate(timeout=120)
        assert first.returncode == 0, text
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    res = runner.invoke(app, ["validate", str(out)])
    assert res.exit_code == 0 and "incomplete" not in res.output
    assert _stray(tmp_path) == []


def test_a_lock_names_the_command_as_typed_and_ctrl_c_is_the_last_line(tmp_path, monkeypatch):
    """The lock says ``calib lut`` (the command's name, not its function's); a Ctrl-C says
    what was kept in its last line, exit 130, and the lock is gone."""
    import calib.lut.build as build

    out, seen = tmp_path / "t.h5", []

    def stop(*a, **kw):
        seen.append(lock_path(out).read_text())
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "resolve_source", stop)
    res = runner.invoke(app, ["lut", "--physics", str(ROOT / "README.md"), "--grid",
                              str(ROOT / "procedures/lut/tiny.toml"), "--out", str(out)])
    assert res.exit_code == 130, res.output
    assert seen and seen[0].startswith(f"{os.getpid()} calib lut\n")
    assert res.output.strip().splitlines()[-1].startswith("interrupted (Ctrl-C)")
    assert _stray(tmp_path) == []


def test_own_output_is_reentrant_and_scoped(tmp_path):
    out = tmp_path / "x.h5"
    own_output(out)  # outside a command: no lock
    assert not lock_path(out).exists()
    with command_scope("calib outer"):
        own_output(out)
        assert lock_path(out).read_text().startswith(f"{os.getpid()} calib outer")
        with command_scope("calib inner"):
            own_output(out)  # held by this process: fine, and not released by the inner scope
        assert lock_path(out).exists()
    assert not lock_path(out).exists()
    holder = lock_holder(out, "calib lut")
    try:
        with command_scope("calib lut"), pytest.raises(OutputBusy, match=f"process {holder.pid} \\(calib lut\\)"):
            own_output(out, "--out x.h5")
    finally:
        holder.kill()
        holder.wait()


# ------------------------------------------------------------------ nothing built on half the data (defect 1)
@pytest.fixture
def half_run(tiny, tmp_path):
    """A collection run stopped at 8 of 16 configurations (as Ctrl-C leaves one)."""
    _, run = tiny
    half = tmp_path / "half.h5"
    half.write_bytes(run.read_bytes())
    with h5py.File(half, "a") as f:
        f.attrs["n_planned"] = 16
    return half


def test_validate_says_incomplete(half_run):
    res = runner.invoke(app, ["validate", str(half_run)])
    assert res.exit_code == 0 and "incomplete: 8/16 configurations" in _text(res)


def test_select_refuses_an_incomplete_run_unless_allowed_and_then_says_so(half_run, tmp_path):
    sub = tmp_path / "sub.json"
    res = runner.invoke(app, ["select", str(half_run), "--fraction", "0.5", "--out", str(sub)])
    assert res.exit_code == 2, res.output
    assert f"{half_run}: incomplete run (8/16 configurations)" in _text(res) and "--allow-incomplete" in _text(res)
    assert not sub.exists() and _stray(tmp_path) == []
    res = runner.invoke(app, ["select", str(half_run), "--fraction", "0.5", "--out", str(sub), "--allow-incomplete"])
    assert res.exit_code == 0, res.output
    assert "warning: built on an incomplete run" in _text(res)
    doc = json.loads(sub.read_text())
    assert doc["caveats"] == [f"built on an incomplete run: {half_run} has 8/16 configurations (--allow-incomplete)"]


@pytest.mark.parametrize("argv", [["localize", "{run}"], ["diagnose", "{run}", "--out", "{tmp}/d"],
                                  ["accept", "{run}", "--out", "{tmp}/r"],
                                  ["finetune", "{run}", "--fraction", "0.5", "--out", "{tmp}/m.pt"]])
def test_every_step_that_reads_a_run_refuses_an_incomplete_one(half_run, tmp_path, argv):
    argv = [a.format(run=half_run, tmp=tmp_path) for a in argv]
    res = runner.invoke(app, argv)
    assert res.exit_code == 2, res.output
    assert "incomplete run (8/16 configurations)" in _text(res)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["half.h5"]


def test_demo_resume_resumes_a_stopped_run_and_redoes_what_follows(half_run, tmp_path):
    from calib.demo import plan_steps

    out = tmp_path / "demo"
    steps = plan_steps(out)
    (out / "datasets").mkdir(parents=True)
    train = out / "datasets" / "train.h5"
    train.write_bytes(half_run.read_bytes())
    collect_train, select = steps[0], steps[2]
    assert collect_train.state() == "partial" and not collect_train.done()
    assert collect_train.to_run(resume=True, overwrite=False, redo=False)[-1] == "--resume"  # never skipped
    with h5py.File(train, "a") as f:
        f.attrs["n_planned"] = 8
    assert collect_train.state() == "done" and collect_train.to_run(resume=True, overwrite=False, redo=False) is None
    (out / "subset.json").write_text("{}")
    assert select.to_run(resume=True, overwrite=False, redo=False) is None
    assert select.to_run(resume=True, overwrite=False, redo=True)[-1] == "--overwrite"  # its input changed
    assert collect_train.to_run(resume=True, overwrite=False, redo=True) is None  # a run depends on nothing
    lut = steps[-2]
    lut.outputs[0].parent.mkdir(parents=True)
    Path(f"{lut.outputs[0]}.partial").write_bytes(b"")
    assert lut.state() == "partial"
    assert lut.to_run(resume=True, overwrite=False, redo=False)[-1] == "--resume"  # its model is the one on disk
    # an earlier step ran (the model was made again): the table is started again on this run's model
    assert lut.to_run(resume=True, overwrite=False, redo=True)[-1] == "--overwrite"


def test_demo_out_under_a_file_is_refused_without_a_resume_hint(tmp_path):
    f = tmp_path / "FILE"
    f.write_text("x")
    res = runner.invoke(app, ["demo", "--out", str(f / "d")])
    assert res.exit_code == 2, res.output
    assert f"--out {f / 'd'}: {f} is a file, not a folder" in _text(res) and "--resume" not in res.output


# ------------------------------------------------------------------ numbers (defects 7, 9)
@pytest.mark.parametrize("argv, said", [
    (["simulate", "--out", "{tmp}/y.h5", "--seed", "99999999999999999999999"],
     "--seed 99999999999999999999999: beyond a machine integer"),
    (["select", "{run}", "--fraction", "nan", "--out", "{tmp}/s.json"], "--fraction nan: not a finite number"),
    (["select", "{run}", "--fraction=inf", "--out", "{tmp}/s.json"], "--fraction inf: not a finite number"),
    (["demo", "--out", "{tmp}/d", "--max-time", "-inf"], "--max-time -inf: not a finite number"),
    (["bench", "check", "--frames", "-99999999999999999999"], "--frames -99999999999999999999: beyond a machine"),
])
def test_non_finite_and_huge_numbers_are_refused_by_the_options_name(tiny, tmp_path, argv, said):
    _, run = tiny
    res = runner.invoke(app, [a.format(tmp=tmp_path, run=run) for a in argv])
    assert res.exit_code == 2, res.output
    assert _text(res) == f"error: {said}" or _text(res).startswith(f"error: {said}")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ track --record (defect 3)
def test_a_recording_stopped_by_ctrl_c_says_what_was_kept_and_exits_130():
    before = StreamResult(None, n_planned=4800, stopped="interrupted (Ctrl-C)")
    [(line, code)] = recording_outcome(before, "r.h5")
    assert code == 130 and line == "interrupted (Ctrl-C) before the motion was recorded: nothing written to --record r.h5"
    during = StreamResult("r.h5", n_planned=4800, n_frames=1296, stopped="interrupted (Ctrl-C)")
    [(line, code)] = recording_outcome(during, "r.h5")
    assert code == 130 and "1296 of 4800 frames kept in r.h5, marked incomplete" in line
    whole = StreamResult("r.h5", n_planned=4800, n_frames=4800)
    assert recording_outcome(whole, "r.h5") == [("recorded r.h5", None)]


def test_a_stopped_recording_is_incomplete_to_every_step(tmp_path):
    from calib.data.completeness import require_complete, run_completeness

    rec = tmp_path / "r.h5"
    with h5py.File(rec, "w") as f:
        f.attrs.update({"stream_planned_frames": 4800, "stream_frames": 1296, "stream_complete": False})
    c = run_completeness(rec)
    assert (c.done, c.planned, c.unit) == (1296, 4800, "frames") and not c.complete
    with pytest.raises(Exception, match="incomplete run \\(1296/4800 frames\\); pass --allow-incomplete"):
        require_complete(rec)


# ------------------------------------------------------------------ the kill harness
def _lock_pid(out: Path) -> int | None:
    try:
        return int(lock_path(out).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _kill_once(plan: Path, out: Path, rng: random.Random, first: bool) -> tuple[int, str]:
    argv = [*CALIB, "collect", "--plan", str(plan), "--out", str(out)] + ([] if first else ["--resume"])
    p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if rng.random() < 0.9:  # mostly once it writes (a killed run's lock may still be there: its own pid)
        _wait_for(lambda: _lock_pid(out) == p.pid or p.poll() is not None)
    time.sleep(rng.uniform(0.0, 1.5))
    if p.poll() is None:
        p.send_signal(rng.choice([signal.SIGKILL, signal.SIGKILL, signal.SIGINT]))
    text, _ = p.communicate(timeout=120)
    return p.returncode, text


@pytest.mark.slow
def test_collect_killed_at_random_points_resumes_to_the_uninterrupted_run(tmp_path):
    """≥ 50 kills of `calib collect` (SIGKILL, some Ctrl-C) at random points: every prefix is a
    valid run that validate calls incomplete (or a whole one), each resume continues it, the
    end is the uninterrupted run's configurations and layout, and no temp or lock is left
    after the next run."""
    from calib.data.dataset import read_dataset

    plan = _plan(tmp_path, "p.toml", nx=5, ny=4, nz=3)  # 60 configurations
    ref = tmp_path / "ref.h5"
    res = runner.invoke(app, ["collect", "--plan", str(plan), "--out", str(ref)])
    assert res.exit_code == 0, res.output
    rng = random.Random(26)
    kills, done_before, runs = 0, -1, 0
    out = tmp_path / "run" / "c.h5"
    out.parent.mkdir()
    while kills < 50 or not out.exists():
        code, text = _kill_once(plan, out, rng, first=not out.exists())
        runs += 1
        assert "Traceback" not in text and "Exception ignored" not in text, text
        kills += code in (-signal.SIGKILL, 130)
        if not out.exists():
            continue
        v = runner.invoke(app, ["validate", str(out)])
        assert v.exit_code == 0, v.output  # never a cut file: a valid prefix …
        with h5py.File(out, "r") as f:
            n = int(f.attrs["n_complete"])
        assert n >= done_before  # … that only grows
        done_before = n
        assert ("incomplete" in v.output) == (n < 60), v.output
        if n == 60 and kills >= 50:
            break
        if n == 60:  # finished before 50 kills: start again
            out.unlink()
            done_before = -1
    assert runs >= 50
    res = runner.invoke(app, ["collect", "--plan", str(plan), "--out", str(out), "--resume"])
    assert res.exit_code == 0, res.output
    assert _stray(out.parent) == []  # the next run left nothing of the killed ones
    a, b = read_dataset(str(ref)), read_dataset(str(out))
    assert a.n_configs == b.n_configs == 60
    np.testing.assert_array_equal(a.extras["target_pose"], b.extras["target_pose"])
    assert sorted(a.extras) == sorted(b.extras) and a.B.shape == b.B.shape
    assert np.abs(a.pose[:, :3] - b.pose[:, :3]).max() < 1e-3


# ------------------------------------------------------------------ Ctrl-C at start and at the end
def _calib_script() -> list[str]:
    script = Path(sys.executable).parent / "calib"  # the console script, as a user starts it
    return [str(script)] if script.exists() else CALIB


def _wait_until_loaded(pid: int, what: str, timeout: float = 30.0) -> bool:
    """Until process ``pid`` has mapped a library whose path holds ``what``."""
    def loaded():
        try:
            return what in Path(f"/proc/{pid}/maps").read_text()
        except OSError:
            return True  # ended
    return _wait_for(loaded, timeout)


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4])
def test_ctrl_c_while_the_command_line_starts_exits_130_in_one_line(tiny, tmp_path, delay):
    """SIGINT at small delays once the interpreter runs calib's code (numpy loaded: the
    command line is being imported; before that the interpreter's own start is Python's):
    130 and one line saying nothing was written, never death by SIGINT or a traceback."""
    plan, _ = tiny
    out = tmp_path / "s.h5"
    p = subprocess.Popen([*_calib_script(), "simulate", "--plan", str(plan), "--out", str(out)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert _wait_until_loaded(p.pid, "_multiarray_umath")
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    text, _ = p.communicate(timeout=60)
    if p.returncode == 0:
        pytest.skip("the run finished before the signal")
    assert p.returncode == 130, (p.returncode, text)
    assert "Traceback" not in text and "Exception ignored" not in text, text
    lines = text.strip().splitlines()
    assert lines[-1].startswith("interrupted (Ctrl-C)"), text
    assert all(line.startswith("simulating") for line in lines[:-1]), text  # its progress bar at most
    assert not out.exists() and _stray(tmp_path) == []


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.05, 0.15])
def test_ctrl_c_once_the_command_has_ended_keeps_its_exit_code(tmp_path, delay):
    """A Ctrl-C after the command said its last line (the interpreter shutting down, a few
    hundred ms with numpy, rich and h5py loaded) changes nothing: its own exit code (2 here),
    not death by SIGINT."""
    log = tmp_path / "log"
    with open(log, "w") as f:
        p = subprocess.Popen([*_calib_script(), "validate", str(tmp_path / "none.h5")], cwd=ROOT, stdout=f, stderr=f)
        assert _wait_for(lambda: "no such file" in log.read_text() or p.poll() is not None)
        time.sleep(delay)
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        p.wait(timeout=60)
    assert p.returncode == 2, (p.returncode, log.read_text())
    assert log.read_text().strip().splitlines() == [f"✗ {tmp_path / 'none.h5'}: no such file"]


def test_a_ctrl_c_a_c_callback_swallowed_arrives_again(monkeypatch):
    """A KeyboardInterrupt raised inside a Python callback that C code called (as numba's
    cache loading calls llvmlite's, where a Ctrl-C was printed "Exception ignored" and the
    command went on to exit 0) is delivered again a moment later, where the program is."""
    import ctypes

    from calib.interrupts import deliver_swallowed_interrupts

    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)  # restored after the test
    deliver_swallowed_interrupts()

    def ctrl_c():
        raise KeyboardInterrupt

    callback = ctypes.CFUNCTYPE(None)(ctrl_c)
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        callback()  # ctypes swallows it …
        time.sleep(5)  # … and it arrives here
    assert time.monotonic() - t0 < 4
