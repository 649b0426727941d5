"""The hostile sweep (issue 26, "Done when"): every command of ``calib --help``, nested groups
included, is given, in each of its path options and arguments, a folder, an HDF5 file of the
wrong kind, a run where something else is expected and a truncated file, and in each of its
number options NaN, a huge integer, infinity and a value below its declared range. Every case
must end in one clean line, ``error: …`` naming what the user typed, exit 2 — no traceback,
no uncaught exception, no work started — and leave the disk as it was (no lock, no temp file,
no half output, no folder made).

The commands and their options are read from the click tree behind the typer app, so a new
command or option is swept without touching this file; what a command needs besides the
hostile value (its minimal valid invocation) is in :data:`BASE`, and the few options that only
mean something with another (``localize --lut`` with ``--method lut``) in :data:`WITH`.

Slow (about 1½ minutes on 2 cores, 648 cases, 22 skipped where the hostile file is the kind the option takes): ``.venv/bin/pytest -m slow tests/test_hostile_sweep.py``;
``SWEEP_LOG=FILE`` appends every case's command line and answer to FILE, to read them through.
"""

from __future__ import annotations

import os
import shutil
import signal
import typing
from pathlib import Path

import pytest
from test_cli_conventions import _commands
from typer.testing import CliRunner

from calib.cli import app

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SIM_BENCH = ROOT / "procedures/bench/sim.toml"
TINY_GRID = ROOT / "procedures/lut/tiny.toml"
HUGE = "99999999999999999999999"
CASE_TIMEOUT_S = 30  # a case still running then has started the work: the hostile value passed
runner = CliRunner()

# The minimal valid invocation of each command, its parameters by name (options by their flag,
# arguments by their name); {F} is the folder of the session's fixtures, {C} the case's own
# (the working folder, where the outputs go).
BASE: dict[str, dict[str, str | list[str] | None]] = {
    "simulate": {"--plan": "{F}/plan.toml", "--out": "{C}/s.h5"},
    "validate": {"dataset": "{F}/run.h5"},
    "import": {"table": "{F}/table.csv", "--mapping": "{F}/table.csv.mapping.toml", "--out": "{C}/i.h5"},
    "export": {"dataset": "{F}/run.h5", "--out": "{C}/e.csv"},
    "localize": {"dataset": "{F}/run.h5"},
    "collect": {"--plan": "{F}/plan.toml", "--out": "{C}/c.h5"},
    "diagnose": {"datasets": ["{F}/run.h5"], "--out": "{C}/d"},
    "lut": {"--physics": "{F}/physics.json", "--grid": str(TINY_GRID), "--out": "{C}/l.h5"},
    "pretrain": {"--out": "{C}/p.pt", "--epochs": "1", "--magnets": "1"},
    "select": {"dataset": "{F}/run.h5", "--fraction": "0.5", "--out": "{C}/s.json"},
    "finetune": {"datasets": ["{F}/run.h5"], "--pretrained": "{F}/model.pt", "--fraction": "0.5",
                 "--out": "{C}/m.pt", "--epochs": "1"},
    "train-resnet": {"dataset": "{F}/run.h5", "--fraction": "0.5", "--out": "{C}/r.pt", "--epochs": "1"},
    "track": {"--replay": "{F}/stream.h5", "--out": "{C}/t.h5"},
    "view": {"--replay": "{F}/stream.h5", "--port": "0"},
    "accept": {"dataset": "{F}/run.h5", "--model": "{F}/model.pt", "--out": "{C}/a"},
    "demo": {"--out": "{C}/demo"},
    "benchmark solver": {"--frames": "10", "--single": "1", "--json": "{C}/b.json"},
    "benchmark models": {"data": "{F}/run.h5", "--single": "1", "--json": "{C}/b.json"},
    "benchmark lut": {"--shards": "1", "--json": "{C}/b.json"},
    "benchmark paradigms": {"dataset": "{F}/run.h5", "--model": "{F}/model.pt", "--lut": "{F}/lut.h5",
                            "--json": "{C}/b.json"},
    "benchmark tracking": {"--json": "{C}/b.json"},
    "benchmark view": {"--duration": "1", "--repeats": "1", "--json": "{C}/b.json"},
    "bench check": {"--plan": "{F}/plan.toml", "--frames": "2"},
    "bench effects": {"--plan": "{F}/plan.toml", "--json": "{C}/e.json"},
    "study few-shot": {"--quick": None, "--work": "{C}/w", "--figure": "{C}/f.png"},
    "study paper-recipe": {"--quick": None, "--out": "{C}/pr"},
    "register robot-array": {"--bench": str(SIM_BENCH), "--out": "{C}/b.toml"},
    "register tracker-array": {"--bench": str(SIM_BENCH), "--out": "{C}/b.toml"},
    "register from-diagnosis": {"physics": "{F}/physics.json", "--bench": str(SIM_BENCH), "--out": "{C}/b.toml"},
}

# What an option needs beside it to mean anything (a value of None drops a parameter of the base).
WITH: dict[tuple[str, str], dict[str, str | None]] = {
    ("localize", "--physics"): {"--method": "physics"},
    ("localize", "--model"): {"--method": "loop"},
    ("localize", "--lut"): {"--method": "lut"},
    ("localize", "--resnet"): {"--method": "resnet"},
    ("lut", "--model"): {"--physics": None},
    ("track", "--physics"): {"--method": "physics"},
    ("track", "--model"): {"--method": "loop"},
    ("track", "--lut"): {"--method": "lut"},
    ("track", "--bench"): {"--replay": None, "--plan": "{F}/trajectory.toml", "--record": "{C}/r.h5"},
    ("track", "--plan"): {"--replay": None, "--bench": str(SIM_BENCH), "--record": "{C}/r.h5"},
    ("track", "--record"): {"--replay": None, "--bench": str(SIM_BENCH), "--plan": "{F}/trajectory.toml"},
    ("track", "--rate-hz"): {"--realtime": None},
    ("finetune", "--lut-out"): {"--lut-grid": str(TINY_GRID)},
    ("finetune", "--lut-grid"): {"--lut-out": "{C}/l.h5"},
    ("finetune", "--subset"): {"--fraction": None},
    ("train-resnet", "--subset"): {"--fraction": None},
    ("diagnose", "--subset"): {},
    ("pretrain", "--like"): {},
    ("register tracker-array", "--poses"): {"--method": "hand-eye"},
    ("register tracker-array", "--max-tilt-deg"): {"--method": "hand-eye"},
}

# A valid value of an input option the base does not give (its truncated copy is the cut case).
VALID: dict[str, str] = {"--physics": "{F}/physics.json", "--model": "{F}/model.pt", "--lut": "{F}/lut.h5",
                         "--subset": "{F}/subset.json", "--pretrained": "{F}/model.pt", "--like": "{F}/run.h5",
                         "--workspace": str(ROOT / "procedures/workspaces/paper.toml"),
                         "--criteria": str(ROOT / "procedures/acceptance/default.toml"),
                         "--lut-grid": str(TINY_GRID), "--grid": str(TINY_GRID), "--bench": str(SIM_BENCH)}

# Outputs (a file, or the folder named): the user's existing file is never replaced without
# --overwrite, a folder is not a file name
OUTPUTS = {"--out", "--json", "--markdown", "--plot", "--figure", "--figures", "--work", "--results",
           "--lut-out", "--record"}
# Commands whose answer about a file is a list of what is wrong with it (exit 1, or 2 when it is
# not there to check), each line "✗ FILE: …"
CHECKERS = {"validate"}
FOLDER_OUTPUTS = {("diagnose", "--out"), ("accept", "--out"), ("demo", "--out"), ("study paper-recipe", "--out"),
                  ("study few-shot", "--work"), ("benchmark tracking", "--figures")}


# ------------------------------------------------------------------ the cases, from the click tree
def _types(p) -> set:
    ann = p.type_descriptor.annotation
    out = set()
    for t in [a for a in typing.get_args(ann) if a is not type(None)] or [ann]:
        out |= {t} if t in (int, float, Path) else set(typing.get_args(t)) & {Path}
    return out


def _key(p) -> str:
    return p.opts[0] if p.param_type_name == "option" else p.name


def _cases():
    for name, cmd in _commands():
        assert name in BASE, f"calib {name}: a new command: give its minimal invocation in BASE"
        for p in cmd.params:
            if getattr(p, "hidden", False) or getattr(p, "is_flag", False):
                continue
            kinds = _types(p)
            key = _key(p)
            if Path in kinds:
                for hostile in ("folder", "run", "h5", "cut"):
                    if hostile == "folder" and (name, key) in FOLDER_OUTPUTS:
                        continue  # a folder is what it takes
                    yield pytest.param(name, key, hostile, id=f"{name} {key} {hostile}")
            elif kinds & {int, float}:
                declared = p.min is not None or p.max is not None
                values = ["nan", HUGE] if float not in kinds or p.max is not None else ["nan"]
                if declared or float in kinds:
                    values.append("inf")
                if p.min is not None:
                    values.append(f"{p.min - 1:g}")
                for v in values:
                    yield pytest.param(name, key, v, id=f"{name} {key} {v}")


# ------------------------------------------------------------------ the fixtures the bases name
def _tiny_plan(path: Path) -> Path:
    s = (ROOT / "procedures/plans/test-120.toml").read_text()
    for a, b in (("x_m = [-0.072, 0.072, 5]", "x_m = [-0.04, 0.04, 2]"),
                 ("y_m = [-0.075, 0.075, 6]", "y_m = [-0.04, 0.04, 2]"),
                 ("z_m = [0.07, 0.13, 4]", "z_m = [0.08, 0.1, 2]"),
                 ("samples_per_config = 50", "samples_per_config = 5"),
                 ("background_samples = 50", "background_samples = 5")):
        assert a in s
        s = s.replace(a, b)
    path.write_text(s)
    return path


def _ok(args: list[str]) -> None:
    res = runner.invoke(app, args)
    assert res.exit_code == 0, (args, res.output)


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    """Valid inputs of every kind (F) and the hostile files (H): a folder, a run, an HDF5 file
    without a schema; the truncated copies are cut from the valid value as needed."""
    import h5py
    from helpers import line_trajectory
    from test_lut import ARRAY, MAGNET, gain_physics, physics_file

    f = tmp_path_factory.mktemp("F")
    _tiny_plan(f / "plan.toml")
    _ok(["simulate", "--plan", str(f / "plan.toml"), "--out", str(f / "run.h5"), "--seed", "1"])
    (f / "trajectory.toml").write_text(line_trajectory("sweep"))
    _ok(["simulate", "--plan", str(f / "trajectory.toml"), "--out", str(f / "stream.h5")])
    shutil.copy(ROOT / "calib/sim/priors/sim-plain.pt", f / "model.pt")
    physics_file(f / "physics.json", gain_physics(ARRAY, MAGNET))
    _ok(["lut", "--physics", str(f / "physics.json"), "--grid", str(TINY_GRID), "--out", str(f / "lut.h5")])
    _ok(["select", str(f / "run.h5"), "--fraction", "0.5", "--out", str(f / "subset.json")])
    _ok(["export", str(f / "run.h5"), "--out", str(f / "table.csv")])
    h = tmp_path_factory.mktemp("H")
    (h / "folder").mkdir()
    shutil.copy(f / "run.h5", h / "run.h5")
    with h5py.File(h / "h5.h5", "w") as g:
        g["x"] = [1.0, 2.0]
    return {"F": f, "H": h}


def _fill(value, f: Path, c: Path):
    if value is None:
        return None
    if isinstance(value, list):
        return [_fill(v, f, c) for v in value]
    return value.replace("{F}", str(f)).replace("{C}", str(c))


def _hostile_path(kind: str, valid: str | None, h: Path, c: Path) -> str:
    """The hostile file of ``kind``; ``cut`` is the first half of the option's valid value
    (of the run when it has none)."""
    if kind in ("folder", "run"):
        return str(h / ("folder" if kind == "folder" else "run.h5"))
    if kind == "h5":
        return str(h / "h5.h5")
    src = Path(valid) if valid and Path(valid).is_file() else h / "run.h5"
    cut = h / f"cut-{src.name}"
    if not cut.exists():
        data = src.read_bytes()
        cut.write_bytes(data[: len(data) // 2])
    return str(cut)


def _argv(name: str, cmd, params: dict) -> list[str]:
    """The command line of ``params``: the arguments in their order, then the options."""
    argv = name.split()
    for p in cmd.params:
        if p.param_type_name == "argument" and params.get(p.name) is not None:
            v = params[p.name]
            argv += v if isinstance(v, list) else [v]
    for k, v in params.items():
        if k.startswith("-"):
            for one in v if isinstance(v, list) else [v]:
                argv += [k] if one is None else [k, one]
    return argv


def _listing(*folders: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder below ``folders`` (hidden ones too) with its size and mtime."""
    seen = {}
    for top in folders:
        for dirpath, dirnames, filenames in os.walk(top):
            for n in dirnames:
                seen[os.path.join(dirpath, n)] = (-1, 0)
            for n in filenames:
                st = os.stat(os.path.join(dirpath, n))
                seen[os.path.join(dirpath, n)] = (st.st_size, st.st_mtime_ns)
    return seen


class _Timeout:
    """A case still running after ``seconds`` is stopped as a Ctrl-C would stop it."""

    def __init__(self, seconds: int):
        self.seconds, self.fired = seconds, False

    def _fire(self, *_):
        self.fired = True
        raise KeyboardInterrupt

    def __enter__(self):
        self.old = signal.signal(signal.SIGALRM, self._fire)
        signal.alarm(self.seconds)
        return self

    def __exit__(self, *exc):
        signal.alarm(0)
        signal.signal(signal.SIGALRM, self.old)


_CLICK_CMDS = dict(_commands())


@pytest.mark.parametrize("name, key, hostile", list(_cases()))
def test_a_hostile_value_is_one_line_exit_2_and_leaves_nothing(fixtures, tmp_path, monkeypatch, name, key, hostile):
    f, h = fixtures["F"], fixtures["H"]
    c = tmp_path / "case"
    c.mkdir()
    monkeypatch.chdir(c)
    cmd = _CLICK_CMDS[name]
    p = next(q for q in cmd.params if _key(q) == key)
    params = {k: _fill(v, f, c) for k, v in BASE[name].items()}
    for k, v in WITH.get((name, key), {}).items():
        if v is None:
            params.pop(k, None)
        else:
            params[k] = _fill(v, f, c)
    if Path in _types(p):
        given = params.get(key)
        valid = given[0] if isinstance(given, list) else given
        if valid is None:
            valid = _fill(VALID.get(key), f, c)
        if valid is None and isinstance(p.default, (str, Path)) and Path(p.default).is_file():
            valid = str(p.default)
        value = _hostile_path(hostile, valid, h, c)
        if valid is not None and key not in OUTPUTS:
            from calib.data.files import path_kind

            if path_kind(value) == path_kind(valid):
                pytest.skip(f"{hostile} is the kind {key} takes")
    else:
        value = hostile
    params[key] = [value] if isinstance(params.get(key), list) else value
    argv = _argv(name, cmd, params)
    before = _listing(f, h, c)
    with _Timeout(CASE_TIMEOUT_S) as guard:
        res = runner.invoke(app, argv)
    said = " ".join(argv)
    assert not guard.fired, f"calib {said}: still running after {CASE_TIMEOUT_S} s (the work started)"
    assert res.exception is None or isinstance(res.exception, SystemExit), (
        f"calib {said}: {type(res.exception).__name__}: {res.exception}\n{res.output}")
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    if os.environ.get("SWEEP_LOG"):  # every case's command and answer, to read them through
        with open(os.environ["SWEEP_LOG"], "a", encoding="utf-8") as log:
            log.write(f"$ calib {said}\n[{res.exit_code}] {res.output}\n")
    assert "Traceback" not in res.output, f"calib {said}:\n{res.output}"
    text = " ".join(res.output.split())
    if name in CHECKERS:  # its verdict on the file is its output: every line a ✗ naming it
        assert res.exit_code in (1, 2) and lines and all(ln.startswith("✗ ") for ln in lines), (
            f"calib {said}: exit {res.exit_code}\n{res.output}")
    else:
        assert res.exit_code == 2, f"calib {said}: exit {res.exit_code}\n{res.output}"
        assert len(lines) == 1 and lines[0].startswith("error: "), f"calib {said}:\n{res.output}"
    named = key if key.startswith("-") else value
    assert named in text or value in text, f"calib {said}: the error names neither {named} nor {value}: {text}"
    assert _listing(f, h, c) == before, f"calib {said}: left on disk {set(_listing(f, h, c)) ^ set(before)}"
