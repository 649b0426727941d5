"""The kill harness (issue 26): each writing command killed at random points, ≥ 50 times
(``CALIB_KILLS``), by SIGKILL and by Ctrl-C (SIGINT), and after each kill what is on disk is a
whole file, a resumable prefix, or nothing — never a cut file that ``calib validate`` calls
valid — and the next run of the command on that output leaves no temp file or lock behind.

The commands run in the children of a fork server (tests/forkserver.py: the command line
imported once, each run a forked process killed with a real signal), so a run is its work,
not Python's start; what a kill left is checked here, with the library.
``calib collect``'s harness is tests/test_reliability.py's."""

from __future__ import annotations

import os
import random
import signal
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest
from forkserver import ForkServer
from helpers import line_trajectory

ROOT = Path(__file__).resolve().parents[1]
KILLS = int(os.environ.get("CALIB_KILLS", "50"))
SIM_BENCH = ROOT / "procedures/bench/sim.toml"
COARSE = ROOT / "procedures/lut/coarse.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]


def _stray(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.endswith(".tmp") or n.endswith(".lock"))


def _plan(folder: Path) -> Path:
    from test_reliability import _plan as plan

    return plan(folder, "plan.toml", nx=4, ny=4, nz=3, samples=20)  # 48 configurations


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = ForkServer(ROOT, preload=("h5py", "torch", "calib.data.dataset", "calib.sim.plant"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, server):
    """The commands' small inputs (a 48-configuration plan, a 2 s line, a physics file, a CSV
    table exported from a simulated run) and each command's uninterrupted output."""
    from test_lut import ARRAY, MAGNET, physics_file

    from calib.studies.lut_benchmark import gain_physics

    d = tmp_path_factory.mktemp("inputs")
    plan = _plan(d)
    traj = d / "line.toml"
    traj.write_text(line_trajectory("kill"))
    phys = physics_file(d / "physics.json", gain_physics(ARRAY, MAGNET))
    ref = d / "ref"
    ref.mkdir()
    csv = d / "run.csv"
    runs = {"simulate": ["simulate", "--plan", plan, "--out", ref / "simulate.h5"],
            "export": ["export", ref / "simulate.h5", "--out", csv],
            "import": ["import", csv, "--mapping", f"{csv}.mapping.toml", "--out", ref / "import.h5"],
            "lut": ["lut", "--physics", phys, "--grid", COARSE, "--out", ref / "lut.h5"],
            "track": ["track", "--bench", SIM_BENCH, "--plan", traj, "--record", ref / "track.h5",
                      "--out", ref / "track-out.h5"]}
    seconds = {}
    for name, argv in runs.items():
        code, text, seconds[name] = server.run(argv, d / f"{name}.log")
        assert code == 0, text
    return {"plan": plan, "traj": traj, "physics": phys, "csv": csv, "ref": ref, "seconds": seconds}


@dataclass
class Tally:
    kills: int = 0
    runs: int = 0
    seen: dict[str, int] = field(default_factory=dict)  # what a kill left: "nothing", "whole", "prefix" …

    def saw(self, what: str) -> None:
        self.seen[what] = self.seen.get(what, 0) + 1


def _kill_loop(server, folder: Path, argv, seconds: float, check, rng: random.Random) -> Tally:
    """Run ``argv()`` (its argv for the state on disk) again and again, each run sent SIGKILL
    or SIGINT at a random time within ~its uninterrupted duration, ``check(code, text)`` after
    each; until ``KILLS`` runs were ended by a signal."""
    tally = Tally()
    while tally.kills < KILLS:
        sig = rng.choice([signal.SIGKILL, signal.SIGKILL, signal.SIGINT])
        code, text, _ = server.run(argv(), folder / "run.log", signal_at=rng.uniform(0.0, 1.15 * seconds), sig=sig)
        tally.runs += 1
        assert "Traceback" not in text and "Exception ignored" not in text, text
        if sig == signal.SIGINT:
            assert code in (0, 130), (code, text)
            if code == 130:  # one line saying what was kept
                assert text.strip().splitlines()[-1].startswith("interrupted (Ctrl-C)"), text
        else:
            assert code in (0, -signal.SIGKILL), (code, text)
        tally.kills += code in (-signal.SIGKILL, 130)
        if code == 0:  # a run that ended removed what the killed ones before it left
            assert _stray(folder) == [], (_stray(folder), text)
        check(code, text, tally)
    return tally


def _same_dataset(a: Path, b: Path) -> None:
    from calib.data.dataset import read_dataset

    x, y = read_dataset(str(a)), read_dataset(str(b))
    assert x.n_configs == y.n_configs
    np.testing.assert_array_equal(x.B, y.B)
    np.testing.assert_array_equal(x.pose, y.pose)


def _whole_dataset(path: Path, ref: Path | None, tally: Tally) -> None:
    """A published-whole output: absent, or a valid file that is whole (and, where the run is
    deterministic, the uninterrupted run's data)."""
    from calib.data.completeness import run_completeness
    from calib.data.dataset import validate_file

    if not path.exists():
        tally.saw("nothing")
        return
    assert validate_file(str(path)) == []
    c = run_completeness(path)
    assert c is None or c.complete, c
    if ref is not None:
        _same_dataset(path, ref)
    tally.saw("whole")


@pytest.mark.parametrize("command", ["simulate", "import"])
def test_a_killed_published_whole_writer_leaves_a_whole_file_or_nothing(server, inputs, tmp_path, command):
    out = tmp_path / "out.h5"
    argv = {"simulate": ["simulate", "--plan", inputs["plan"], "--out", out, "--overwrite"],
            "import": ["import", inputs["csv"], "--mapping", f"{inputs['csv']}.mapping.toml", "--out", out,
                       "--overwrite"]}[command]
    ref = inputs["ref"] / f"{command}.h5"
    tally = _kill_loop(server, tmp_path, lambda: argv, inputs["seconds"][command],
                       lambda code, text, t: _whole_dataset(out, ref, t), random.Random(f"26-{command}"))
    code, text, _ = server.run(argv, tmp_path / "last.log")
    assert code == 0, text
    assert _stray(tmp_path) == []
    _same_dataset(out, ref)
    print(command, tally)


def test_a_killed_live_recording_is_whole_marked_incomplete_or_nothing(server, inputs, tmp_path):
    """``calib track --record`` on the simulated bench: SIGKILL leaves the recording whole or
    nothing; Ctrl-C publishes what was recorded, marked incomplete (validate says so)."""
    from calib.data.completeness import run_completeness
    from calib.data.dataset import validate_file

    rec, out = tmp_path / "rec.h5", tmp_path / "track.h5"
    argv = ["track", "--bench", SIM_BENCH, "--plan", inputs["traj"], "--record", rec, "--out", out, "--overwrite"]

    def check(code, text, tally):
        for path in (rec, out):
            assert not path.exists() or path.stat().st_size > 0
        if not rec.exists():
            tally.saw("nothing")
            return
        assert validate_file(str(rec)) == []
        with h5py.File(rec, "r") as f:
            frames, said = f["stream/B"].shape[0], int(f.attrs["stream_frames"])
            complete = bool(f.attrs["stream_complete"])
        assert frames == said  # the count is the frames the file holds
        c = run_completeness(rec)
        assert c is not None and c.complete == complete
        if not complete:  # a stopped recording is incomplete to every step
            assert c.done < c.planned
        tally.saw("whole" if complete else "marked incomplete")
        if out.exists():
            with h5py.File(out, "r") as f:
                assert len(f.keys()) > 0

    tally = _kill_loop(server, tmp_path, lambda: argv, inputs["seconds"]["track"], check, random.Random(2603))
    code, text, _ = server.run(argv, tmp_path / "last.log")
    assert code == 0, text
    assert _stray(tmp_path) == [] and run_completeness(rec).complete
    print("track --record", tally)


def test_a_killed_table_build_is_a_prefix_that_resumes_to_the_uninterrupted_table(server, inputs, tmp_path):
    """``calib lut``: a kill leaves the table whole or its ``.partial``, whose shards marked
    done are the uninterrupted build's, bit for bit; ``--resume`` ends in the same table."""
    from calib.lut.table_file import partial_path, read_table

    ref = read_table(inputs["ref"] / "lut.h5", mmap=False)
    out = tmp_path / "lut.h5"
    part = partial_path(out)
    argv = ["lut", "--physics", inputs["physics"], "--grid", COARSE, "--out", out, "--resume"]
    done_before = [-1]

    def check(code, text, tally):
        if out.exists():
            t = read_table(out, mmap=False)
            for a, b in ((t.dp, ref.dp), (t.q, ref.q), (t.status, ref.status)):
                np.testing.assert_array_equal(a, b)
            assert not part.exists()
            tally.saw("whole")
            out.unlink()  # start again
            done_before[0] = -1
            return
        if not part.exists():
            tally.saw("nothing")
            return
        with h5py.File(part, "r") as f:  # never a cut file: it opens, and its done shards are whole
            assert not bool(f.attrs["complete"])
            done = np.flatnonzero(np.asarray(f["shard_done"][...], bool))
            for s in done:
                iz, ix = ref.grid.shard_index(int(s))
                np.testing.assert_array_equal(f["dp"][iz, ix], ref.dp[iz, ix])
                np.testing.assert_array_equal(f["q"][iz, ix], ref.q[iz, ix])
                np.testing.assert_array_equal(f["status"][iz, ix], ref.status[iz, ix])
        assert len(done) >= done_before[0]  # a resume only adds
        done_before[0] = len(done)
        tally.saw("prefix")

    tally = _kill_loop(server, tmp_path, lambda: argv, inputs["seconds"]["lut"], check, random.Random(2604))
    code, text, _ = server.run(argv, tmp_path / "last.log")
    assert code == 0, text
    check(code, text, tally)
    assert _stray(tmp_path) == [] and not part.exists()
    print("lut", tally)


def test_fsync_per_configuration_costs_at_most_5_percent_of_a_collection(tmp_path, monkeypatch, capsys):
    """The price of "every configuration on disk before it is counted": the same simulated
    288 × 50 collection with every fsync timed, and with fsync skipped; one JSON line."""
    import json
    import time

    from typer.testing import CliRunner

    from calib.cli import app

    real = os.fsync
    spent: list[float] = []

    def timed(fd):
        t0 = time.perf_counter()
        real(fd)
        spent.append(time.perf_counter() - t0)

    def collect(name: str, fsync) -> float:
        monkeypatch.setattr(os, "fsync", fsync)
        t0 = time.perf_counter()
        res = CliRunner().invoke(app, ["collect", "--plan", str(ROOT / "procedures/plans/paper-288.toml"),
                                       "--out", str(tmp_path / name)])
        seconds = time.perf_counter() - t0
        monkeypatch.setattr(os, "fsync", real)
        assert res.exit_code == 0, res.output
        return seconds

    collect("warm.h5", real)  # the first run compiles and caches what a collection uses
    with_fsync = collect("with.h5", timed)
    without = collect("without.h5", lambda fd: None)
    doc = {"configurations": 288, "fsync_calls": len(spent), "fsync_s": round(sum(spent), 4),
           "collection_s": round(with_fsync, 3), "collection_without_fsync_s": round(without, 3),
           "fsync_share": round(sum(spent) / with_fsync, 5),
           "wall_difference_share": round((with_fsync - without) / with_fsync, 4)}
    with capsys.disabled():
        print(json.dumps(doc))
    assert len(spent) >= 2 * 288  # the rows, then the count that says they are whole
    assert doc["fsync_share"] <= 0.05, doc
