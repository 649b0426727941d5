"""`calib demo` (the README's first command) end to end, and `calib accept` through the CLI
on what the demo made: exit codes 0 / 1 / 2, refusals before any work, the report as a
reviewer sees it."""

import json
import os

import pytest
from helpers import needs_browser
from typer.testing import CliRunner

from calib.cli import app
from calib.demo import SHIPPED_PRIOR, plan_steps
from calib.learning.checkpoint import load_checkpoint
from calib.reports.browser import inspect_page, review_problems

runner = CliRunner()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "d"
    r = runner.invoke(app, ["demo", "--out", str(out), "--max-time", "30"])
    return out, r


def test_the_shipped_prior_is_small_safe_and_for_the_default_bench():
    assert SHIPPED_PRIOR.is_file() and SHIPPED_PRIOR.stat().st_size < 2 * 2**20
    ck = load_checkpoint(SHIPPED_PRIOR)  # weights_only: no code runs
    assert ck.kind == "pirnet" and ck.meta["stage"] == "pretrained" and ck.meta["corpus"]["kind"] == "plain"
    assert ck.array.grid_shape == (5, 5)


def test_the_demo_runs_the_whole_workflow_and_ends_with_the_verdict(demo):
    out, r = demo
    assert r.exit_code in (0, 1), r.output  # 1 only when the report's verdict fails (it says why)
    steps = plan_steps(out)
    for i, s in enumerate(steps, 1):  # each step printed as the command a user would type
        assert f"step {i}/{len(steps)}" in r.output and s.command_line().split(" --")[0] in r.output
        assert s.done(), s.title
    doc = json.loads((out / "reports" / "magnet" / "acceptance.json").read_text())
    assert doc["schema"] == "pirnet-acceptance/1" and doc["accepted_method"] in ("physics", "loop")
    # the best that meets the criteria: nothing that ran and met them beats it
    assert not [c for c in doc["method_comparison"] if c["better_than_accepted"] and c["meets_criteria"]]
    assert f"acceptance: {doc['verdict'].upper()}" in r.output
    m = doc["methods"]
    assert set(m) >= {"lm", "physics", "loop", "lut", "lut_inverse"}
    # the workflow's point: PIRNet on the diagnosed physics beats the point dipole many-fold
    assert m["loop"]["pos_err_mm"]["mean"] < 0.3 * m["lm"]["pos_err_mm"]["mean"]
    assert m["physics"]["pos_err_mm"]["mean"] < 0.3 * m["lm"]["pos_err_mm"]["mean"]
    position = {c["name"]: c for c in doc["criteria"]}["position_mean"]
    assert position["pass"] and (r.exit_code == 0) == (doc["verdict"] == "pass")


def test_a_second_demo_refuses_resumes_and_overwrites(demo):
    out, _ = demo
    before = (out / "subset.json").stat().st_mtime_ns
    r = runner.invoke(app, ["demo", "--out", str(out)])
    assert r.exit_code == 2 and "a demo is there already" in r.output and "--resume" in r.output
    assert "step 1" not in r.output
    r = runner.invoke(app, ["demo", "--out", str(out), "--resume", "--overwrite"])
    assert r.exit_code == 2 and "give one of them" in r.output
    r = runner.invoke(app, ["demo", "--out", str(out), "--resume"])
    assert r.exit_code in (0, 1) and r.output.count("skipped (--resume)") == len(plan_steps(out))
    assert (out / "subset.json").stat().st_mtime_ns == before


def _accept(out, *extra):
    val = out / "datasets" / "validation.h5"
    return runner.invoke(app, ["accept", str(val), "--model", str(out / "models" / "magnet.pt"),
                               "--lut", str(out / "luts" / "magnet.h5"), "--latency-frames", "5", *extra])


def test_accept_exits_1_naming_the_criterion_a_calibration_fails(demo, tmp_path):
    out, _ = demo
    strict = tmp_path / "strict.toml"
    default = os.path.relpath(os.path.join(os.path.dirname(__file__), "..", "procedures", "acceptance",
                                           "default.toml"), tmp_path)
    # only the position made impossible; the latency bound widened so that a loaded machine timing
    # 5 cold frames cannot fail it too (machine load and latency verdicts: the speed issue)
    strict.write_text(f'extends = "{default}"\n[acceptance]\nname = "strict"\n'
                      '[criteria.position_mean]\nmax_m = 1e-6\n[criteria.latency_median]\nmax_s = 1.0\n')
    r = _accept(out, "--criteria", str(strict), "--out", str(tmp_path / "rep"))
    assert r.exit_code == 1, r.output
    last = [ln for ln in r.output.splitlines() if ln.strip()][-1]
    assert last.startswith("fail:") and "position_mean" in last
    doc = json.loads((tmp_path / "rep" / "acceptance.json").read_text())
    assert doc["verdict"] == "fail" and doc["criteria_name"] == "strict"
    assert [c["name"] for c in doc["criteria"] if not c["pass"]] == ["position_mean"]
    assert doc["provenance"]["criteria_sha256"] and doc["provenance"]["model_sha256"]


def test_accept_gives_the_same_verdict_with_two_cpu_bound_processes_beside_it(demo, tmp_path):
    """Latency that describes the method, not the machine: the criteria read each frame's CPU
    time (best of 3), so two busy processes on this machine's cores change no verdict — with
    a latency bound set at 3× the quiet CPU median of the accepted method, tight enough that a
    wall clock shared with them would be at risk."""
    import subprocess
    import sys

    out, _ = demo
    quiet = json.loads((out / "reports" / "magnet" / "acceptance.json").read_text())
    acc = quiet["methods"][quiet["accepted_method"]]
    assert acc["latency_cpu_ms"]["n"] == 100 and acc["latency_ms"]["median"] > 0
    default = os.path.relpath(os.path.join(os.path.dirname(__file__), "..", "procedures", "acceptance",
                                           "default.toml"), tmp_path)
    tight = tmp_path / "tight.toml"
    bound_s = 3 * acc["latency_cpu_ms"]["median"] * 1e-3
    tight.write_text(f'extends = "{default}"\n[acceptance]\nname = "tight"\n'
                     f'[criteria.latency_median]\nmax_s = {bound_s:.6g}\n')
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        r = _accept(out, "--physics", str(out / "diagnosis" / "physics.json"), "--criteria", str(tight),
                    "--out", str(tmp_path / "rep"))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert (tmp_path / "rep" / "acceptance.json").is_file(), r.output
    busy = json.loads((tmp_path / "rep" / "acceptance.json").read_text())
    assert r.exit_code == 0 and busy["verdict"] == quiet["verdict"] == "pass", r.output
    assert busy["accepted_method"] == quiet["accepted_method"]
    assert {c["name"]: c["pass"] for c in busy["criteria"]} == {c["name"]: c["pass"] for c in quiet["criteria"]}
    row = busy["methods"][quiet["accepted_method"]]
    assert row["load_1min"] is not None and row["latency_cpu_ms"]["median"] <= bound_s * 1e3
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "CPU time per frame" in html and "best of 3" in html and "load average" in html


@pytest.mark.parametrize("args, words", [
    (["--method", "resnet"], ["--method resnet", "--resnet"]),
    (["--diagnosis", "nope.json"], ["--diagnosis", "nope.json", "no such file"]),
    (["--criteria", "nope.toml"], ["nope.toml"]),
])
def test_accept_refuses_in_one_line_before_any_work(demo, tmp_path, args, words):
    out, _ = demo
    r = _accept(out, *args, "--out", str(tmp_path / "rep"))
    assert r.exit_code == 2, r.output
    assert all(w in r.output for w in words), r.output
    assert "Traceback" not in r.output and not (tmp_path / "rep").exists()


def test_accept_never_overwrites_a_report_without_overwrite(demo):
    out, _ = demo
    rep = out / "reports" / "magnet" / "report.html"
    before = rep.read_bytes()
    r = _accept(out, "--out", str(rep.parent))
    assert r.exit_code == 2 and "file exists; pass --overwrite" in r.output and rep.read_bytes() == before


@needs_browser
def test_the_demo_reports_pass_a_reviewers_look(demo):
    """Both reports the demo hands over, opened as a reviewer would: every figure loaded, the
    verdict on the first screen, no error text, nothing fetched."""
    out, _ = demo
    for page in (out / "reports" / "magnet" / "report.html", out / "diagnosis" / "report.html"):
        info = inspect_page(page)
        assert info["images"] >= 2, page
        assert review_problems(info) == [], (page, review_problems(info))
