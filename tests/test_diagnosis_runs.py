"""calib diagnose RUN1.h5 RUN2.h5 …: several runs of one bench fitted jointly, each run on its
own survey, validated by leaving one run out."""

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses
from calib.config.sim import EffectConfig
from calib.data.dataset import DatasetError, read_dataset
from calib.data.writer import write_dataset
from calib.diagnosis.data import prepare
from calib.diagnosis.runs import RunContext, RunsPhysics, check_same_hardware, combine, diagnose_jointly
from calib.diagnosis.selftest import BASE
from calib.sim.simulate import simulate_dataset
from pirnet.augmented import Physics
from pirnet.geometry import SensorArray

runner = CliRunner()
GAIN = {"sensor_gain": {"sigma": 0.02}}  # a 2 % per-sensor gain spread, shared by the runs


def _bench(array: SensorArray | None = None, seed: int = 41):
    cfg = load_bench()
    arr = cfg.array
    array = array or SensorArray.grid(3, 3, 0.04, sensor_model=arr.sensor_model, full_scale_T=arr.full_scale_T,
                                      lsb_T=arr.lsb_T)
    sim = replace(cfg.sim, seed=seed, effects=EffectConfig(set(BASE) | set(GAIN), GAIN))
    return replace(cfg, array=array, sim=sim)


def _plan(n_xy: int, seed: int, background_samples: int = 20) -> Plan:
    poses = grid_plan_poses((-0.04, 0.04, n_xy), (-0.04, 0.04, n_xy), (0.045, 0.09, 3), 1, (30.0, 150.0), seed=seed)
    return Plan("runs", poses, samples_per_config=4, settle_s=0.1, background=("before",),
                background_samples=background_samples)


@pytest.fixture(scope="module")
def three_runs(tmp_path_factory):
    """Three runs of one bench (one hidden truth: the same gains), one simulation cut in three,
    so the runs' noise is independent; written as three files."""
    tmp = tmp_path_factory.mktemp("runs")
    whole = tmp / "whole.h5"
    simulate_dataset(str(whole), _bench(), _plan(6, seed=5))  # 108 configurations
    ds = read_dataset(str(whole))
    order = np.random.default_rng(0).permutation(ds.n_configs)
    paths = []
    for r in range(3):
        part = ds.take(np.sort(order[r::3]))
        part = replace(part, attrs={k: v for k, v in part.attrs.items() if k != "configs_taken"})
        p = tmp / f"run{r + 1}.h5"
        write_dataset(p, part)
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def joint_cli(three_runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("joint")
    res = runner.invoke(app, ["diagnose", *map(str, three_runs), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out, res.output


def test_three_runs_sharing_a_gain_select_it_and_every_withheld_run_improves(joint_cli, three_runs):
    out, _ = joint_cli
    rep = json.loads((out / "diagnosis.json").read_text())
    assert "sensor_gain" in rep["selected"]
    assert not {"sensor_position", "array_pose", "ferromagnetic"} & set(rep["selected"])
    assert rep["method"]["folds"].startswith("leave one run out")
    rows = rep["runs"]
    assert [r["dataset"] for r in rows] == [str(p) for p in three_runs]
    for r in rows:
        # predicted by the physics fitted on the two other runs only
        assert r["heldout_rms_after_T"] < 0.6 * r["heldout_rms_before_T"], r
        assert r["heldout_rms_after_T"] < 1.5 * r["noise_floor_T"], r
        assert r["pose_error_after_mm"]["mean"] < r["pose_error_before_mm"]["mean"], r
    # the fitted gains are the plant's (hidden truth: the bench's seed), from all runs
    from calib.sim.plant import Plant

    cfg = _bench()
    truth = Plant(cfg.array, cfg.magnet, cfg.sim.effects, seed=cfg.sim.seed).gain - 1.0
    phys = json.loads((out / "physics.json").read_text())
    fitted = np.asarray(phys["params"]["sensor_gain"]).reshape(-1, 3)
    if "moment_scale" not in phys["params"]:  # a common gain is a moment scale: compare the spread
        fitted, truth = fitted - fitted.mean(), truth - truth.mean()
    assert np.sqrt(np.mean((fitted - truth) ** 2)) < 0.25 * np.sqrt(np.mean(truth**2))
    assert phys["fitted_on_runs"] == [str(p) for p in three_runs]


def test_the_cli_writes_the_per_run_table_into_the_report(joint_cli, three_runs):
    out, output = joint_cli
    html = (out / "report.html").read_text()
    assert "Each run withheld" in html and "leaving one run out" in html
    # the three runs are one survey: no deformation, no move, each with its unit and its frame
    assert "survey deformed" in html and "<td>none: the same survey</td><td>0 µm, 0°</td>" in html
    assert "common array frame (given, not built from each run" in html
    for p in three_runs:
        assert str(p) in html
    assert "each run withheld" in output  # the printed table


def test_the_survey_against_run_1_is_given_in_frames_where_it_means_something():
    """A patch moved by 15 µm and turned by 0.05° between runs in the tracker's frame, its
    sensor "6" bent by 40 µm: the deformation (after the best rigid alignment) names that
    sensor in any frame; the rigid move is given where the files share their frame, and is
    not where each run's array frame is built from its own survey (there every run's sensors
    are centred, so their array-frame positions show ~0 however far the patch moved)."""
    from types import SimpleNamespace

    from calib.diagnosis.runs import RIGID_OWN, RIGID_TABLE, survey_comparison
    from pirnet.rigid import Transform

    arr = SensorArray.grid(4, 4, 0.018, labels=tuple(str(i + 1) for i in range(16)))
    bent = arr.positions.copy()
    bent[5, 2] += 40e-6
    T = Transform.from_rotvec([0.0, 0.0, np.radians(0.05)], [15e-6, 0.0, 0.0])
    runs = [SimpleNamespace(array=arr, attrs={}), SimpleNamespace(array=replace(arr, positions=T.apply(bent)), attrs={})]
    rows, frames = survey_comparison(runs)
    assert rows[0]["deformation_max_m"] < 1e-12 and rows[0]["rigid_move_m"] < 1e-12
    r = rows[1]
    assert rows[0]["same_survey"] and not r["same_survey"]
    assert r["deformation_max_sensor"] == "6" and 0.8 * 40e-6 < r["deformation_max_m"] < 40e-6
    assert int(np.argmax(r["deformation_m"])) == 5 and len(r["deformation_m"]) == 16
    centroid_move = np.linalg.norm(T.apply(bent).mean(axis=0) - arr.positions.mean(axis=0))
    assert r["rigid_move_m"] == pytest.approx(centroid_move, rel=1e-6) and 14e-6 < r["rigid_move_m"] < 16e-6
    assert r["rigid_turn_deg"] == pytest.approx(0.05, rel=0.05)
    assert frames["rigid"].startswith("the array's rigid move") and "Kabsch" in frames["deformation"]
    # each run in an array frame built from its own survey: centred, so no rigid move to give
    own = [SimpleNamespace(array=replace(a.array, positions=a.array.positions - a.array.positions.mean(axis=0)),
                           attrs={"import_frame": "built from the sensor positions"}) for a in runs]
    assert np.linalg.norm(own[1].array.positions.mean(axis=0) - own[0].array.positions.mean(axis=0)) < 1e-12
    rows2, frames2 = survey_comparison(own)
    assert rows2[1]["rigid_move_m"] is None and frames2["rigid"] == RIGID_OWN
    assert rows2[1]["deformation_max_m"] == pytest.approx(r["deformation_max_m"], rel=1e-6)
    # ... unless each file records the transform its frame was built with (calib import does)
    for a, b in zip(own, runs):
        a.attrs["import_frame_matrix"] = Transform(np.eye(3), -b.array.positions.mean(axis=0)).matrix
    rows3, frames3 = survey_comparison(own)
    assert rows3[1]["rigid_move_m"] == pytest.approx(r["rigid_move_m"], rel=1e-6)
    assert rows3[1]["rigid_turn_deg"] == pytest.approx(r["rigid_turn_deg"], rel=1e-6)
    assert frames3["rigid"] == RIGID_TABLE


def test_runs_of_another_array_or_magnet_are_refused_in_one_line(three_runs, tmp_path):
    a = read_dataset(str(three_runs[0]))
    other_id = replace(a, path="other-id.h5", attrs={**a.attrs, "array_id": "patch-7"})
    with pytest.raises(DatasetError, match=r"^other-id\.h5: another sensor array \(array_id 'patch-7'"):
        check_same_hardware([a, other_id])
    arr = SensorArray.grid(2, 2, 0.04)
    fewer = replace(a, path="four.h5", array=arr, B=a.B[:, :, :4])
    with pytest.raises(DatasetError, match=r"^four\.h5: another sensor array \(4 sensors"):
        check_same_hardware([a, fewer])
    from pirnet.geometry import MagnetSpec

    cyl = replace(a, path="cyl.h5", magnet=MagnetSpec("cylinder", 0.01, 0.0, 0.01, grade="N42"),
                  attrs={k: v for k, v in a.attrs.items() if k != "magnet_id"})
    with pytest.raises(DatasetError, match=r"^cyl\.h5: another magnet"):
        check_same_hardware([a, cyl])
    with pytest.raises(DatasetError, match="given twice"):
        check_same_hardware([a, read_dataset(str(three_runs[1])), read_dataset(str(three_runs[0]))])
    # through the command: exit 2, one line naming the file, nothing written
    p = tmp_path / "other.h5"
    write_dataset(p, replace(a, attrs={**a.attrs, "array_id": "patch-7"}))
    out = tmp_path / "out"
    res = runner.invoke(app, ["diagnose", str(three_runs[0]), str(p), "--out", str(out)])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and str(p) in lines[0] and "another sensor array" in lines[0]
    assert not out.exists()  # refused before the output folder is made


def test_each_configuration_is_evaluated_on_its_own_runs_survey():
    rng = np.random.default_rng(3)
    a0 = SensorArray.grid(3, 3, 0.04)
    a1 = SensorArray(a0.positions + rng.normal(scale=2e-3, size=(9, 3)))
    from pirnet.geometry import MagnetSpec

    mag = MagnetSpec.paper_ring()
    g = rng.normal(scale=0.02, size=27)
    P = np.c_[rng.uniform(-0.03, 0.03, (6, 2)), rng.uniform(0.05, 0.08, 6), np.tile([0.0, 0.0, 1.0], (6, 1))]
    run = np.array([0, 1, 0, 1, 1, 0])
    phys = RunsPhysics(a0, mag, {"sensor_gain": g, "sensor_position": np.full(27, 1e-4)},
                       arrays=(a0, a1), backgrounds=(None, None))
    got = phys.predict(P, RunContext(run=run))
    for r, arr in enumerate((a0, a1)):
        want = Physics(arr, mag, phys.params).predict(P[run == r])
        np.testing.assert_allclose(got[run == r], want, rtol=1e-12)  # shared gains, own survey
    with pytest.raises(ValueError):
        phys.predict(P)  # without each configuration's run there is no array to use


def test_runs_with_their_own_surveys_share_the_gain_and_keep_their_geometry(tmp_path):
    """A flexible patch re-surveyed for every run: each run's file carries where its sensors
    were (1.5 mm apart from run to run); the gains are the same chips'. The joint diagnosis
    uses each run's own survey, finds the gain, and needs no geometry correction."""
    base = _bench()
    rng = np.random.default_rng(8)
    dss = []
    for r in range(3):
        arr = replace(base.array, positions=base.array.positions + rng.normal(scale=1.5e-3, size=(9, 3)))
        p = tmp_path / f"survey{r}.h5"
        # same bench seed: the same hidden gains; another plan and background length, other noise
        simulate_dataset(str(p), replace(base, array=arr), _plan(5, seed=20 + r, background_samples=20 + 7 * r))
        dss.append(read_dataset(str(p)))
    moved = np.max(np.linalg.norm(dss[1].array.positions - dss[0].array.positions, axis=1))
    assert moved > 2e-3
    res = diagnose_jointly(dss, candidates=("sensor_gain", "sensor_position", "array_pose", "moment_scale"))
    rep = res.report
    assert "sensor_gain" in rep["selected"] and "sensor_position" not in rep["selected"]
    sv = rep["survey_vs_run_1"]
    assert sv[0]["deformation_max_m"] < 1e-12 and sv[0]["rigid_move_m"] < 1e-12
    # 1.5 mm per sensor and axis at random: mostly a deformation, in a frame the files share
    assert min(s["deformation_max_m"] for s in sv[1:]) > 2e-3
    assert rep["survey_frames"]["rigid"].startswith("the array's rigid move from run 1")
    assert all(s["rigid_move_m"] is not None for s in sv)
    for row in rep["runs"]:
        assert row["heldout_rms_after_T"] < 1.5 * row["noise_floor_T"], row
        # LM on each withheld run's own survey with the gains fitted on the other runs
        assert row["pose_error_after_mm"]["mean"] < 0.5 * row["pose_error_before_mm"]["mean"], row
    # the point dipole itself is near the floor-plus-gain level on each run: had a run been
    # evaluated on run 1's survey, its sensors 1.5 mm off would leave far more
    d = combine([prepare(ds) for ds in dss], ["a", "b", "c"])
    assert len(d.folds) == 3  # the folds are the runs: each withheld whole, fitted on the others
    for r, (train, test) in enumerate(d.folds):
        assert set(d.run[test]) == {r} and set(d.run[train]) == {0, 1, 2} - {r}
        assert test.size + train.size == d.n_configs
    wrong = replace(res.physics, params={})  # run 1's array for every configuration
    idx = d.run_configs(1)
    r_wrong = wrong.predict(d.pose[idx], d.ctx.take(idx)) - d.B[idx]
    assert np.sqrt(np.mean(r_wrong**2)) > 2.0 * rep["runs"][1]["heldout_rms_before_T"]
    # physics.json: the first run's survey, the parameters of all runs
    assert isinstance(res.physics, Physics) and not isinstance(res.physics, RunsPhysics)
    assert np.array_equal(res.physics.array.positions, dss[0].array.positions)


def test_one_dataset_behaves_as_before(three_runs, tmp_path):
    """One DATASET takes the single-run path: K-fold by configuration, no per-run table."""
    out = tmp_path / "one"
    res = runner.invoke(app, ["diagnose", str(three_runs[0]), "--out", str(out)])
    assert res.exit_code == 0, res.output
    rep = json.loads((out / "diagnosis.json").read_text())
    assert "runs" not in rep and rep["folds"] == 3 and rep["dataset"] == str(three_runs[0])
    assert "Each run withheld" not in (out / "report.html").read_text()
    res = runner.invoke(app, ["diagnose", *map(str, three_runs[:2]), "--subset", "x.json", "--out", str(out)])
    assert res.exit_code == 2 and "--subset" in res.output


def test_the_sensor_by_sensor_normal_equations_equal_the_dense_products():
    from types import SimpleNamespace

    from calib.diagnosis.data import DiagnosisData
    from calib.diagnosis.fit import jacobian, normal_equations
    from pirnet.augmented import Context
    from pirnet.geometry import MagnetSpec

    rng = np.random.default_rng(0)
    arr = SensorArray.grid(3, 3, 0.04)
    mag = MagnetSpec.paper_ring()
    C, N = 7, arr.n
    P = np.c_[rng.uniform(-0.03, 0.03, (C, 2)), rng.uniform(0.05, 0.08, C), np.tile([0.0, 0.0, 1.0], (C, 1))]
    B = rng.normal(scale=1e-5, size=(C, N, 3))
    w = rng.uniform(0.5, 2.0, size=(C, N, 3)) / 1e-7
    w[0, 2] = 0.0  # an unused reading
    d = DiagnosisData(SimpleNamespace(array=arr, magnet=mag), B, w, 1 / np.maximum(w, 1), np.ones_like(B),
                      np.zeros_like(B), P, Context(), [(np.arange(C), np.arange(C))])
    free = ["moment_scale", "sensor_gain", "array_pose", "sensor_position"]
    phys = Physics(arr, mag, {"moment_scale": np.array([0.01]), "sensor_gain": rng.normal(scale=0.02, size=3 * N),
                              "array_pose": rng.normal(scale=1e-4, size=6),
                              "sensor_position": rng.normal(scale=1e-4, size=3 * N)})
    idx = np.arange(C)
    r = rng.normal(size=C * N * 3)
    J = np.concatenate([jacobian(phys, e, d, idx) for e in free], axis=1)
    A, g = normal_equations(phys, free, d, idx, r)
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-10, atol=1e-10 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-10 * np.abs(J.T @ r).max())
    for only in (["sensor_gain"], ["array_pose", "moment_scale"]):
        Jo = np.concatenate([jacobian(phys, e, d, idx) for e in only], axis=1)
        Ao, go = normal_equations(phys, only, d, idx, r)
        np.testing.assert_allclose(Ao, Jo.T @ Jo, rtol=1e-10, atol=1e-10 * np.abs(Jo.T @ Jo).max())
        np.testing.assert_allclose(go, Jo.T @ r, rtol=1e-10, atol=1e-10 * np.abs(Jo.T @ r).max())
