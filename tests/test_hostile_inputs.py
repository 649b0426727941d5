"""What the hostile sweep (tests/test_hostile_sweep.py, slow) found, one test per kind of
defect, through the command line: the exit code, the one line and what is on disk after.

- a usage error (a value out of its range, not a number, a missing option) is one line,
  ``error: …``, exit 2, like every other error (it was click's boxed usage text);
- an input is checked by its kind before the outputs are made and before any work
  (``calib accept``, ``calib study paper-recipe``, ``calib study few-shot``, ``calib benchmark
  tracking``: a folder made and said, then the error; a traceback; the work started);
- a file cut short is named so (a truncated HDF5 file, a truncated checkpoint), never with
  h5py's words.
"""

import os
import shutil
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from calib.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _text(res) -> str:
    return " ".join(res.output.split())


def _one_line(res) -> str:
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    return _text(res)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A dataset (pirnet-calib/1 attributes only: every check here comes before it is read), a
    checkpoint, each cut in half, and a folder."""
    d = tmp_path_factory.mktemp("hostile")
    run = d / "run.h5"
    with h5py.File(run, "w") as f:
        f.attrs["schema"] = "pirnet-calib/1"
        f["pad"] = list(range(2000))
    ck = d / "model.pt"
    shutil.copy(ROOT / "calib/sim/priors/sim-plain.pt", ck)
    for src in (run, ck):
        data = src.read_bytes()
        (d / f"cut-{src.name}").write_bytes(data[: len(data) // 2])
    (d / "DIR").mkdir()
    return d


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# ------------------------------------------------------------------ usage errors: one line
@pytest.mark.parametrize("argv, said", [
    (["bench", "check", "--frames", "0"], "error: Invalid value for '--frames': Input should be greater than or equal "
                                          "to 2 (root bench check -h for help)"),
    (["simulate", "--seed", "nan", "--out", "{tmp}/s.h5"], "error: Invalid value for '--seed': Input should be a "
                                                           "valid integer"),
    (["localize"], "error: Missing argument 'dataset'. (root localize -h for help)"),
    (["simulate", "--bogus"], "error: No such option: --bogus"),
])
def test_a_usage_error_is_one_line_exit_2(tmp_path, argv, said):
    res = runner.invoke(app, [a.format(tmp=tmp_path) for a in argv])
    assert res.exit_code == 2
    assert _one_line(res).startswith(said)
    assert "Usage:" not in res.output and "╭" not in res.output
    assert os.listdir(tmp_path) == []


def test_a_group_without_its_command_still_shows_its_help():
    res = runner.invoke(app, ["benchmark"])
    assert "Usage:" in res.output and "paradigms" in res.output and "error:" not in res.output


# ------------------------------------------------------------------ inputs by kind, before outputs and work
@pytest.mark.parametrize("option, which, said", [
    ("--model", "run.h5", "an HDF5 file (schema pirnet-calib/1), not a PIRNet checkpoint of calib finetune"),
    ("--model", "cut-model.pt", "a truncated or damaged PyTorch checkpoint, not a PIRNet checkpoint of calib finetune"),
    ("--lut", "DIR", "a folder, not a lookup table of calib lut (HDF5)"),
    ("--resnet", "cut-run.h5", "a truncated HDF5 file"),
])
def test_accept_checks_its_material_before_it_makes_its_report_folder(files, tmp_path, option, which, said):
    args = ["accept", str(files / "run.h5"), "--out", str(tmp_path / "rep")]
    if option != "--model":
        args += ["--model", str(files / "model.pt")]
    res = runner.invoke(app, [*args, option, str(files / which)])
    assert res.exit_code == 2
    assert _one_line(res).startswith(f"error: {option} {files / which}: {said}")
    assert "made the folder" not in res.output
    assert os.listdir(tmp_path) == []


def test_accept_names_a_truncated_dataset_before_any_folder_is_made(files, tmp_path):
    res = runner.invoke(app, ["accept", str(files / "cut-run.h5"), "--model", str(files / "model.pt"),
                              "--out", str(tmp_path / "rep")])
    assert res.exit_code == 2
    assert _one_line(res).startswith(f"error: {files / 'cut-run.h5'}: truncated HDF5 file (")
    assert os.listdir(tmp_path) == []


@pytest.fixture
def no_work(monkeypatch):
    """The studies and the benchmark are never run here: reaching them means an input passed."""
    import calib.studies.few_shot as fs
    import calib.studies.paper_recipe as pr
    import calib.studies.tracking_benchmark as tb

    def started(*a, **kw):
        raise RuntimeError("the work started")

    monkeypatch.setattr(tb, "benchmark_tracking", started)
    monkeypatch.setattr(fs, "run_study", started)
    monkeypatch.setattr(pr, "run_study", started)


@pytest.mark.parametrize("option, which, said", [
    ("--model", "DIR", "a folder, not a PIRNet checkpoint of calib finetune"),
    ("--lut", "cut-run.h5", "a truncated HDF5 file ("),
    ("--physics", "run.h5", "an HDF5 file (schema pirnet-calib/1), not a pirnet-physics/1 file (JSON)"),
])
def test_benchmark_tracking_checks_its_material_before_it_starts(files, tmp_path, no_work, option, which, said):
    res = runner.invoke(app, ["benchmark", "tracking", "--json", str(tmp_path / "b.json"), option, str(files / which)])
    assert res.exit_code == 2, res.output
    assert _one_line(res).startswith(f"error: {option} {files / which}: {said}")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("study, out", [("paper-recipe", "--out"), ("few-shot", "--work")])
@pytest.mark.parametrize("which, said", [("DIR", "a folder, not a TOML file"),
                                         ("run.h5", "an HDF5 file (schema pirnet-calib/1), not a TOML file")])
def test_a_study_checks_its_bench_before_it_makes_its_folder(files, tmp_path, no_work, study, out, which, said):
    args = ["study", study, "--quick", out, str(tmp_path / "w"), "--bench", str(files / which)]
    if study == "few-shot":
        args += ["--figure", str(tmp_path / "f.png")]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert _one_line(res) == f"error: {files / which}: {said}"
    assert os.listdir(tmp_path) == []


def test_few_shot_refuses_a_results_file_that_is_not_markdown(files, tmp_path, no_work):
    res = runner.invoke(app, ["study", "few-shot", "--quick", "--work", str(tmp_path / "w"), "--figure",
                              str(tmp_path / "f.png"), "--results", str(files / "run.h5")])
    assert res.exit_code == 2, res.output
    assert _one_line(res) == (f"error: --results {files / 'run.h5'}: an HDF5 file (schema pirnet-calib/1), "
                              "not a Markdown file")
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------ a file cut short, named so
def test_path_kind_names_a_truncated_file(files):
    from calib.data.files import path_kind

    size = (files / "run.h5").stat().st_size
    assert path_kind(files / "cut-run.h5") == f"a truncated HDF5 file ({size // 2} of its {size} bytes)"
    assert path_kind(files / "cut-model.pt") == "a truncated or damaged PyTorch checkpoint"
    assert path_kind(files / "model.pt") == "a PyTorch checkpoint"



# ------------------------------------------------------------------ a folder named as a folder
@pytest.mark.parametrize("argv, said", [
    (["import", "{DIR}", "--mapping", str(ROOT / "procedures/import/long-csv.toml"), "--out", "{tmp}/x.h5"],
     "error: {DIR}: a folder, not a CSV/TSV table"),  # was IsADirectoryError's words
    (["register", "robot-array", "--bench", "{DIR}", "--out", "{tmp}/b.toml"],
     "error: --bench {DIR}: a folder, not a bench file (TOML)"),  # was 'no such file'
])
def test_a_folder_given_for_a_file_is_said_to_be_a_folder(files, tmp_path, argv, said):
    fill = {"DIR": files / "DIR", "tmp": tmp_path}
    res = runner.invoke(app, [a.format(**fill) for a in argv])
    assert res.exit_code == 2
    assert _one_line(res) == said.format(**fill)
    assert os.listdir(tmp_path) == [] and os.listdir(files / "DIR") == []
