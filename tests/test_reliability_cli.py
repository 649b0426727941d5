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
