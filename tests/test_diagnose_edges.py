"""calib diagnose at its edges (issue 12): outputs checked before any work (--overwrite, the
folder made and said), --folds against the configurations there are, progress as plain lines
where stderr is not a terminal, and one verdict word per effect in the table and report.html."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace

import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses
from calib.config.sim import EffectConfig
from calib.diagnosis.selftest import BASE
from calib.sim.simulate import simulate_dataset
from pirnet.geometry import SensorArray

runner = CliRunner()
WIDE = {"COLUMNS": "200"}  # the table's rows on one line each
OUTPUTS = ("diagnosis.json", "physics.json", "report.html")
# a large gain spread and a small magnet offset: the offset is too small to be significant on
# its own beside the gains (they dominate the residual) but significant once they are fitted,
# so the selection takes it although the effect-alone test does not
EFFECTS = {"sensor_gain": {"sigma": 0.05}, "magnet_offset": {"sigma_m": 3e-4}}


def _simulate(path, plan_seed: int) -> None:
    cfg = load_bench()
    arr = cfg.array
    array = SensorArray.grid(3, 3, 0.04, sensor_model=arr.sensor_model, full_scale_T=arr.full_scale_T,
                             lsb_T=arr.lsb_T)
    cfg = replace(cfg, array=array, sim=replace(cfg.sim, seed=41, effects=EffectConfig(set(BASE) | set(EFFECTS),
                                                                                        EFFECTS)))
    poses = grid_plan_poses((-0.04, 0.04, 3), (-0.04, 0.04, 3), (0.045, 0.09, 3), 1, (30.0, 150.0), seed=plan_seed)
    plan = Plan("edges", poses, samples_per_config=4, settle_s=0.1, background=("before",), background_samples=20)
    simulate_dataset(str(path), cfg, plan)  # 27 configurations


@pytest.fixture(scope="module")
def diagnosed(tmp_path_factory):
    """Two small runs of one bench, and the first diagnosed into a folder that did not exist."""
    tmp = tmp_path_factory.mktemp("edges")
    a, b = tmp / "run.h5", tmp / "other.h5"
    _simulate(a, 5)
    _simulate(b, 9)
    out = tmp / "new" / "diag"
    res = runner.invoke(app, ["diagnose", str(a), "--out", str(out)], env=WIDE)
    assert res.exit_code == 0, res.output
    return a, b, out, res


def _state(folder):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def _one_line(res) -> str:
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    return lines[0]


def test_a_missing_folder_is_made_and_said_and_progress_is_plain_lines_off_a_terminal(diagnosed):
    _, _, out, res = diagnosed
    err = res.stderr
    assert err.count(f"note: made the folder {out}") == 1
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    # stderr is not a terminal here: the spinner would draw nothing, so each stage is one line
    stages = [ln for ln in err.splitlines() if ln.startswith("diagnosing: ")]
    assert stages[0] == "diagnosing: where the gap lies"
    assert "diagnosing: fitting sensor_gain" in stages
    assert stages[-1] == "diagnosing: refitting the selected effects on every configuration"
    assert len(stages) == len(set(stages))  # once each, not per tick
    note, first, wrote = (err.index(s) for s in ("note: made the folder", stages[0], "wrote "))
    assert note < first < wrote


def test_existing_outputs_are_refused_before_any_work(diagnosed, tmp_path):
    a, b, out, _ = diagnosed
    there = tmp_path / "there"
    shutil.copytree(out, there)
    before = _state(there)
    for args in ([str(a)], [str(a), str(b)]):  # one run, and several runs jointly
        res = runner.invoke(app, ["diagnose", *args, "--out", str(there)])
        assert res.exit_code == 2
        assert _one_line(res) == (f"error: --out {there}: diagnosis.json, physics.json, report.html exist; "
                                  "pass --overwrite to replace them")
        assert _state(there) == before  # nothing written, nothing replaced
    # one output there is enough to refuse; the others are not written either
    (there / "diagnosis.json").unlink()
    (there / "physics.json").unlink()
    res = runner.invoke(app, ["diagnose", str(a), "--out", str(there)])
    assert res.exit_code == 2
    assert _one_line(res) == f"error: --out {there}: report.html exists; pass --overwrite to replace it"
    assert sorted(p.name for p in there.iterdir()) == ["report.html"]
    # a file where the folder would be, or above it
    res = runner.invoke(app, ["diagnose", str(a), "--out", str(there / "report.html" / "sub")])
    assert res.exit_code == 2 and "is a file, not a folder" in _one_line(res)


def test_overwrite_replaces_every_output_atomically(diagnosed, tmp_path):
    a, _, out, _ = diagnosed
    there = tmp_path / "there"
    shutil.copytree(out, there)
    for p in there.iterdir():
        p.write_text("old")
    before = _state(there)
    res = runner.invoke(app, ["diagnose", str(a), "--out", str(there), "--overwrite"])
    assert res.exit_code == 0, res.output
    after = _state(there)
    assert sorted(after) == sorted(OUTPUTS)  # no temporary file left beside them
    for name in OUTPUTS:
        assert after[name][0] != b"old" and after[name][1] != before[name][1]
    assert json.loads((there / "diagnosis.json").read_text())["schema"] == "pirnet-diagnosis/1"
    assert "made the folder" not in res.stderr


def test_the_self_test_refuses_its_existing_output_before_running(tmp_path):
    there = tmp_path / "st"
    there.mkdir()
    (there / "self-test.json").write_text("keep")
    before = _state(there)
    res = runner.invoke(app, ["diagnose", "--self-test", "--quick", "--out", str(there)])
    assert res.exit_code == 2
    assert _one_line(res) == f"error: --out {there}: self-test.json exists; pass --overwrite to replace it"
    assert _state(there) == before


def test_folds_are_checked_against_the_configurations_before_the_work(diagnosed, tmp_path):
    a, b, _, _ = diagnosed
    out = tmp_path / "never"
    res = runner.invoke(app, ["diagnose", str(a), "--folds", "500", "--out", str(out)])
    assert res.exit_code == 2
    line = _one_line(res)
    assert "--folds 500" in line and f"the 27 configurations of {a}" in line
    assert "at most 13 folds" in line and "at least 2 configurations" in line
    assert not out.exists()
    # with --subset: the subset's configurations count
    sub = tmp_path / "sub.json"
    assert runner.invoke(app, ["select", str(a), "--fraction", "0.3", "--out", str(sub)]).exit_code == 0
    n = len(json.loads(sub.read_text())["train"]) + len(json.loads(sub.read_text())["val"])
    res = runner.invoke(app, ["diagnose", str(a), "--subset", str(sub), "--folds", str(n // 2 + 1),
                              "--out", str(out)])
    assert res.exit_code == 2
    line = _one_line(res)
    assert f"the {n} configurations of {sub}" in line and f"at most {n // 2} folds" in line
    assert not out.exists()
    # too few for the default 3 folds, or for any
    tiny = tmp_path / "tiny.json"
    assert runner.invoke(app, ["select", str(a), "--fraction", "0.1", "--out", str(tiny)]).exit_code == 0
    res = runner.invoke(app, ["diagnose", str(a), "--subset", str(tiny), "--out", str(out)])
    assert res.exit_code == 2 and "--folds 3" in _one_line(res) and not out.exists()
    # several runs: the folds are the runs, so --folds is refused rather than ignored
    res = runner.invoke(app, ["diagnose", str(a), str(b), "--folds", "2", "--out", str(out)])
    assert res.exit_code == 2
    line = _one_line(res)
    assert "--folds 2" in line and "the folds are the runs" in line
    assert not out.exists()


def _table_words(stdout: str) -> dict[str, str]:
    words = {}
    for ln in stdout.splitlines():
        cells = [c.strip() for c in ln.split("│")]
        if len(cells) > 3 and re.fullmatch(r"[a-z_]+", cells[1]):
            words[cells[1]] = cells[2]
    return words


def test_the_table_and_the_report_say_the_same_word_for_each_effect(diagnosed):
    _, _, out, res = diagnosed
    rep = json.loads((out / "diagnosis.json").read_text())
    effects = {e["name"]: e for e in rep["effects"]}
    # the case at issue: selected by the fit, not significant on its own
    odd = [n for n, e in effects.items() if e.get("selected") and not e["significant"]]
    assert "magnet_offset" in odd, rep["selected"]
    html = (out / "report.html").read_text()
    in_html = dict(re.findall(r"<tr[^>]*><td>([a-z_]+)</td><td>([^<]*)</td>", html))
    in_table = _table_words(res.stdout)
    assert set(in_table) == set(in_html) == set(effects)
    for name, e in effects.items():
        assert in_table[name] == in_html[name] == e["verdict"], name
    assert in_table["magnet_offset"] == in_html["magnet_offset"] == "selected"
    assert effects["magnet_offset"]["selected_at_step"] == rep["selected"].index("magnet_offset") + 1
    # the words follow the report's fields: selected, else significant alone, else not
    for name, e in effects.items():
        want = ("not applicable" if not e["applicable"] else "selected" if e["selected"]
                else "significant" if e["significant"] else "not significant")
        assert e["verdict"] == want, name
    assert {"selected", "not significant", "not applicable"} <= set(in_table.values())
