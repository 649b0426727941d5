"""Reliability, round three (issue 26), the rest: outputs refused without --overwrite, the last
tracebacks, paths named as what they are, messages that mislead and help against behaviour —
each through the command line, with the exit code, the message and what is on disk after."""

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from calib.cli import app

ROOT = Path(__file__).resolve().parents[1]
TINY_GRID = ROOT / "procedures/lut/tiny.toml"
runner = CliRunner()


def _text(res) -> str:
    return " ".join(res.output.split())


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def physics(tmp_path_factory):
    """A physics file of the default bench (a small gain error), for calib lut."""
    from test_lut import ARRAY, MAGNET, gain_physics, physics_file

    return physics_file(tmp_path_factory.mktemp("phys") / "physics.json", gain_physics(ARRAY, MAGNET))


# ------------------------------------------------------------------ defect 4: study few-shot
@pytest.fixture
def no_study(monkeypatch):
    """The study itself is never run here: reaching it means the outputs were not refused."""
    import calib.studies.few_shot as fs

    def ran(*a, **kw):
        raise RuntimeError("the study started")

    monkeypatch.setattr(fs, "run_study", ran)


def _few_shot(tmp_path, *extra):
    return runner.invoke(app, ["study", "few-shot", "--quick", "--work", str(tmp_path / "w"),
                               "--figure", str(tmp_path / "f.png"), "--results", str(tmp_path / "r.md"), *extra])


def test_few_shot_refuses_an_existing_figure_without_overwrite(tmp_path, no_study):
    (tmp_path / "f.png").write_bytes(b"the tracked figure")
    res = _few_shot(tmp_path)
    assert res.exit_code == 2, res.output
    assert _text(res) == f"error: --figure {tmp_path / 'f.png'}: file exists; pass --overwrite to replace it"
    assert (tmp_path / "f.png").read_bytes() == b"the tracked figure"
    assert _listing(tmp_path) == ["f.png"]  # no work folder, no lock, no temp


def test_few_shot_refuses_a_run_in_work_and_a_results_section_without_overwrite(tmp_path, no_study):
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "test.h5").write_bytes(b"an earlier run")
    res = _few_shot(tmp_path)
    assert res.exit_code == 2
    assert _text(res) == f"error: --work {tmp_path / 'w' / 'test.h5'}: file exists; pass --overwrite to replace it"
    (tmp_path / "r.md").write_text("# Results\n\n<!-- few-shot study -->\nold\n<!-- /few-shot study -->\n")
    res = _few_shot(tmp_path)
    assert res.exit_code == 2
    assert _text(res) == (f"error: --results {tmp_path / 'r.md'}: has a few-shot section already; pass --overwrite "
                          "to replace it")
    assert _listing(tmp_path) == ["r.md", "w", "w/test.h5"]
    res = _few_shot(tmp_path, "--overwrite")  # allowed: the study starts
    assert isinstance(res.exception, RuntimeError) and str(res.exception) == "the study started"


# ------------------------------------------------------------------ defect 7: tracebacks
def test_bench_check_of_an_unplugged_real_bench_is_one_line_exit_3():
    res = runner.invoke(app, ["bench", "check", "--bench", "procedures/bench/real-template.toml"])
    assert res.exit_code == 3, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "error: --bench procedures/bench/real-template.toml: the bench could not be checked: ")
    assert "cannot open serial port" in lines[0]


@pytest.mark.parametrize("z, said", [("[-0.06, 0.0, 3]", "heights must be above the array (z > 0), got [-0.06, 0, 3]"),
                                     ("[0.08, 0.08, 3]", "expected [lo, hi, n] with lo < hi and whole n >= 2, got "
                                                         "[0.08, 0.08, 3]"),
                                     ("[0.06, 0.1, 0]", "expected [lo, hi, n] with lo < hi and whole n >= 2, got "
                                                        "[0.06, 0.1, 0]")])
def test_lut_refuses_a_grid_below_the_array_or_without_steps_by_its_key(tmp_path, physics, z, said):
    grid = tmp_path / "g.toml"
    grid.write_text(TINY_GRID.read_text().replace("z_m = [0.06, 0.14, 2]", f"z_m = {z}"))
    out = tmp_path / "luts" / "t.h5"
    res = runner.invoke(app, ["lut", "--physics", str(physics), "--grid", str(grid), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert _text(res) == f"error: {grid}: lut.z_m: {said}"  # plain numbers, not np.float64(…)
    assert _listing(tmp_path) == ["g.toml"]  # no .partial, no folder made


def test_lut_out_under_a_file_is_one_line(tmp_path, physics):
    (tmp_path / "FILE").write_text("x")
    res = runner.invoke(app, ["lut", "--physics", str(physics), "--grid", str(TINY_GRID),
                              "--out", str(tmp_path / "FILE" / "y.h5")])
    assert res.exit_code == 2, res.output
    assert _text(res) == f"error: --out {tmp_path / 'FILE' / 'y.h5'}: {tmp_path / 'FILE'} is a file, not a folder"
    assert _listing(tmp_path) == ["FILE"]


# ------------------------------------------------------------------ defect 10: help against behaviour
def test_lut_resume_with_overwrite_is_refused(tmp_path, physics):
    out = tmp_path / "t.h5"
    res = runner.invoke(app, ["lut", "--physics", str(physics), "--grid", str(TINY_GRID), "--out", str(out),
                              "--resume", "--overwrite"])
    assert res.exit_code == 2, res.output
    assert _text(res) == ("error: --resume continues <out>.partial and --overwrite starts the table again: "
                          "give one of them")
    assert os.listdir(tmp_path) == []


def test_lut_help_and_its_error_give_the_same_install():
    res = runner.invoke(app, ["lut", "--help"], env={"COLUMNS": "250"})
    assert "pip install -e '.[cluster]'" in res.output
    res = runner.invoke(app, ["benchmark", "lut", "--help"], env={"COLUMNS": "250"})
    assert "pip install -e '.[cluster]'" in res.output and "[default: no-ray]" in res.output


def test_study_short_help_is_a_whole_sentence():
    res = runner.invoke(app, ["study", "--help"], env={"COLUMNS": "250"})
    line = next(ln for ln in res.output.splitlines() if "few-shot" in ln)
    assert "(Fig." not in line and "ablation" in line


# ------------------------------------------------------------------ defects 7, 9: paths named as what they are
@pytest.fixture(scope="module")
def kinds(tmp_path_factory):
    """A run, a folder, a checkpoint and a TOML file, each to give where another kind is expected."""
    d = tmp_path_factory.mktemp("kinds")
    plan = d / "tiny.toml"
    s = (ROOT / "procedures/plans/test-120.toml").read_text()
    for a, b in (("x_m = [-0.072, 0.072, 5]", "x_m = [-0.04, 0.04, 2]"), ("y_m = [-0.075, 0.075, 6]", "y_m = [-0.04, 0.04, 2]"),
                 ("z_m = [0.07, 0.13, 4]", "z_m = [0.08, 0.1, 2]"), ("samples_per_config = 50", "samples_per_config = 5"),
                 ("background_samples = 50", "background_samples = 5")):
        s = s.replace(a, b)
    plan.write_text(s)
    run = d / "run.h5"
    assert runner.invoke(app, ["simulate", "--plan", str(plan), "--out", str(run)]).exit_code == 0
    (d / "DIR").mkdir()
    ck = d / "model.pt"
    ck.write_bytes((ROOT / "calib/sim/priors/sim-plain.pt").read_bytes())
    return {"run": run, "dir": d / "DIR", "ck": ck, "plan": plan, "root": d}


def test_path_kind_names_each_kind(kinds, tmp_path):
    from calib.data.files import path_kind

    (tmp_path / "p.json").write_text('{"schema": "pirnet-subset/1"}')
    (tmp_path / "t.txt").write_text("just words [")
    assert path_kind(kinds["dir"]) == "a folder"
    assert path_kind(tmp_path / "none") == "no such file"
    assert path_kind(kinds["ck"]) == "a PyTorch checkpoint"
    assert path_kind(kinds["run"]) == "an HDF5 file (schema pirnet-calib/1)"
    assert path_kind(tmp_path / "p.json") == "a JSON file (schema pirnet-subset/1)"
    assert path_kind(kinds["plan"]) == "a TOML file"
    assert path_kind(tmp_path / "t.txt") == "a text file"


@pytest.mark.parametrize("which, said", [("ck", "a PyTorch checkpoint"), ("dir", "a folder"), ("plan", "a TOML file")])
def test_localize_lut_names_what_it_was_given(kinds, which, said):
    p = kinds[which]
    res = runner.invoke(app, ["localize", str(kinds["run"]), "--method", "lut", "--lut", str(p)])
    assert res.exit_code == 2
    assert _text(res) == f"error: --lut {p}: {said}, not a lookup table of calib lut (HDF5)"
    assert "signature" not in res.output


@pytest.mark.parametrize("which, said", [("ck", "a PyTorch checkpoint"), ("run", "an HDF5 file (schema pirnet-calib/1)")])
def test_accept_physics_names_what_it_was_given(kinds, tmp_path, which, said):
    p = kinds[which]
    res = runner.invoke(app, ["accept", str(kinds["run"]), "--physics", str(p), "--out", str(tmp_path / "rep")])
    assert res.exit_code == 2
    assert _text(res).endswith(f"error: --physics {p}: {said}, not a pirnet-physics/1 file (JSON)")
    assert "fitted on every configuration" not in res.output
    assert os.listdir(tmp_path) == []  # the report folder it made is taken back


def test_register_from_diagnosis_of_a_folder_says_folder(kinds, tmp_path):
    res = runner.invoke(app, ["register", "from-diagnosis", str(kinds["dir"]), "--bench",
                              str(ROOT / "procedures/bench/sim.toml"), "--out", str(tmp_path / "b.toml")])
    assert res.exit_code == 2
    assert _text(res) == f"error: {kinds['dir']}: a folder, not a physics.json of calib diagnose"
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("extra", [[], ["--resume"], ["--overwrite"]])
def test_collect_out_a_folder_is_said_once(kinds, extra):
    res = runner.invoke(app, ["collect", "--plan", str(kinds["plan"]), "--out", str(kinds["dir"]), *extra])
    assert res.exit_code == 2
    assert _text(res) == f"error: --out {kinds['dir']}: is a folder; give a file name"
    assert os.listdir(kinds["dir"]) == []


def test_a_toml_option_given_a_run_names_it(kinds):
    res = runner.invoke(app, ["simulate", "--plan", str(kinds["run"]), "--out", str(kinds["root"] / "x.h5")])
    assert res.exit_code == 2
    assert _text(res) == f"error: {kinds['run']}: an HDF5 file (schema pirnet-calib/1), not a TOML file"
    assert not (kinds["root"] / "x.h5").exists()


def test_collect_stopped_hint_quotes_paths_with_spaces(kinds, tmp_path, monkeypatch):
    import calib.bench.collect as collect_mod
    from calib.bench.devices.robot.faults import RobotFault

    def unplugged(*a, **kw):
        raise RobotFault("the arm is not answering")

    monkeypatch.setattr(collect_mod, "open_bench", unplugged)
    plan = tmp_path / "my plan.toml"
    plan.write_text(kinds["plan"].read_text())
    out = tmp_path / "my runs" / "r.h5"
    res = runner.invoke(app, ["collect", "--plan", str(plan), "--out", str(out)])
    assert res.exit_code == 3, res.output
    assert f"--plan '{plan}' --out '{out}' --resume" in _text(res)


# ------------------------------------------------------------------ defect 10: options no longer ignored, help as it runs
def test_register_tracker_array_refuses_hand_eye_options_with_probe(tmp_path):
    for option, value in (("--poses", "10"), ("--max-tilt-deg", "20")):
        res = runner.invoke(app, ["register", "tracker-array", "--bench", str(ROOT / "procedures/bench/sim.toml"),
                                  "--out", str(tmp_path / "b.toml"), "--method", "probe", option, value])
        assert res.exit_code == 2, res.output
        assert _text(res) == f"error: {option} is for --method hand-eye; --method probe measures the fiducials"
        assert os.listdir(tmp_path) == []


def test_diagnose_quick_without_self_test_is_refused(kinds, tmp_path):
    res = runner.invoke(app, ["diagnose", str(kinds["run"]), "--quick", "--out", str(tmp_path / "d")])
    assert res.exit_code == 2
    assert _text(res) == ("error: --quick makes --self-test's cases fewer and smaller; a DATASET is diagnosed in "
                          "full: drop --quick, or add --self-test")
    assert os.listdir(tmp_path) == []


def test_diagnose_bench_help_names_the_key():
    res = runner.invoke(app, ["diagnose", "--help"], env={"COLUMNS": "250"})
    assert "tracker.sigma_m (its [tracker] table)" in res.output


def test_select_out_dash_is_standard_output(kinds, tmp_path, monkeypatch):
    import json

    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["select", str(kinds["run"]), "--fraction", "0.5", "--out", "-"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["schema"] == "pirnet-subset/1" and len(doc["train"]) + len(doc["val"]) == 4
    assert "wrote standard output: 3 training + 1 validation of 8 configurations" in " ".join(res.stderr.split())
    assert os.listdir(tmp_path) == []  # no file named -


def test_export_of_a_stream_only_file_is_refused(tmp_path):
    stream = tmp_path / "s.h5"
    res = runner.invoke(app, ["simulate", "--plan", str(ROOT / "procedures/trajectories/hold.toml"), "--out", str(stream)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["export", str(stream), "--out", str(tmp_path / "x" / "s.csv")])
    assert res.exit_code == 2
    assert _text(res).endswith(f"error: {stream}: a stream recording (/stream) with no configuration: calib export "
                               "writes a run's configurations and cannot export a stream; nothing written")
    assert "0 configurations" not in res.output
    assert os.listdir(tmp_path) == ["s.h5"]  # the folder it made taken back, no table, no mapping


def test_benchmark_tracking_says_how_long_it_takes(monkeypatch):
    import calib.studies.tracking_benchmark as tb

    def ran(*a, **kw):
        raise RuntimeError("the benchmark started")

    monkeypatch.setattr(tb, "benchmark_tracking", ran)
    res = runner.invoke(app, ["benchmark", "tracking"])
    assert isinstance(res.exception, RuntimeError)
    assert res.output.startswith("benchmarking the tracking: about 5–7 minutes on 2 cores")
    res = runner.invoke(app, ["benchmark", "tracking", "--help"], env={"COLUMNS": "250"})
    assert "About 5–7 minutes on 2 cores" in res.output


def test_demo_help_says_what_it_does_and_how_long():
    res = runner.invoke(app, ["demo", "--help"], env={"COLUMNS": "250"})
    text = _text(res)
    assert "About 1½–2 minutes on 2 cores" in text and "5–8" not in text
    assert "collect a training and a validation run" in text


def test_a_lock_temp_left_by_a_killed_writer_is_removed_by_the_next_run(kinds, tmp_path):
    """A writer killed while making its lock leaves the lock's temp; the next run removes it."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    left = tmp_path / f"..s.h5.lock.{p.pid}.abcd1234.tmp"
    left.write_text(f"{p.pid} calib simulate\n")
    res = runner.invoke(app, ["simulate", "--plan", str(kinds["plan"]), "--out", str(tmp_path / "s.h5")])
    assert res.exit_code == 0, res.output
    assert os.listdir(tmp_path) == ["s.h5"]
