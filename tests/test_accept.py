"""`calib accept`'s library: the criteria file, the acceptance run on configurations that
training never saw, the verdict, and the report as a reviewer sees it (in headless Chromium
when one is installed)."""

import base64
import dataclasses
import io
import json
import re
import sys

import numpy as np
import pytest
from helpers import needs_browser
from typer.testing import CliRunner

from calib.accept.criteria import DEFAULT_CRITERIA, ProcedureError, load_criteria, resolve_method
from calib.accept.report import field_correction, write_report
from calib.accept.run import AcceptanceError, held_out_configs, run_acceptance
from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses
from calib.data.dataset import read_dataset
from calib.data.files import sha256_file
from calib.data.frames import prepare_frames
from calib.data.subsets import select_dataset, write_subset
from calib.localize import localize
from calib.reports.browser import inspect_page, print_pdf, review_problems
from calib.reports.heights import height_groups
from calib.sim.simulate import simulate_dataset
from pirnet.dipole import dipole_field

runner = CliRunner()
LAT = 3  # latency frames per method: the latency itself is not what these tests check


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A small simulated run (32 configurations × 6 readings), a tiny PIRNet fine-tuned on
    half of its configurations with a tiny LUT, and the physics diagnosed on a quarter of them
    (another draw: the two subsets overlap only in part)."""
    d = tmp_path_factory.mktemp("accept")
    poses = grid_plan_poses((-0.06, 0.06, 4), (-0.06, 0.06, 4), (0.07, 0.12, 2), 1, (30, 150), 5)
    data = d / "run.h5"
    simulate_dataset(str(data), load_bench(), Plan("small-32", poses, samples_per_config=6,
                                                   background_samples=6), seed=5)
    ds = read_dataset(str(data))
    half = select_dataset(data, 0.5, "spread", 0, poses=ds.pose)
    quarter = select_dataset(data, 0.25, "random", 3, poses=ds.pose)
    write_subset(d / "half.json", half)
    write_subset(d / "quarter.json", quarter)
    pre, ft = d / "pre.pt", d / "ft.pt"
    for args in (["pretrain", "--out", str(pre), "--epochs", "1", "--corpus-size", "600"],
                 ["finetune", "--pretrained", str(pre), str(data), "--subset", str(d / "half.json"),
                  "--out", str(ft), "--epochs", "3", "--no-evaluate", "--lut-grid", "procedures/lut/tiny.toml",
                  "--lut-out", str(d / "lut.h5")],
                 ["diagnose", str(data), "--subset", str(d / "quarter.json"), "--out", str(d / "diag")]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
    return {"dir": d, "data": data, "model": ft, "lut": d / "lut.h5", "physics": d / "diag" / "physics.json",
            "diagnosis": d / "diag" / "diagnosis.json", "half": half, "quarter": quarter, "n": ds.n_configs}


def write_criteria(path, body: str, head: str = '[acceptance]\nname = "t"\n'):
    path.write_text(head + body)
    return path


# --------------------------------------------------------------------------------------
# the criteria file


def test_the_default_criteria_are_si_and_anchored_to_table_ii():
    c = load_criteria()
    by = {x.name: x for x in c.criteria}
    assert c.method == "auto" and c.sha256 == sha256_file(DEFAULT_CRITERIA)
    assert (by["position_mean"].threshold, by["position_mean"].unit, by["position_mean"].op) == (1.0e-3, "m", "<=")
    assert by["position_p95"].threshold == 2.5e-3 and by["orientation_mean"].threshold == 1.5
    assert (by["latency_median"].threshold, by["latency_median"].unit) == (0.010, "s")
    assert (by["flagged_fraction"].threshold, by["flagged_fraction"].unit) == (0.05, "1")
    # between the paper's PIRNet-in-the-Loop (0.69 mm, 0.70°) and its dipole LM (1.72 mm, 5.57°)
    assert 0.69e-3 < by["position_mean"].threshold < 1.72e-3 and 0.70 < by["orientation_mean"].threshold < 5.57


@pytest.mark.parametrize("body, needle", [
    ('[criteria.a]\nmetric = "position_error.mean"\nmax_mm = 1.0\n',
     "criteria.a.max_mm: position_error.mean is m: give its threshold as max_m or min_m"),
    ('[criteria.a]\nmetric = "position_error.mean"\nmax_m = 0.001\nlimit = 2\n', "criteria.a.limit: unknown key"),
    ('[criteria.a]\nmetric = "position_error.avg"\nmax_m = 0.001\n', "criteria.a.metric: must be one of"),
    ('[criteria.a]\nmetric = "position_error.mean"\nmax_m = 0.001\nmin_m = 0.0\n',
     "criteria.a.max_m: give exactly one threshold"),
    ('[criteria.a]\nmetric = "position_error.mean"\n', "criteria.a.max_m: give exactly one threshold"),
    ('[criteria.a]\nmetric = "flagged_fraction"\nmax = 5.0\n', "criteria.a.max: must be in [0.0, 1.0], got 5.0"),
    ('[criteria.a]\nmetric = "latency.median"\nmax_s = -1\n', "criteria.a.max_s: must be in"),
    ('[criteria.a]\nmetric = "latency.median"\nmax_s = "fast"\n', "criteria.a.max_s: expected float"),
    ('[criteria.a]\nmetric = "latency.median"\nmax_s = 0.01\nenabled = false\n', "criteria: every criterion is switched off"),
    ("", "criteria: missing table"),
    ('[criteria.a]\nmetric = "latency.median"\nmax_s = 0.01\n[extra]\n', "extra: unknown key"),
])
def test_a_criteria_file_with_a_problem_is_refused_naming_the_file_and_key(tmp_path, body, needle):
    path = write_criteria(tmp_path / "c.toml", body)
    with pytest.raises(ProcedureError) as e:
        load_criteria(path)
    assert str(e.value).startswith(f"{path}: ") and needle in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_the_method_must_be_one_the_verdict_can_be_for(tmp_path):
    path = write_criteria(tmp_path / "c.toml", '[criteria.a]\nmetric = "latency.median"\nmax_s = 0.01\n',
                          head='[acceptance]\nmethod = "newton"\n')
    with pytest.raises(ProcedureError, match=r"acceptance.method: must be one of auto, lm, physics"):
        load_criteria(path)


def test_a_lab_file_extends_the_default_and_changes_only_what_differs(tmp_path):
    lab = tmp_path / "lab.toml"
    lab.write_text(f'extends = "{DEFAULT_CRITERIA}"\n[acceptance]\nname = "lab"\nmethod = "lut"\n'
                   "[criteria.latency_median]\nmax_s = 0.02\n[criteria.flagged_fraction]\nenabled = false\n")
    c = load_criteria(lab)
    by = {x.name: x for x in c.criteria}
    assert c.name == "lab" and c.method == "lut" and c.disabled == ("flagged_fraction",)
    assert by["latency_median"].threshold == 0.02 and by["position_mean"].threshold == 1.0e-3
    assert c.sha256 == sha256_file(lab)


def test_the_method_asked_for_is_checked_for_its_material_and_auto_waits_for_the_results():
    c = load_criteria()
    assert resolve_method(c, None, model="m", lut="l") == "auto"  # chosen once every method has run
    assert resolve_method(c, "lut_inverse", model="m", lut="l") == "lut_inverse"  # the option overrides the file
    with pytest.raises(ValueError, match=r"^--method loop needs --model$"):
        resolve_method(c, "loop", lut="l")
    lut_file = dataclasses.replace(c, method="lut")
    with pytest.raises(ValueError, match=r"acceptance.method = 'lut' needs --lut"):
        resolve_method(lut_file, None)


# --------------------------------------------------------------------------------------
# the verdict


def test_pass_and_fail_follow_the_thresholds_on_the_dipole_lm(run, tmp_path):
    """The dipole LM alone: a threshold just above its measured mean error passes, just below
    fails, and an impossible criterion fails by its name while the others still pass."""
    import torch

    threads = torch.get_num_threads()
    base = run_acceptance(run["data"], load_criteria(), latency_frames=LAT, command=["calib", "accept", "x y"])
    assert torch.get_num_threads() == threads and base.provenance["machine"]["torch_threads"] == 1  # timed on one
    assert base.method == "lm" and base.held_out.all and base.dataset.n_configs == run["n"]
    mean = next(r["value"] for r in base.results if r["name"] == "position_mean")
    # the value is what calib localize scores on the same file, in metres
    ref = localize(read_dataset(str(run["data"])), latency_frames=0).pos_err_m.mean()
    assert mean == pytest.approx(ref, rel=1e-9) and 0.3e-3 < mean < 10e-3
    lines = ('[criteria.position_mean]\nmetric = "position_error.mean"\nmax_m = {:.9g}\n'
             '[criteria.flagged]\nmetric = "flagged_fraction"\nmax = 0.5\n')
    ok = run_acceptance(run["data"], load_criteria(write_criteria(tmp_path / "ok.toml", lines.format(mean * 1.01))),
                        latency_frames=LAT)
    assert ok.passed and ok.document()["verdict"] == "pass" and ok.summary_line().startswith("pass: dipole LM")
    bad = run_acceptance(run["data"], load_criteria(write_criteria(tmp_path / "bad.toml", lines.format(mean * 0.99))),
                         latency_frames=LAT)
    assert not bad.passed and [r["name"] for r in bad.failed] == ["position_mean"]
    impossible = lines.format(mean * 1.01) + '[criteria.instant]\nmetric = "latency.median"\nmax_s = 1e-9\n'
    acc = run_acceptance(run["data"], load_criteria(write_criteria(tmp_path / "imp.toml", impossible)),
                         latency_frames=LAT, command=["calib", "accept", "x y"])
    doc = acc.document()
    assert doc["verdict"] == "fail" and [r["name"] for r in acc.failed] == ["instant"]
    assert "instant" in acc.summary_line() and "position_mean" not in acc.summary_line()
    entry = next(r for r in doc["criteria"] if r["name"] == "instant")
    assert entry["threshold"] == 1e-9 and entry["op"] == "<=" and entry["unit"] == "s" and entry["value"] > 1e-9
    assert set(doc["methods"]) == {"lm"} and doc["schema"] == "pirnet-acceptance/1"
    prov = doc["provenance"]
    assert prov["dataset_sha256"] == sha256_file(run["data"]) and prov["criteria_sha256"] == sha256_file(tmp_path / "imp.toml")
    assert prov["command"] == "calib accept 'x y'" and prov["date"].endswith("Z")
    assert prov["bench"]["attrs"]["plan"] == "small-32" and prov["bench"]["array"]["n_sensors"] == 25
    assert re.fullmatch(r"\d+\.\d+.*", prov["software"]["pirnet-calib"])


def test_a_method_without_its_material_is_refused_before_any_work(run):
    with pytest.raises(AcceptanceError, match=r"^--method loop needs --model$"):
        run_acceptance(run["data"], load_criteria(), method="loop")


def _paradigms_of(errors_mm: dict, latency_ms: dict | None = None):
    """A stand-in for the paradigms' results: per-frame position errors of each method."""
    from types import SimpleNamespace

    rows, locs = {}, {}
    for m, e in errors_mm.items():
        e = np.asarray(e, float)
        lat = (latency_ms or {}).get(m, 1.0)
        rows[m] = {"label": m, "pos_err_mm": {"mean": float(e.mean())}, "latency_ms": {"median": lat},
                   "latency_cpu_ms": {"median": lat}}
        locs[m] = SimpleNamespace(pos_err_m=e * 1e-3)
    return SimpleNamespace(document={"methods": rows}, localizations=locs)


def test_auto_accepts_the_best_method_that_meets_the_criteria_and_a_tie_goes_to_the_simpler(tmp_path):
    from calib.accept.run import choose_method

    crit = load_criteria(write_criteria(tmp_path / "c.toml", '[criteria.position_mean]\nmetric = '
                                        '"position_error.mean"\nmax_m = 1e-3\n[criteria.lat]\nmetric = '
                                        '"latency.median"\nmax_s = 0.01\n'))
    r = np.random.default_rng(0)
    e = 0.5 + 0.2 * r.random(60)
    # PIRNet equal to its physics (reset to its base): a tie, the physics is accepted
    ch = choose_method(_paradigms_of({"lm": 3 * e, "physics": e, "loop": e + 1e-6 * r.normal(size=60)}), crit)
    assert ch["method"] == "physics" and "tie goes to the simpler" in ch["why"]
    # PIRNet clearly better: accepted
    ch = choose_method(_paradigms_of({"lm": 3 * e, "physics": e, "loop": 0.6 * e}), crit)
    assert ch["method"] == "loop"
    # PIRNet worse than the physics: never accepted over it, and the comparison says so
    ch = choose_method(_paradigms_of({"lm": 3 * e, "physics": e, "loop": 1.3 * e}), crit)
    assert ch["method"] == "physics"
    assert {c["method"]: c["worse_than_accepted"] for c in ch["compared"]}["loop"]
    # the best fails a criterion (too slow): the best of those that meet them, and why
    ch = choose_method(_paradigms_of({"lm": 3 * e, "physics": e, "loop": 0.6 * e}, {"loop": 50.0}), crit)
    assert ch["method"] == "physics" and "better on these frames: loop (each fails a criterion)" in ch["why"]
    # asked by name: that one, and the better one named
    ch = choose_method(_paradigms_of({"lm": 3 * e, "physics": e, "loop": 1.3 * e}), crit, "loop")
    assert ch["method"] == "loop" and "better on these frames: physics" in ch["why"]


# --------------------------------------------------------------------------------------
# validation configurations that training never saw


def test_only_configurations_training_never_saw_are_validated_on(run):
    half, quarter = run["half"], run["quarter"]
    seen = set(half.train + half.val) | set(quarter.train + quarter.val)
    acc = run_acceptance(run["data"], load_criteria(), model=run["model"], lut=run["lut"], physics=run["physics"],
                         latency_frames=LAT)
    doc = acc.document()
    val = doc["validation_configs"]
    assert set(val) == set(range(run["n"])) - seen and val == sorted(val)
    assert doc["n_frames"] == len(val) and acc.dataset.n_configs == len(val)
    assert set(doc["left_out"]["--model"]) == set(half.train + half.val)
    assert set(doc["left_out"]["--physics"]) == set(quarter.train + quarter.val)
    assert set(doc["left_out"]["--lut"]) == set(half.train + half.val)  # its model is at hand: the same subset
    assert any(f"validating on the {len(val)} of {run['n']} configurations" in n for n in doc["notes"])
    # every method is scored on those frames, against the same (re-registered) ground truth
    assert set(doc["methods"]) == {"lm", "physics", "loop", "lut", "lut_inverse"} and acc.method in doc["methods"]
    # no method that ran and met the criteria beats the accepted one on these frames
    assert not [c for c in doc["method_comparison"] if c["better_than_accepted"] and c["meets_criteria"]]
    assert doc["accepted_because"]
    gts = [loc.frames.gt for loc in acc.paradigms.localizations.values()]
    assert all(np.array_equal(g, gts[0]) for g in gts)
    # and each frame is the file's configuration it says it is
    ds = read_dataset(str(run["data"]))
    lm_loc = acc.paradigms.localizations["lm"]
    if acc.paradigms.methods["lm"].registration is None:
        np.testing.assert_array_equal(lm_loc.frames.gt, ds.pose[val])


def test_material_that_saw_every_configuration_leaves_nothing_to_validate_on(run, tmp_path):
    doc = json.loads(run["physics"].read_text())
    doc.update(fitted_on="every configuration", fitted_on_configs=None)  # as a diagnosis of the whole file writes
    whole = tmp_path / "physics.json"
    whole.write_text(json.dumps(doc))
    with pytest.raises(AcceptanceError, match=r"--physics .*: fitted on every configuration of .*none is left"):
        held_out_configs(run["data"], physics=whole)
    # a model and a physics that together saw everything
    rest = sorted(set(range(run["n"])) - set(run["half"].train + run["half"].val))
    doc["fitted_on_configs"] = rest
    whole.write_text(json.dumps(doc))
    with pytest.raises(AcceptanceError, match=r"every configuration of .* was seen in training \(--model, --physics\)"):
        held_out_configs(run["data"], model=run["model"], physics=whole)
    # physics fitted on another file leaves every configuration in
    doc["dataset_sha256"] = "0" * 64
    whole.write_text(json.dumps(doc))
    assert held_out_configs(run["data"], physics=whole).all


# --------------------------------------------------------------------------------------
# the report


def test_height_groups_are_the_planes_of_the_plan():
    z = np.array([0.0699, 0.0701, 0.07, 0.12, 0.1201, 0.0951])
    groups, titles, centres = height_groups(z, 4)
    assert [g.tolist() for g in groups] == [[0, 1, 2], [5], [3, 4]] and titles[0] == "z ≈ 70 mm"
    groups, titles, _ = height_groups(np.linspace(0.06, 0.14, 40), 4)
    assert len(groups) == 4 and sum(len(g) for g in groups) == 40


@pytest.fixture(scope="module")
def report(run, tmp_path_factory):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_study_prose import a_result  # a few-shot.json's content, of the study's own shape

    acc = run_acceptance(run["data"], load_criteria(), model=run["model"], lut=run["lut"], physics=run["physics"],
                         latency_frames=LAT, command="calib accept run.h5")
    out = tmp_path_factory.mktemp("report")
    paths = write_report(acc, out / "reports", study=a_result(), diagnosis=run["diagnosis"])
    return acc, paths


def test_the_report_embeds_every_figure_and_fetches_nothing(report, run):
    acc, paths = report
    assert set(paths) == {"acceptance", "report"} and paths["report"].parent.name == "reports"
    doc = json.loads(paths["acceptance"].read_text())
    assert doc["verdict"] == acc.verdict and doc["provenance"]["diagnosis_sha256"] == sha256_file(run["diagnosis"])
    html = paths["report"].read_text()
    srcs = re.findall(r'<img[^>]*\bsrc="([^"]*)"', html)
    assert len(srcs) == 4  # the workspace map, error against height, the field correction, the few-shot curve
    import matplotlib.image as mpimg

    for s in srcs:
        assert s.startswith("data:image/png;base64,")
        img = mpimg.imread(io.BytesIO(base64.b64decode(s.split(",", 1)[1])), format="png")
        assert img.shape[0] > 200 and img.shape[1] > 400 and img.std() > 0.01
    assert not re.search(r'(?:src|href)="(?!data:|#)', html) and "http" not in html.replace("http-equiv", "")
    # in the page's order: the verdict, the criteria, Table II, …, provenance
    marks = ['id="verdict"', 'class="criteria"', 'id="methods"', 'id="maps"', 'id="field"', 'id="study"',
             'id="diagnosis"', 'id="flagged"', 'id="provenance"']
    at = [html.index(m) for m in marks]
    assert at == sorted(at)
    assert ("verdict pass" in html) == acc.passed and ("verdict fail" in html) == (not acc.passed)


def test_the_field_correction_is_base_plus_delta_against_the_measured_mean(report):
    """Fig. 4's fields: B_sim is the point dipole at the recorded pose (the model was
    fine-tuned on the dipole), B_corr − B_sim the network's ΔB there, B_real the burst mean."""
    acc, _ = report
    samples = field_correction(acc)
    assert 2 <= len(samples) <= 3
    model = acc.paradigms.methods["loop"].model
    loc = acc.paradigms.localizations["loop"]
    fr = prepare_frames(acc.dataset)
    arr, m = acc.dataset.array, acc.dataset.magnet
    for s in samples:
        i = s["frame"]
        np.testing.assert_allclose(s["B_sim"], dipole_field(s["pose"][None], arr.positions, m.nominal_moment_Am2,
                                                            arr.rotations)[0], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(s["B_corr"] - s["B_sim"], model.delta(s["pose"][None])[0], atol=1e-12)
        np.testing.assert_allclose(np.nan_to_num(s["B_real"]), np.where(fr.valid[i], fr.B[i], 0.0))
        assert s["config"] == acc.held_out.configs[loc.frames.config_index[i]]
    z = [s["pose"][2] for s in samples]
    assert z[0] == min(loc.frames.gt[:, 2]) and z[-1] == max(loc.frames.gt[:, 2])


def test_the_report_is_refused_over_an_existing_one_without_overwrite(report):
    from calib.data.files import OutputError

    acc, paths = report
    before = paths["report"].read_bytes()
    with pytest.raises(OutputError):
        write_report(acc, paths["report"].parent, overwrite=False)
    assert paths["report"].read_bytes() == before


def test_a_study_that_is_not_a_few_shot_json_is_refused_in_one_line(report, run, tmp_path):
    acc, _ = report
    with pytest.raises(AcceptanceError, match=r"^--study .*diagnosis.json: not a pirnet-few-shot/… file"):
        write_report(acc, tmp_path, study=run["diagnosis"])
    assert not (tmp_path / "report.html").exists()




@needs_browser
def test_a_reviewer_sees_every_figure_the_verdict_on_the_first_screen_and_no_error_text(report, tmp_path):
    acc, paths = report
    info = inspect_page(paths["report"], width=1280, height=900)
    assert review_problems(info, images=4) == [], info
    assert info["verdict_text"].startswith("PASS" if acc.passed else "FAIL")
    pdf = print_pdf(paths["report"], tmp_path / "report.pdf")
    body = pdf.read_bytes()
    assert body.startswith(b"%PDF") and len(re.findall(rb"/Type\s*/Page[^s]", body)) >= 2


@needs_browser
def test_write_report_prints_the_pdf_beside_the_page(run, tmp_path):
    acc = run_acceptance(run["data"], load_criteria(), latency_frames=LAT)
    paths = write_report(acc, tmp_path, pdf=True)
    assert paths["pdf"] == tmp_path / "report.pdf" and paths["pdf"].read_bytes().startswith(b"%PDF")
    html = paths["report"].read_text()
    assert 'id="field"' not in html and len(re.findall(r"<img", html)) == 2  # no model: no field correction


def test_benchmark_paradigms_leaves_out_what_the_material_saw_as_accept_does(run):
    """Defect 6: benchmark paradigms scored every configuration, those --physics was fitted on
    included, with no note; now it scores those accept validates on, and says so."""
    quarter = run["quarter"]
    res = runner.invoke(app, ["benchmark", "paradigms", str(run["data"]), "--physics", str(run["physics"]),
                              "--latency-frames", str(LAT), "--json", "-"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    kept = run["n"] - len(set(quarter.train + quarter.val))
    assert doc["held_out"] == {"n_configs": kept, "of": run["n"], "left_out_by": {"--physics": len(set(quarter.train + quarter.val))}}
    assert doc["n_frames"] == kept
    said = " ".join(res.stderr.split())
    assert f"--physics was fitted on {len(set(quarter.train + quarter.val))} configurations" in said
    assert f"validating on the {kept} of {run['n']} configurations" in said
