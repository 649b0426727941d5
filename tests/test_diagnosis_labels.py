"""The diagnosis names things as the user does: sensors by the lab's own labels
(``/array/labels``) everywhere it shows them, the noise figure by where it came from (measured
from bursts or a background capture, or assumed — from what, and what would measure it), and
the tracker's error beside what the file's repeated sensor surveys say about the markers."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import load_plan
from calib.config.sim import EffectConfig
from calib.data.dataset import read_dataset
from calib.data.writer import write_dataset
from calib.diagnosis import report
from calib.diagnosis.data import MIN_BACKGROUND_READINGS, TO_MEASURE_NOISE, marker_sigma, prepare
from calib.diagnosis.engine import diagnose
from calib.diagnosis.selftest import PATCH_BENCH, PATCH_PLAN
from calib.diagnosis.tracker import MARKER_PLAUSIBLE
from calib.sim.effects import FLOOR
from calib.sim.simulate import simulate_dataset

runner = CliRunner()
BAD = 9  # the sensor with an excess of its own: the lab's "10"


def _patch(tmp, seed: int = 5):
    """A noise-only patch run (the tracker's error undeclared, a background capture of 50)."""
    cfg = load_bench(PATCH_BENCH)
    cfg = replace(cfg, sim=replace(cfg.sim, effects=EffectConfig(set(FLOOR) | {"background"}, {}), seed=seed))
    path = tmp / f"patch-{seed}.h5"
    simulate_dataset(str(path), cfg, load_plan(PATCH_PLAN), seed=seed)
    return read_dataset(str(path))


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """The patch run with sensors labelled 1..16 and an excess (a smooth field, no catalog
    effect's form) at the sensor of index BAD only: the file and its diagnosis."""
    tmp = tmp_path_factory.mktemp("labels")
    ds = _patch(tmp)
    x, y, z = ds.pose[:, 0], ds.pose[:, 1], ds.pose[:, 2]
    e = np.zeros(ds.B.shape[:1] + ds.B.shape[2:])
    e[:, BAD] = 1.5e-6 * np.stack([np.sin(x / 0.01), np.cos(y / 0.01), np.sin((z - x) / 0.01)], axis=-1)
    path = tmp / "run1.h5"
    write_dataset(path, replace(ds, B=ds.B + e[:, None],
                                array=replace(ds.array, labels=tuple(str(i + 1) for i in range(ds.n_sensors)))))
    return path, diagnose(read_dataset(str(path)))


def test_every_sensor_named_is_named_by_its_label(labelled, tmp_path):
    path, res = labelled
    rep = res.report
    un = rep["unexplained"]
    assert rep["sensor_labels"] == [str(i + 1) for i in range(16)]
    where = un["where"]
    assert where["worst_sensors"][0] == BAD and where["worst_sensor_labels"][0] == "10"
    assert where["worst_sensor_labels"] == [str(i + 1) for i in where["worst_sensors"]]
    bad = [g for g in un["regions"] if g["kind"] == "sensor" and g["significant"]]
    assert [(g["sensor"], g["sensor_label"]) for g in bad] == [(BAD, "10")]
    assert all(g["sensor_label"] == str(g["sensor"] + 1) for g in un["regions"] if g["kind"] == "sensor")
    passed, head, _ = report.headline(rep)
    assert not passed and ("sensor 10:" in head or "sensors 10," in head), head
    # the page: every sensor by its label (no "sensor 0": that index is the lab's sensor 1)
    res_out = tmp_path / "out"
    cli = runner.invoke(app, ["diagnose", str(path), "--out", str(res_out)])
    assert cli.exit_code == 0, cli.output
    html = (res_out / "report.html").read_text()
    assert "<td>sensor 10</td>" in html and "<td>sensor 16</td>" in html and "sensor 0<" not in html
    assert "sensor 10" in " ".join(cli.output.split())  # the printed verdict
    assert json.loads((res_out / "diagnosis.json").read_text())["sensor_labels"] == rep["sensor_labels"]
    # the sensor map: each square's corner shows its label
    fig = report.figures(res)["sensors"]
    for ax in fig.axes:
        corner = {t.get_gid(): t.get_text() for t in ax.texts if (t.get_gid() or "").startswith("label ")}
        if corner:
            assert corner == {f"label {k}": str(k + 1) for k in range(16)}
    assert "label" in fig.get_suptitle()  # the title says what the corner shows


def _floor_rep(d) -> dict:
    """The fields of diagnosis.json that floor_sentence reads, for prepared data ``d``."""
    return {"floor_parts_T": {"sensor_noise": d.noise_floor_rms(), "tracker_pose": 0.0},
            "noise_floor_T": d.noise_floor_rms(), "noise_source": d.noise_source.to_json(),
            "tracker_sigma_m": {"value": None, "source": "estimated", "survey_marker_sigma_m": None,
                                "plausible_against_survey": None}}


def test_the_noise_figure_says_where_it_comes_from(tmp_path):
    ds = _patch(tmp_path)
    lsb = ds.array.lsb_T
    true = np.hypot(2.5e-7, lsb / np.sqrt(12.0))  # the plant's sensor noise and its quantisation
    # one reading per configuration, a background capture of 50: measured from its scatter
    src = prepare(ds).noise_source
    assert src.kind == "background" and src.measured and src.sigma_T == pytest.approx(true, rel=0.1)
    s = report.floor_sentence(_floor_rep(prepare(ds)))
    assert "measured from the scatter of the background captures (50 readings" in s and "assumed" not in s
    # a background too short to measure it, or none: assumed, from the sensor model's figure
    short = replace(ds, background_B=ds.background_B[:, :MIN_BACKGROUND_READINGS - 1],
                    background_t=ds.background_t[:, :MIN_BACKGROUND_READINGS - 1])
    for one in (short, replace(ds, background_B=None, background_t=None)):
        d = prepare(one)
        assert d.noise_source.kind == "sensor model" and not d.noise_measured
        assert d.noise_source.sigma_T == pytest.approx(true, rel=1e-12)
        s = report.floor_sentence(_floor_rep(d))
        assert "assumed: the QMC5883L's typical noise, 0.25 µT (its datasheet)" in s and TO_MEASURE_NOISE in s
        assert any(TO_MEASURE_NOISE in n for n in d.notes)
    # no sensor model declared: two counts of the LSB, or without one the plant's default
    bare = replace(ds, background_B=None, background_t=None)
    d = prepare(replace(bare, array=replace(ds.array, sensor_model="unknown")))
    assert d.noise_source.kind == "lsb" and d.noise_source.sigma_T == pytest.approx(np.hypot(2 * lsb, lsb / np.sqrt(12)))
    assert "for a sensor_model 'unknown' (no sensor model declared)" in d.noise_source.about
    d = prepare(replace(bare, array=replace(ds.array, sensor_model="unknown", lsb_T=None)))
    src = d.noise_source.to_json()
    assert src["kind"] == "default" and src["sigma_T"] == pytest.approx(2.5e-7) and not src["measured"]
    assert re.search(r"default sensor noise of calib/sim/plant\.py, 0\.25 µT, for a sensor_model 'unknown' "
                     r"\(no sensor model declared\)", src["about"]), src["about"]
    assert src["to_measure"] == TO_MEASURE_NOISE
    d = prepare(replace(bare, array=replace(ds.array, sensor_model="HMC5883", lsb_T=None)))
    assert "sensor_model 'HMC5883', for which calib/diagnosis/data.py has no typical noise" in d.noise_source.about


def test_an_excess_where_the_floor_is_the_assumed_noise_says_that_noise_may_be_why(tmp_path):
    """No background capture, no sensor model declared: the floor assumes two counts of the
    LSB (0.067 µT) for sensors whose noise is 0.25 µT. Far from the patch, where the tracker's
    term is small, the excess is reported — and a note says what sensor noise would account
    for it: about the plant's."""
    ds = _patch(tmp_path)
    bare = replace(ds, background_B=None, background_t=None, array=replace(ds.array, sensor_model="unknown"))
    rep = diagnose(bare).report
    assert rep["noise_source"]["kind"] == "lsb" and rep["unexplained"]["status"] == "unexplained"
    note = [n for n in rep["notes"] if n.startswith("the noise is assumed (0.0674 µT per reading, two counts")]
    assert len(note) == 1 and note[0].endswith(TO_MEASURE_NOISE)
    implied = float(re.search(r"a sensor noise of ([\d.]+) µT per reading would account", note[0])[1])
    assert implied == pytest.approx(0.25, rel=0.25)


def test_repeated_surveys_bound_the_tracker_error_and_flag_an_implausible_estimate(tmp_path):
    ds = _patch(tmp_path, seed=6)
    n = np.full(ds.n_sensors, 2)
    # the RMS about the mean of two surveys is √(1/2) of the per-axis σ·√3
    assert marker_sigma(replace(ds, survey_rms_m=np.full(ds.n_sensors, 3e-5), survey_count=n)) == pytest.approx(
        3e-5 * np.sqrt(2.0 / 3.0))
    assert marker_sigma(ds) is None
    assert marker_sigma(replace(ds, survey_rms_m=np.full(ds.n_sensors, 3e-5), survey_count=np.ones(16))) is None
    # markers scattering by 0.03 mm per axis; the tracker's error (0.21 mm) is estimated near 7× that
    marker = 3e-5
    rep = diagnose(replace(ds, survey_rms_m=np.full(ds.n_sensors, marker * np.sqrt(3.0)),
                           survey_count=np.full(ds.n_sensors, 10 ** 6))).report
    tr = rep["tracker_sigma_m"]
    assert tr["source"] == "estimated" and tr["survey_marker_sigma_m"] == pytest.approx(marker, rel=1e-5)
    assert tr["value"] > MARKER_PLAUSIBLE * marker and tr["plausible_against_survey"] is False
    note = [x for x in rep["notes"] if "surveyed marker" in x]
    assert len(note) == 1 and "\n" not in note[0] and "0.03 mm per axis" in note[0]
    s = report.floor_sentence(rep)
    assert "repeated sensor surveys scatter by 0.03 mm per axis per marker" in s and "implausibly large" in s
    # the estimator is not replaced: the survey only bounds it
    assert tr["value"] == pytest.approx(diagnose(ds).report["tracker_sigma_m"]["value"], rel=1e-12)
