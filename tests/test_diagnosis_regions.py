"""What is left, judged where it lies: the held-out residual by height band, by band of
distance to the nearest sensor and per sensor, each against its own floor, Holm-corrected;
the rule of the banner (PASS only when nothing is significant anywhere); an excess confined
to the far half of a patch's workspace is reported with its region, and noise-only data of
both kinds of bench report nothing."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from test_significance import noise_only_run
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import load_plan
from calib.config.sim import EffectConfig
from calib.data.dataset import read_dataset
from calib.data.writer import write_dataset
from calib.diagnosis import text as report  # the report's words
from calib.diagnosis.data import DiagnosisData
from calib.diagnosis.engine import diagnose
from calib.diagnosis.files import write_outputs
from calib.diagnosis.selftest import PATCH_BENCH, PATCH_PLAN
from calib.diagnosis.significance import P_SIGNIFICANT
from calib.diagnosis.verdict import UNEXPLAINED_RATIO, holm, offset_free, unexplained_status
from calib.sim.effects import FLOOR
from calib.sim.simulate import simulate_dataset

runner = CliRunner()
#: the far-half excess: a field smooth in the magnet's position, another phase per sensor and
#: axis (no catalog effect has this form), of this amplitude (about twice the far floor)
EXCESS_T, EXCESS_WAVELENGTH_M = 0.8e-6, 0.05


def far_half_excess(ds, seed: int = 99) -> tuple[np.ndarray, np.ndarray]:
    """(C, N, 3) a smooth field added to the configurations above the median height, and the
    (C,) mask of those configurations."""
    far = ds.pose[:, 2] > np.median(ds.pose[:, 2])
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, (ds.n_sensors, 3))
    x, y = ds.pose[:, 0], ds.pose[:, 1]
    k = 2.0 * np.pi / EXCESS_WAVELENGTH_M
    arg = np.stack([k * x, k * y, k * (x - y)], axis=-1)
    e = EXCESS_T * np.sin(arg[:, None, :] + phase[None])
    return np.where(far[:, None, None], e, 0.0), far


@pytest.fixture(scope="module")
def far_half(tmp_path_factory):
    """A noise-only patch run (procedures/bench/sim-patch16.toml, plans/patch-63.toml: the
    tracker's error undeclared) with a field excess in the far half of the workspace only,
    its sensors labelled 1..16 as a lab that numbers from 1 would: the file, its diagnosis,
    and the far configurations."""
    tmp = tmp_path_factory.mktemp("far-half")
    cfg = load_bench(PATCH_BENCH)
    cfg = replace(cfg, sim=replace(cfg.sim, effects=EffectConfig(set(FLOOR) | {"background"}, {}), seed=5))
    raw = tmp / "raw.h5"
    simulate_dataset(str(raw), cfg, load_plan(PATCH_PLAN), seed=5)
    ds = read_dataset(str(raw))
    e, far = far_half_excess(ds)
    labels = tuple(str(i + 1) for i in range(ds.n_sensors))
    path = tmp / "run1.h5"
    write_dataset(path, replace(ds, B=ds.B + e[:, None], array=replace(ds.array, labels=labels)))
    labelled = read_dataset(str(path))
    assert labelled.array.label(9) == "10"
    return path, diagnose(labelled), far


def test_holm_adjusts_in_order_and_never_lowers_a_p():
    assert holm([0.01, 0.04, 0.03]).tolist() == pytest.approx([0.03, 0.06, 0.06])
    p = np.random.default_rng(0).uniform(size=30)
    a = holm(p)
    assert np.all(a >= p) and np.all(a <= 1.0)
    assert np.all(np.diff(a[np.argsort(p)]) >= 0)  # the order of the p-values is kept
    assert a.min() == pytest.approx(min(1.0, 30 * p.min()))  # the smallest: Bonferroni's


def test_a_sensors_chi2_is_the_marginal_of_its_readings_under_the_full_covariance():
    rng = np.random.default_rng(3)
    C, N = 4, 5
    J = rng.normal(size=(C, N, 3, 3)) * 1e-2
    sn = np.abs(rng.normal(size=(C, N, 3))) * 1e-7 + 1e-7
    r = rng.normal(size=(C, N, 3)) * 1e-6
    w = np.ones((C, N, 3))
    w[0, 1, 2] = 0.0  # a reading not used
    d = DiagnosisData(None, r, w, sn, sn, 0 * sn, np.zeros((C, 6)), None, [], J_pos=J, count=(w > 0).astype(int))
    d = d.with_tracker_sigma(2e-4)
    chi, k = d.chi2_full(r, per_sensor=True)
    assert chi.shape == k.shape == (C, N)
    for c in range(C):
        for i in range(N):
            m = w[c, i] > 0
            G = d.pose_G[c, i][m]
            cov = np.diag(sn[c, i][m] ** 2) + G @ G.T
            assert chi[c, i] == pytest.approx(r[c, i][m] @ np.linalg.solve(cov, r[c, i][m]), rel=1e-8)
            assert k[c, i] == m.sum()


def test_the_background_means_error_is_taken_out_as_one_offset_per_sensor_axis():
    """A residual that is only a per-sensor offset common to every configuration (what the
    error of the subtracted background mean is) leaves nothing for the test of what is left."""
    rng = np.random.default_rng(4)
    C, N = 12, 3
    s = np.full((C, N, 3), 2e-7)
    bg = np.full((N, 3), 1e-7)
    noise = np.sqrt(s**2 + bg**2)
    w = 1.0 / noise
    d = DiagnosisData(None, np.zeros((C, N, 3)), w, noise, noise, 0 * s, np.zeros((C, 6)), None, [],
                      sigma_bg=bg)
    offset = rng.normal(size=(N, 3)) * 3e-7
    d0, r0 = offset_free(d, np.broadcast_to(offset, (C, N, 3)))
    assert np.abs(r0).max() < 1e-18
    np.testing.assert_allclose(d0.sigma_noise, s, rtol=1e-12)  # the offset's error is out of the noise
    # without a background subtracted nothing is taken out: the offset is then in the residual
    d1, r1 = offset_free(replace(d, sigma_bg=None), np.broadcast_to(offset, (C, N, 3)))
    assert np.array_equal(r1, np.broadcast_to(offset, (C, N, 3))) and d1.sigma_noise is noise


def test_an_excess_in_the_far_half_only_is_reported_with_its_region(far_half):
    path, res, far = far_half
    rep = res.report
    un = rep["unexplained"]
    z = res.data.pose[:, 2]
    z_far = z[far].min()
    # pooled, the far excess is hidden: the floor there is small, and the estimated tracker
    # term dominates the floor over the whole workspace
    assert not un["pooled_significant"] and un["ratio_to_floor"] < UNEXPLAINED_RATIO
    assert un["significant"] and un["status"] == "unexplained"
    bands = [g for g in un["regions"] if g["kind"] != "sensor"]
    flagged = [g for g in bands if g["significant"]]
    assert flagged, bands
    for g in flagged:  # only far bands are flagged, each with the region's own floor
        assert g["range_m"][0] >= z_far - 2e-3 if g["kind"] == "height" else g["range_m"][0] > 0.04, g
        assert g["p_holm"] < P_SIGNIFICANT and g["ratio"] > UNEXPLAINED_RATIO
        parts = g["floor_parts_T"]
        assert g["floor_T"] ** 2 == pytest.approx(parts["sensor_noise"] ** 2 + parts["tracker_pose"] ** 2, rel=1e-9)
        assert g["rms_T"] == pytest.approx(g["ratio"] * g["floor_T"], rel=1e-12)
        assert parts["tracker_pose"] < 0.5 * un["attributed_T"]["tracker_pose"]  # far: the tracker's term is small
    near = [g for g in bands if g["range_m"][1] < np.median(z) and g["kind"] == "height"]
    assert near and not any(g["significant"] for g in near)
    # every region's p is Holm-corrected over the whole family
    assert un["region_test"] == {"family": len(un["regions"]), "correction": "holm", "level": P_SIGNIFICANT,
                                 "ratio_above": UNEXPLAINED_RATIO}
    assert [g["p_holm"] for g in un["regions"]] == pytest.approx(holm([g["p"] for g in un["regions"]]).tolist())
    # the banner and the verdict say where
    passed, head, _ = report.headline(rep)
    best = sorted(flagged, key=lambda g: (g["p_holm"], -g["ratio"]))[0]
    assert not passed and head == "a gap remains unexplained " + report.region_sentence(best)
    assert report.region_name(best) in head and f"{best['ratio']:.3g}×" in head
    verdict, left = report.verdict_lines(rep)
    assert "within the noise floor" not in verdict and report.region_sentence(best) in verdict
    assert left.startswith("still significant")
    # the noise is measured (the background capture's scatter): nothing blames an assumption
    assert rep["noise_source"]["kind"] == "background"
    assert not any("the noise is assumed" in n for n in rep["notes"])


def test_the_report_page_and_the_console_show_the_regions(far_half, tmp_path):
    path, res, _ = far_half
    out = tmp_path / "out"
    write_outputs(res, out)
    html = (out / "report.html").read_text()
    assert 'class="verdict fail"' in html and "a gap remains unexplained at " in html
    assert 'class="regions"' in html and "of which tracker (µT)" in html
    for g in res.report["unexplained"]["regions"]:
        assert f"<td>{report.region_name(g)}</td>" in html
    # the command prints the banner's words
    cli = runner.invoke(app, ["diagnose", str(path), "--out", str(tmp_path / "cli")])
    assert cli.exit_code == 0, cli.output
    assert "FAIL a gap remains unexplained at " in " ".join(cli.output.split())
    rep = json.loads((tmp_path / "cli" / "diagnosis.json").read_text())
    assert rep["unexplained"]["status"] == "unexplained" and rep["unexplained"]["regions"]


def _rep(pooled_p: float, ratio: float, region_p: float = 1.0, region_ratio: float = 1.0) -> dict:
    """A report dict with a pooled result and one region, as diagnosis.json has them."""
    region = {"kind": "height", "range_m": [0.042, 0.06], "sensor": None, "sensor_label": None, "n": 32,
              "rms_T": region_ratio * 1.58e-6, "floor_T": 1.58e-6, "p": region_p, "p_holm": region_p,
              "ratio": region_ratio, "floor_parts_T": {"sensor_noise": 1e-6, "tracker_pose": 1.22e-6}}
    region["significant"] = bool(region_p < P_SIGNIFICANT and region_ratio > UNEXPLAINED_RATIO)
    pooled = {"p": pooled_p, "ratio": ratio, "significant": bool(pooled_p < P_SIGNIFICANT and ratio > UNEXPLAINED_RATIO)}
    status = unexplained_status(pooled, [region])
    return {"selected": [], "noise_floor_T": 4.94e-6,
            "floor_parts_T": {"sensor_noise": 3.5e-7, "tracker_pose": 4.93e-6},
            "final": {"heldout_rms_before_T": 5.2e-6, "heldout_rms_after_T": 5.2e-6,
                      "pose_error_before_mm": {"mean": 0.3}, "pose_error_after_mm": {"mean": 0.3},
                      "orientation_error_before_deg": {"mean": 0.5}, "orientation_error_after_deg": {"mean": 0.5}},
            "unexplained": {"significant": status == "unexplained", "status": status,
                            "pooled_significant": pooled["significant"], "ratio_to_floor": ratio, "p": pooled_p,
                            "regions": [region],
                            "region_test": {"family": 1, "correction": "holm", "level": P_SIGNIFICANT,
                                            "ratio_above": UNEXPLAINED_RATIO},
                            "where": {"worst_sensor_labels": ["10", "9", "5"]}}}


def test_the_banner_reads_pass_only_when_nothing_is_significant_anywhere():
    # nothing significant: PASS
    rep = _rep(0.3, 1.05)
    assert rep["unexplained"]["status"] == "at_floor"
    passed, head, _ = report.headline(rep)
    assert passed and head.startswith("no gap")
    # the pooled p significant, the ratio guard clears it: not unexplained, and not a PASS
    rep = _rep(2.6e-12, 1.05)
    assert rep["unexplained"]["status"] == "within_floor_uncertainty" and not rep["unexplained"]["significant"]
    passed, head, _ = report.headline(rep)
    assert not passed
    assert head == ("the residual is 1.05× the floor: significant (p 3e-12) but within the floor's own "
                    "uncertainty (up to 1.2×)")
    verdict, left = report.verdict_lines(rep)
    assert "within the noise floor" not in verdict and "not significant" not in left and head in left
    # a region's p significant but within its ratio guard: said of that region
    rep = _rep(0.3, 1.05, region_p=1e-6, region_ratio=1.1)
    assert rep["unexplained"]["status"] == "within_floor_uncertainty"
    passed, head, _ = report.headline(rep)
    assert not passed and head.startswith("at height 42–60 mm the residual is 1.1× its floor: significant (p 1e-06)")
    # a region significant and above its guard: unexplained there, with its numbers
    rep = _rep(2.6e-12, 1.05, region_p=1e-9, region_ratio=2.18)
    assert rep["unexplained"]["status"] == "unexplained" and rep["unexplained"]["significant"]
    passed, head, _ = report.headline(rep)
    assert not passed
    assert head == "a gap remains unexplained at height 42–60 mm: 3.44 µT vs floor 1.58 µT, 2.18×, p 1e-09"
    # pooled significant: the amount left and the worst sensors, by their labels
    rep = _rep(1e-9, 1.9)
    passed, head, _ = report.headline(rep)
    assert not passed and head.endswith("1.9× the floor, at sensors 10, 9, 5")


def _false_alarms(kind: str, seeds, tmp_path) -> dict:
    """Seed → what noise-only data reported: the selected effects, and the pooled test or the
    regions where something was significant, or only within the floor's uncertainty."""
    bad = {}
    for seed in seeds:
        rep = noise_only_run(kind, seed, tmp_path, small=kind == "ours" and len(seeds) <= 3)
        un = rep["unexplained"]
        said = rep["selected"] + [report.region_name(g) for g in un["regions"] if g["p_holm"] < P_SIGNIFICANT]
        if un["p"] < P_SIGNIFICANT:
            said.append("pooled")
        if said or un["status"] != "at_floor":
            bad[seed] = (un["status"], said)
    return bad


@pytest.mark.parametrize("kind", ["patch", "ours"])
def test_noise_only_reports_nothing_in_any_region(kind, tmp_path):
    """Fast version of the false-alarm rate: three seeds of each bench (the slow test runs 20)."""
    assert _false_alarms(kind, (301, 302, 303), tmp_path) == {}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["patch", "ours"])
def test_false_alarm_rate_of_the_regions_in_20_noise_only_runs(kind, tmp_path):
    """Measured (docs/diagnosis.md): 0 of 20 on either bench; allowed: 1 in 20."""
    bad = _false_alarms(kind, range(2000, 2020), tmp_path)
    assert len(bad) <= 1, bad
