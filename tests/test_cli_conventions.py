"""The conventions every `calib` command keeps (README "Commands"): outputs checked before the
work, a missing folder made and said, `-` as standard output for text, the umask's mode,
options with declared ranges and unit suffixes, the dataset as the first argument, and
dependency ranges that admit the pinned set CI installs."""

import json
import os
import re
import stat
import tomllib
import typing
from pathlib import Path

import pytest
import typer
from packaging.requirements import Requirement
from typer.testing import CliRunner

from calib.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _commands():
    """Every leaf command of the CLI, with its full name."""
    def walk(cmd, name):  # typer carries its own click: duck-typed, not isinstance(click.Group)
        if hasattr(cmd, "commands"):
            for sub_name, sub in cmd.commands.items():
                yield from walk(sub, f"{name} {sub_name}".strip())
        else:
            yield name, cmd

    yield from walk(typer.main.get_command(app), "")


def _is_option(p) -> bool:
    return p.param_type_name == "option"


def _numeric(p) -> bool:
    """An int or float option (Optional[...] included; bool flags excluded)."""
    ann = p.type_descriptor.annotation
    types = [a for a in typing.get_args(ann) if a is not type(None)] or [ann]
    return any(t in (int, float) for t in types)


@pytest.fixture(scope="module")
def tiny_plan(tmp_path_factory):
    """An 8-configuration plan with 5 readings per burst: a real plan, seconds to simulate."""
    s = (ROOT / "procedures/plans/test-120.toml").read_text()
    for a, b in (("x_m = [-0.072, 0.072, 5]", "x_m = [-0.04, 0.04, 2]"), ("y_m = [-0.075, 0.075, 6]", "y_m = [-0.04, 0.04, 2]"),
                 ("z_m = [0.07, 0.13, 4]", "z_m = [0.08, 0.1, 2]"), ("samples_per_config = 50", "samples_per_config = 5"),
                 ("background_samples = 50", "background_samples = 5")):
        assert a in s
        s = s.replace(a, b)
    p = tmp_path_factory.mktemp("plan") / "tiny.toml"
    p.write_text(s)
    return p


@pytest.fixture(scope="module")
def tiny_run(tiny_plan, tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "run.h5"
    r = runner.invoke(app, ["simulate", "--out", str(path), "--plan", str(tiny_plan), "--seed", "1"])
    assert r.exit_code == 0, r.output
    return path


def test_every_numeric_option_declares_its_range():
    """One way to declare numeric options: a click range on each, so out-of-range values are
    refused by the option's own name (the Why list: --frames 0, --seed -1, --epochs -3 …)."""
    missing = []
    for name, cmd in _commands():
        for p in cmd.params:
            if _is_option(p) and not p.hidden and _numeric(p) and p.min is None and p.max is None:
                missing.append(f"calib {name} {p.opts[0]}")
    assert not missing, f"numeric options without a declared range: {missing}"


UNIT_WORDS = {"-mm": r"\bmm\b", "-ut": r"µT|\buT\b", "-deg": r"°|\bdeg(rees)?\b"}


def test_options_in_display_units_say_so_in_their_names():
    """The README's unit rule: an option whose value is in mm, µT or degrees ends in -mm, -ut,
    -deg, and one that ends so says the unit in its help; every other quantity is SI."""
    wrong = []
    for name, cmd in _commands():
        for p in cmd.params:
            if not _is_option(p) or p.is_flag:
                continue
            long = max(p.opts, key=len)
            help_text = p.help or ""
            value_unit = re.search(r"\((mm|µT|uT|°|deg|degrees)\)|\bin (mm|µT|degrees)\b", help_text)
            suffix = next((s for s in UNIT_WORDS if long.endswith(s)), None)
            if value_unit and suffix is None:
                wrong.append(f"calib {name} {long}: takes {value_unit.group(0)} but its name has no unit suffix")
            if suffix and not re.search(UNIT_WORDS[suffix], help_text):
                wrong.append(f"calib {name} {long}: its name says {suffix} but its help does not")
    assert not wrong, wrong
    assert any(max(p.opts, key=len) == "--tracker-sigma-mm" for _, c in _commands() for p in c.params
               if _is_option(p))  # the rule is exercised, not vacuous


def test_pyproject_ranges_admit_the_pinned_set_ci_installs():
    """pyproject declares compatible ranges (installable beside a lab's other tools);
    constraints.txt pins CI's exact set; every pin must lie inside its range."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    reqs += [Requirement(r) for extra in project["optional-dependencies"].values() for r in extra]
    for r in reqs:
        assert r.specifier, f"{r.name}: no version range declared"
        assert not any(s.operator == "==" for s in r.specifier), f"{r}: an exact pin belongs in constraints.txt"
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not an exact pin"
            pins[name.lower().replace("_", "-")] = version
    checked = 0
    for r in reqs:
        key = r.name.lower().replace("_", "-")
        if key in pins:
            assert r.specifier.contains(pins[key], prereleases=True), \
                f"constraints.txt pins {r.name}=={pins[key]}, outside pyproject's {r.specifier}"
            checked += 1
    core = {Requirement(r).name.lower() for r in project["dependencies"]}
    assert core <= set(pins), f"constraints.txt does not pin {sorted(core - set(pins))}"
    assert checked >= len(core)


def test_a_missing_output_folder_is_made_and_said_and_files_get_the_umask_mode(tiny_plan, tiny_run, tmp_path):
    """simulate, collect, select, localize (--out, --json) make a missing folder and say so
    (no silent mkdir, no traceback), and the files get the permissions the umask gives."""
    old = os.umask(0o002)
    try:
        cases = [
            (["simulate", "--plan", str(tiny_plan), "--out", str(tmp_path / "a" / "s.h5")], tmp_path / "a" / "s.h5"),
            (["collect", "--plan", str(tiny_plan), "--out", str(tmp_path / "b" / "c.h5")], tmp_path / "b" / "c.h5"),
            (["select", str(tiny_run), "--fraction", "1", "--out", str(tmp_path / "c" / "s.json")], tmp_path / "c" / "s.json"),
            (["localize", str(tiny_run), "--out", str(tmp_path / "d" / "p.h5")], tmp_path / "d" / "p.h5"),
            (["localize", str(tiny_run), "--json", str(tmp_path / "e" / "f" / "l.json")], tmp_path / "e" / "f" / "l.json"),
            (["export", str(tiny_run), "--out", str(tmp_path / "g" / "r.csv")], tmp_path / "g" / "r.csv"),
            (["import", str(tmp_path / "g" / "r.csv"), "--mapping", str(tmp_path / "g" / "r.csv.mapping.toml"),
              "--out", str(tmp_path / "h" / "r.h5")], tmp_path / "h" / "r.h5"),
        ]
        for args, made in cases:
            r = runner.invoke(app, args)
            assert r.exit_code == 0, (args, r.output)
            assert f"note: made the folder {made.parent}" in r.output, (args, r.output)
            assert stat.S_IMODE(made.stat().st_mode) == 0o664, args  # 0666 & ~umask, not a temp file's 0600
    finally:
        os.umask(old)


def test_an_output_under_a_file_is_refused_before_any_work(tiny_run, tmp_path):
    blocker = tmp_path / "notafolder"
    blocker.write_text("x")
    r = runner.invoke(app, ["localize", str(tiny_run), "--json", str(blocker / "l.json")])
    assert r.exit_code == 2 and "is a file, not a folder" in r.output and "Traceback" not in r.output
    assert "position error" not in r.output


def test_outputs_are_all_checked_before_any_folder_is_made_or_work_done(tiny_run, tmp_path):
    """--out in a new folder and an existing --json: refused, and the new folder not made."""
    js = tmp_path / "l.json"
    js.write_text("keep")
    r = runner.invoke(app, ["localize", str(tiny_run), "--out", str(tmp_path / "new" / "p.h5"), "--json", str(js)])
    assert r.exit_code == 2 and "file exists; pass --overwrite" in r.output
    assert not (tmp_path / "new").exists() and js.read_text() == "keep"


def test_collect_needs_out_and_refuses_an_existing_one_before_connecting(tiny_plan, tiny_run):
    r = runner.invoke(app, ["collect", "--plan", str(tiny_plan)])
    assert r.exit_code == 2 and "--out" in r.output  # a new run is named by the user
    before = tiny_run.read_bytes()
    r = runner.invoke(app, ["collect", "--plan", str(tiny_plan), "--out", str(tiny_run)])
    # a simulated run is not one calib collect can continue: --overwrite is the one way on
    assert r.exit_code == 2 and f"--out {tiny_run}: file exists; pass --overwrite" in r.output
    assert "calib collect did not write it" in r.output and "--resume" not in r.output
    assert "collecting" not in r.output and tiny_run.read_bytes() == before


def test_benchmark_solver_prints_a_table_and_json_dash_is_stdout(tmp_path):
    r = runner.invoke(app, ["benchmark", "solver", "--frames", "20", "--single", "5", "--json", "-"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)  # the indented document alone on stdout: no raw line, no table
    assert isinstance(doc, dict) and not (tmp_path / "-").exists() and not Path("-").exists()
    assert "our LM vs scipy" in r.output  # the table, on stderr
    js = tmp_path / "b.json"
    js.write_text("keep")
    r = runner.invoke(app, ["benchmark", "solver", "--frames", "20", "--single", "5", "--json", str(js)])
    assert r.exit_code == 2 and "--overwrite" in r.output and js.read_text() == "keep"


@pytest.mark.parametrize("command", [["finetune", "--fraction", "0.5"], ["train-resnet", "--fraction", "0.5", "--out", "X"],
                                     ["benchmark", "paradigms"]])
def test_the_dataset_is_the_first_argument_everywhere(command, tiny_run, tmp_path):
    """finetune, train-resnet and benchmark paradigms take DATASET like every other command;
    --data (the old spelling) is still read, but not both at once, and none is refused."""
    args = [str(tmp_path / "x.pt") if a == "X" else a for a in command]
    r = runner.invoke(app, [*args, "--help"])
    assert "DATASET" in r.output
    r = runner.invoke(app, [*args, str(tiny_run), "--data", str(tiny_run)])
    assert r.exit_code == 2 and "give the dataset once" in r.output
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "give the DATASET" in r.output
    assert not (tmp_path / "x.pt").exists()


def test_a_folder_made_for_an_output_is_taken_back_when_an_input_is_malformed(tmp_path):
    """The outputs are checked (and their folder made) before the work; an input found
    malformed once read still ends in one line, and leaves no empty folder behind — while a
    folder that existed before is never touched."""
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    keep = tmp_path / "keep"
    keep.mkdir()
    r = runner.invoke(app, ["accept", str(bad), "--out", str(keep / "a" / "b")])
    assert r.exit_code == 2 and "not an HDF5 file" in r.output
    assert keep.is_dir() and list(keep.iterdir()) == []


def test_every_error_a_user_can_act_on_has_the_one_base():
    """The command line catches one class (calib.errors.CalibError) and exits with its code:
    each step's errors derive from it, so none escapes as a traceback."""
    from calib.accept.run import AcceptanceError
    from calib.config.loader import ProcedureError
    from calib.data.dataset import DatasetError
    from calib.data.files import OutputError
    from calib.data.subsets import SubsetError
    from calib.diagnosis.files import PhysicsFileError
    from calib.diagnosis.run import DiagnoseError
    from calib.errors import CalibError, UserError
    from calib.localize import MethodError
    from calib.lut.grid import LUTError
    from calib.register import RegistrationError

    for cls in (AcceptanceError, ProcedureError, DatasetError, OutputError, SubsetError, PhysicsFileError,
                DiagnoseError, UserError, LUTError, MethodError, RegistrationError):
        assert issubclass(cls, CalibError) and cls.exit_code == 2, cls
    # those that were ValueErrors still are, for the callers that catch them as such
    assert all(issubclass(c, ValueError) for c in (AcceptanceError, SubsetError, DiagnoseError, MethodError))
