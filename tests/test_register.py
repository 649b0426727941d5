"""`calib register`: the three registrations found on a simulated bench whose registrations
are wrong by a known amount, the bench file written back with its comments, the refusals,
the real bench's robot registration over (fake) RTDE, and the records `calib bench check` reads.

The simulated truth is :mod:`calib.sim.world`: procedures/bench/sim-misregistered.toml puts
each registration 2 mm / 1° off it. "Recovered" means within 0.1 mm / 0.05° of the truth, as
the rigid displacement in the array frame (:func:`pirnet.rigid.transform_error`).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import shutil
import sys
import tomllib
import types

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.bench.check import registration_checks
from calib.bench.connect import make_plant, open_bench
from calib.cli import app
from calib.config.bench import load_bench, registration_values
from calib.config.loader import PROCEDURES_DIR
from calib.diagnosis.files import PHYSICS_SCHEMA
from calib.sim.world import sim_world
from pirnet.pose import axis_angle_between, rotation_angle, rotvec_to_matrix
from pirnet.rigid import Transform, transform_error

runner = CliRunner()
BENCH_DIR = PROCEDURES_DIR / "bench"
MISREG = BENCH_DIR / "sim-misregistered.toml"
TOL_M, TOL_RAD = 1e-4, math.radians(0.05)


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture()
def benches(tmp_path):
    """sim.toml and sim-misregistered.toml copied side by side (the latter extends the former)."""
    for name in ("sim.toml", "sim-misregistered.toml"):
        shutil.copy(BENCH_DIR / name, tmp_path / name)
    return tmp_path


# ------------------------------------------------------------------ the simulated truth


def test_the_hidden_errors_have_their_configured_size_and_move_only_the_truth():
    cfg = load_bench(MISREG)
    w = sim_world(cfg)
    for E in (w.robot_error(cfg), w.tracker_error(cfg)):
        assert np.linalg.norm(E.t) == pytest.approx(0.002, abs=1e-12)
        assert rotation_angle(E.R) == pytest.approx(math.radians(1.0), abs=1e-12)
    # the magnet: 2 mm further and its axis 1° turned, on top of the plant's own offset and tilt
    clean = load_bench(BENCH_DIR / "sim.toml")
    bad, good = make_plant(cfg), make_plant(clean)
    assert np.linalg.norm(bad.magnet_offset_body - good.magnet_offset_body) == pytest.approx(0.002, abs=1e-12)
    turn = axis_angle_between(bad.magnet_axis_body, good.magnet_axis_body)
    assert turn == pytest.approx(math.radians(1.0), abs=1e-9)
    # without [sim.registration_error] the file is the truth
    wc = sim_world(clean)
    assert np.allclose(wc.base_to_array.matrix, clean.geometry.base_to_array.matrix)
    assert np.allclose(wc.tracker_to_array.matrix, clean.registration.tracker_to_array.matrix)
    assert np.allclose(wc.magnet_error_body.matrix, np.eye(4))


def test_the_simulated_devices_see_the_truth_and_the_file_reads_it_wrongly():
    """The arm puts the body where the true robot registration says, the tracker sees it
    through the true tracker registration, and the file's registration turns that into a
    pose displaced by exactly the tracker error."""
    cfg = load_bench(MISREG)
    target = np.array([0.02, -0.03, 0.10, 1.0, 0.0, 0.0])  # the magnet across the flange: tool down
    from calib.bench.devices.robot.envelope import plan_tcp_targets

    with open_bench(cfg) as bench:
        w = bench.world
        tcp = plan_tcp_targets(target[None], cfg.geometry, cfg.envelope)[0][0]
        bench.robot.move_to(tcp)
        R_body, t_body = bench.plant.body_pose_at()
        samples = bench.tracker.read_window(cfg.tracker_body, n=400)
    # the arm: the target, moved by the robot's hidden error (within its repeatability)
    assert np.linalg.norm(t_body - w.robot_error(cfg).apply(target[:3])) < 2e-4
    from calib.bench.devices.tracker.registration import average_magnet_pose

    pose, _ = average_magnet_pose(cfg.registration, samples)
    expect = w.tracker_error(cfg).inverse().apply(t_body)
    assert np.linalg.norm(pose[:3] - expect) < 3e-5  # the tracker's noise over 400 samples
    assert np.linalg.norm(pose[:3] - t_body) > 5e-4  # and the error is really there


# ------------------------------------------------------------------ the commands on the simulated bench


def test_robot_array_finds_the_hidden_error_and_writes_a_new_file_that_keeps_the_comments(benches):
    b1 = benches / "b1.toml"
    r = invoke("register", "robot-array", "--bench", benches / "sim-misregistered.toml", "--out", b1)
    assert r.exit_code == 0, r.output
    truth = sim_world(load_bench(MISREG)).base_to_array
    before = transform_error(load_bench(MISREG).geometry.base_to_array, truth)
    after = transform_error(load_bench(b1).geometry.base_to_array, truth)
    assert before == pytest.approx((0.002, math.radians(1.0)), rel=1e-9)
    assert after[0] < TOL_M and after[1] < TOL_RAD, after
    moved, turned = transform_error(load_bench(b1).geometry.base_to_array, load_bench(MISREG).geometry.base_to_array)
    assert "RMS residual" in r.output and f"{moved * 1e3:.3f} mm" in r.output  # the before/after change
    assert f"{math.degrees(turned):.4f}°" in r.output
    text = b1.read_text()
    source = (benches / "sim-misregistered.toml").read_text()
    for line in source.splitlines():  # every comment of the user's file is still there
        if line.lstrip().startswith("#"):
            assert line in text
    rec = tomllib.loads(text)["registrations"]["robot_array"]
    assert (dt.datetime.now(dt.UTC) - rec["date"]).total_seconds() < 600
    assert rec["n_points"] == 5 and len(rec["points_base_m"]) == 5 and rec["rms_m"] < 2e-4
    # the simulated world did not move with the new registration
    w0, w1 = sim_world(load_bench(MISREG)), sim_world(load_bench(b1))
    assert np.allclose(w0.base_to_array.matrix, w1.base_to_array.matrix)
    assert np.allclose(w0.tracker_to_array.matrix, w1.tracker_to_array.matrix)
    # the source is untouched, and a second run does not overwrite without --overwrite
    assert (benches / "sim-misregistered.toml").read_text() == source
    r = invoke("register", "robot-array", "--bench", benches / "sim-misregistered.toml", "--out", b1)
    assert r.exit_code == 2 and "exists" in r.output


@pytest.mark.parametrize("method", ["probe", "hand-eye"])
def test_tracker_array_finds_the_hidden_error(benches, method):
    b1, b2 = benches / "b1.toml", benches / "b2.toml"
    assert invoke("register", "robot-array", "--bench", benches / "sim-misregistered.toml", "--out", b1).exit_code == 0
    r = invoke("register", "tracker-array", "--bench", b1, "--out", b2, "--method", method)
    assert r.exit_code == 0, r.output
    truth = sim_world(load_bench(MISREG)).tracker_to_array
    err = transform_error(load_bench(b2).registration.tracker_to_array, truth)
    assert err[0] < TOL_M and err[1] < TOL_RAD, err
    rec = load_bench(b2).registrations["tracker_array"]
    assert rec.method.startswith("fiducials" if method == "probe" else "hand-eye")
    assert "robot_array" in load_bench(b2).registrations  # the earlier record is kept
    if method == "hand-eye":
        assert "the body on the TCP" in r.output and rec.n_points == 15


def test_in_place_replaces_the_file_after_a_backup(benches):
    src = benches / "sim-misregistered.toml"
    old = src.read_bytes()
    r = invoke("register", "robot-array", "--bench", src, "--in-place")
    assert r.exit_code == 0, r.output
    backups = list(benches.glob("sim-misregistered.toml.bak-*"))
    assert len(backups) == 1 and backups[0].read_bytes() == old
    assert "robot_array" in load_bench(src).registrations
    assert "the old file is" in r.output


def test_the_refusals_write_nothing(benches, tmp_path):
    src = benches / "sim-misregistered.toml"
    out = tmp_path / "new.toml"
    cases = [
        (["robot-array", "--bench", src], "give --out"),
        (["robot-array", "--bench", src, "--out", out, "--in-place"], "not both"),
        (["robot-array", "--bench", tmp_path / "nope.toml", "--out", out], "no such file"),
        (["robot-array", "--bench", src, "--out", out, "--max-rms-mm", "0.001"], "RMS residual"),
        (["tracker-array", "--bench", src, "--out", out, "--method", "laser"], "--method laser"),
        (["tracker-array", "--bench", src, "--out", out, "--method", "hand-eye", "--max-tilt-deg", "70"],
         "max_tilt_deg"),
        (["tracker-array", "--bench", src, "--out", out, "--method", "hand-eye", "--max-rms-mm", "0.001"],
         "hand-eye RMS residual"),
        (["tracker-array", "--bench", src, "--out", out, "--method", "hand-eye", "--fiducials", src],
         "--fiducials is for --method probe"),
    ]
    # fiducials on one line: the rotation about it is not determined
    line = tmp_path / "line.toml"
    line.write_text('[fiducials]\npoints_m = [[-0.1, 0.0, 0.0], [0.0, 0.0005, 0.0], [0.1, 0.0, 0.0], [0.05, -0.0005, 0.0]]\n')
    cases.append((["robot-array", "--bench", src, "--out", out, "--fiducials", line], "collinear"))
    cases.append((["tracker-array", "--bench", src, "--out", out, "--method", "probe", "--fiducials", line],
                  "collinear"))
    # a bench without a pointer cannot use --method probe
    nopointer = benches / "nopointer.toml"
    nopointer.write_text((BENCH_DIR / "sim.toml").read_text().replace('probe_id = "probe"', "# no pointer"))
    cases.append((["tracker-array", "--bench", nopointer, "--out", out, "--method", "probe"], "probe_id is not set"))
    for args, said in cases:
        r = invoke("register", *args)
        assert r.exit_code == 2, (args, r.output)
        assert said in " ".join(r.output.split()), (args, r.output)
        assert not out.exists(), args


# ------------------------------------------------------------------ from a diagnosis


def _physics(cfg, path, *, params, registration=True, **extra):
    doc = {"schema": PHYSICS_SCHEMA, "dataset": "run.h5", "params": params, "array_id": cfg.array_id,
           "magnet_id": cfg.magnet_id, **extra}
    if registration:
        doc["registration"] = registration_values(cfg)
    path.write_text(json.dumps(doc))
    return path


def test_from_diagnosis_applies_the_magnet_and_the_array_corrections(benches, tmp_path):
    src = benches / "sim-misregistered.toml"
    cfg = load_bench(src)
    d, (a, b) = np.array([4e-4, -1e-3, 1.5e-3]), (0.02, -0.05)
    tau, omega = np.array([3e-4, -2e-4, 1e-4]), np.array([0.002, -0.001, 0.004])
    phys = _physics(cfg, tmp_path / "physics.json", params={
        "magnet_offset": d.tolist(), "magnetization_tilt": [a, b], "array_pose": [*tau, *omega],
        "sensor_gain": [0.0] * 75})
    out = tmp_path / "b3.toml"
    r = invoke("register", "from-diagnosis", phys, "--bench", src, "--out", out)
    assert r.exit_code == 0, r.output
    new = load_bench(out)
    assert np.allclose(new.registration.magnet_offset_body_m, cfg.registration.magnet_offset_body_m + d, atol=1e-12)
    assert np.allclose(new.registration.magnet_axis_body, np.array([a, b, 1.0]) / math.sqrt(1 + a * a + b * b),
                       atol=1e-9)
    E = Transform(rotvec_to_matrix(omega), tau)
    want = E.inverse() @ cfg.registration.tracker_to_array
    assert np.allclose(new.registration.tracker_to_array.matrix, want.matrix, atol=1e-9)
    assert set(new.registrations) == {"body_magnet", "tracker_array"}
    assert new.registrations["body_magnet"].data["physics_sha256"]
    # the poses the new file gives are the diagnosed ones: a label moves as the diagnosis says
    p_trk, q_trk = np.array([0.1, 0.2, 0.7]), np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    old_pose = cfg.registration.magnet_pose_from(p_trk, q_trk)
    new_pose = new.registration.magnet_pose_from(p_trk, q_trk)
    R_body = cfg.registration.tracker_to_array.R @ Transform.from_quat(q_trk).R
    assert np.allclose(E.apply(new_pose[:3]), old_pose[:3] + R_body @ d, atol=1e-9)
    # applied once: the same physics on the corrected file is refused (its registration differs)
    r = invoke("register", "from-diagnosis", phys, "--bench", out, "--out", tmp_path / "b4.toml")
    assert r.exit_code == 2 and "another registration" in r.output
    # the robot's registration measured again since the collection does not matter
    rb = tmp_path / "robot-again.toml"
    assert invoke("register", "robot-array", "--bench", src, "--out", rb).exit_code == 0
    r = invoke("register", "from-diagnosis", phys, "--bench", rb, "--out", tmp_path / "b5.toml")
    assert r.exit_code == 0, r.output
    assert "sensor_gain" not in r.output


def test_from_diagnosis_refusals(benches, tmp_path):
    src = benches / "sim-misregistered.toml"
    cfg = load_bench(src)
    out = tmp_path / "b.toml"
    other = _physics(cfg, tmp_path / "other.json", params={"magnet_offset": [0, 0, 1e-3]}, array_id="array-999")
    none = _physics(cfg, tmp_path / "none.json", params={"sensor_gain": [0.0] * 75})
    notphys = tmp_path / "diagnosis.json"
    notphys.write_text(json.dumps({"schema": "pirnet-diagnosis/1"}))
    for phys, said in ((other, "array_id 'array-999'"), (none, "no registration to correct"),
                       (notphys, "not a pirnet-physics/1 file (schema 'pirnet-diagnosis/1')"), (tmp_path / "missing.json", "no such file")):
        r = invoke("register", "from-diagnosis", phys, "--bench", src, "--out", out)
        assert r.exit_code == 2 and said in " ".join(r.output.split()), (phys, r.output)
        assert not out.exists()
    # a physics file from before datasets recorded their registration: applied, with a warning
    old = _physics(cfg, tmp_path / "old.json", params={"magnet_offset": [0, 0, 1e-3]}, registration=False)
    r = invoke("register", "from-diagnosis", old, "--bench", src, "--out", out)
    assert r.exit_code == 0 and "does not record the registration" in " ".join(r.output.split())


def test_a_collected_dataset_records_its_registration_for_the_diagnosis(tmp_path):
    from calib.data.dataset import read_dataset
    from calib.diagnosis.files import physics_file_document
    from pirnet.augmented import Physics

    out = tmp_path / "run.h5"
    r = invoke("simulate", "--bench", MISREG, "--plan", PROCEDURES_DIR / "plans" / "test-120.toml", "--out", out)
    assert r.exit_code == 0, r.output
    ds = read_dataset(str(out))
    assert json.loads(ds.attrs["registration"]) == registration_values(load_bench(MISREG))
    doc = physics_file_document(Physics(ds.array, ds.magnet, {}), ds)
    assert doc["registration"] == registration_values(load_bench(MISREG))


# ------------------------------------------------------------------ a real bench: the robot over RTDE


def test_robot_array_on_a_real_bench_reads_rtde_only_and_the_operator_can_skip(tmp_path, monkeypatch):
    from fake_rtde import FakeURController

    bench = tmp_path / "lab.toml"
    bench.write_text((BENCH_DIR / "real-template.toml").read_text().replace(
        'names = ["A", "B", "C", "D"]', 'names = ["A", "B", "C", "D", "E"]').replace(
        "[-0.10, 0.10, 0.0]]", "[-0.10, 0.10, 0.0], [0.0, 0.12, 0.0]]"))
    cfg = load_bench(bench)
    truth = Transform.from_pose6([0.45, -0.02, -0.06, 0.01, -0.02, 0.03])  # base_to_array
    ctrl = FakeURController()
    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=ctrl.receive_factory))

    def no_control(host):
        raise AssertionError("the registration must not start the control interface")

    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=no_control))
    answers = iter(["", "s", "", "", ""])  # B skipped
    fid = dict(zip(cfg.fiducials.names, cfg.fiducials.points_m))
    down = np.diag([1.0, -1.0, -1.0])

    def operator(message):  # jogs the arm's tip onto the fiducial named in the message, presses Enter
        name = message.split("fiducial ")[1].split(" ")[0]
        a2b = truth.inverse()
        ctrl.pose = np.r_[a2b.apply(fid[name]), Transform(a2b.R @ down).rotvec]
        return next(answers)

    monkeypatch.setattr("calib.cli.register._ask", operator)
    out = tmp_path / "lab-registered.toml"
    r = invoke("register", "robot-array", "--bench", bench, "--out", out)
    assert r.exit_code == 0, r.output
    new = load_bench(out)
    err = transform_error(new.geometry.base_to_array, truth)
    assert err[0] < 1e-9 and err[1] < 1e-9
    assert new.registrations["robot_array"].data["points"] == ["A", "C", "D", "E"]
    assert ctrl.n_moveL == 0
    # q stops: nothing written
    answers = iter(["", "q"])
    r = invoke("register", "robot-array", "--bench", bench, "--out", tmp_path / "b.toml")
    assert r.exit_code == 2 and "stopped by the operator at fiducial B" in r.output
    assert not (tmp_path / "b.toml").exists()


def test_tracker_pointer_on_a_real_bench_asks_again_when_the_pointer_moved(tmp_path, monkeypatch):
    from calib.bench.devices.tracker.base import RigidBodySample

    bench = tmp_path / "lab.toml"
    bench.write_text((BENCH_DIR / "real-template.toml").read_text().replace(
        "probe_tip_m = [0.0, 0.0, 0.0]", "probe_tip_m = [0.0, 0.0, 0.1]"))
    cfg = load_bench(bench)
    truth = Transform.from_pose6([0.1, -0.2, 0.9, 2.9, 0.3, -0.1])  # tracker_to_array
    rng = np.random.default_rng(3)

    class Pointer:  # the tracker, looking at the pointer the operator holds
        shake_m = 0.0
        tip_array = np.zeros(3)
        reads = 0

        def connect(self):
            pass

        def close(self):
            pass

        def read_window(self, body_id, n):
            assert body_id == "pointer"
            self.reads += 1
            R = Transform.from_rotvec([0.2, -0.1, 0.3]).R  # pointer -> array
            out = []
            for k in range(n):
                tip = self.tip_array + rng.normal(scale=self.shake_m, size=3)
                origin = tip - R @ cfg.tracker_probe_tip_m
                a2t = truth.inverse()
                q = Transform(a2t.R @ R).quat_wxyz
                out.append(RigidBodySample(float(k), None, k, body_id, a2t.apply(origin), q, True))
            return out

    pointer = Pointer()
    monkeypatch.setattr("calib.bench.connect._real_tracker", lambda cfg: pointer)
    fid = dict(zip(cfg.fiducials.names, cfg.fiducials.points_m))
    seen = []

    def operator(message):
        name = message.split("fiducial ")[1].split(" ")[0]
        seen.append(message.split(" fiducial")[0])
        pointer.tip_array = fid[name]
        first_try = seen[-1] == "Hold the tracker's pointer tip on"
        pointer.shake_m = 3e-3 if name == "B" and first_try else 0.0  # B: the hand shook at first
        return ""

    monkeypatch.setattr("calib.cli.register._ask", operator)
    out = tmp_path / "lab-registered.toml"
    r = invoke("register", "tracker-array", "--bench", bench, "--out", out, "--samples", "50")
    assert r.exit_code == 0, r.output
    assert "the pointer moved while it was read" in r.output and "Hold the pointer still on" in seen
    assert pointer.reads == 5  # B read twice
    err = transform_error(load_bench(out).registration.tracker_to_array, truth)
    assert err[0] < 1e-9 and err[1] < 1e-9


def test_hand_eye_on_a_real_bench_drives_the_ur_through_checked_poses(tmp_path, monkeypatch):
    from fake_rtde import FakeURController

    from calib.bench.devices.robot.envelope import check_move
    from calib.bench.devices.tracker.base import RigidBodySample

    bench = tmp_path / "lab.toml"
    bench.write_text((BENCH_DIR / "real-template.toml").read_text())
    cfg = load_bench(bench)
    body_to_tcp = Transform.from_pose6([0.01, -0.02, 0.08, 0.3, -0.2, 1.0])
    tracker_to_base = Transform.from_pose6([1.2, 0.4, 0.9, 0.5, 2.0, -0.4])
    ctrl = FakeURController()
    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=ctrl.receive_factory))
    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=ctrl.control_factory))

    class Camera:  # the tracker sees the body wherever the arm has put it
        def connect(self):
            pass

        def close(self):
            pass

        def read_window(self, body_id, n):
            assert body_id == cfg.tracker_body
            T = tracker_to_base.inverse() @ Transform.from_pose6(ctrl.pose) @ body_to_tcp
            return [RigidBodySample(float(k), None, k, body_id, T.t, T.quat_wxyz, True) for k in range(n)]

    monkeypatch.setattr("calib.bench.connect._real_tracker", lambda cfg: Camera())
    out = tmp_path / "lab-he.toml"
    r = invoke("register", "tracker-array", "--bench", bench, "--out", out, "--method", "hand-eye", "--samples", "10",
               "--poses", "8")
    assert r.exit_code == 0, r.output
    err = transform_error(load_bench(out).registration.tracker_to_array,
                          cfg.geometry.base_to_array @ tracker_to_base)
    assert err[0] < 1e-8 and err[1] < 1e-8, err
    assert ctrl.n_moveL == 8
    robot = types.SimpleNamespace(geometry=cfg.geometry, envelope=cfg.envelope, speed=0.1, accel=0.5)
    for call in ctrl.moveL_calls:  # every pose sent was inside the envelope
        check_move(robot, call["pose"], None, None)
    assert "has no registration record" in " ".join(r.output.split())  # the robot's was hand-entered


# ------------------------------------------------------------------ the records bench check reads


def test_bench_check_shows_each_registrations_age_and_residual_and_flags_stale_or_edited(benches):
    b1 = benches / "b1.toml"
    assert invoke("register", "robot-array", "--bench", benches / "sim-misregistered.toml", "--out", b1).exit_code == 0
    cfg = load_bench(b1)
    rows = {c.name.split()[1]: c for c in registration_checks(cfg)}
    assert rows["robot_array"].ok and "RMS" in rows["robot_array"].value and "min old" in rows["robot_array"].value
    assert rows["tracker_array"].ok and "no record" in rows["tracker_array"].value  # simulated: fine
    later = cfg.registrations["robot_array"].date + dt.timedelta(days=120)
    stale = {c.name.split()[1]: c for c in registration_checks(cfg, now=later)}["robot_array"]
    assert not stale.ok and "older than 90 days" in stale.detail
    # a hand edit after the registration is flagged
    text = b1.read_text()
    start = text.index("[robot]\narray_in_base = [") + len("[robot]\narray_in_base = [")
    edited = b1.with_name("edited.toml")
    edited.write_text(text[:start] + "-0.41" + text[text.index(",", start):])
    row = {c.name.split()[1]: c for c in registration_checks(load_bench(edited))}["robot_array"]
    assert not row.ok and "edited after this registration" in row.detail
    # on a real bench a registration without a record is a fault
    real = {c.name.split()[1]: c for c in registration_checks(load_bench(BENCH_DIR / "real-template.toml"))}
    assert not real["robot_array"].ok and "calib register robot-array" in real["robot_array"].detail


# ------------------------------------------------------------------ the whole loop (slow)


@pytest.mark.slow
def test_after_the_three_registrations_the_dipole_lm_error_is_the_error_free_benchs(benches, tmp_path):
    """sim-misregistered → robot-array → tracker-array → collect → diagnose → from-diagnosis →
    collect + localize gives the dipole-LM error of the bench without registration errors
    (sim.toml, also corrected from its own diagnosis: both then record the magnetic axis)."""
    plan = PROCEDURES_DIR / "plans" / "test-120.toml"

    def lm_error(bench, name):
        run = tmp_path / f"{name}.h5"
        assert invoke("collect", "--bench", bench, "--plan", plan, "--out", run).exit_code == 0
        js = tmp_path / f"{name}.json"
        r = invoke("localize", run, "--json", js)
        assert r.exit_code == 0, r.output
        return run, json.loads(js.read_text())["pos_err_mm"]["mean"]

    def corrected(bench, name):
        run, _ = lm_error(bench, name + "-raw")
        r = invoke("diagnose", run, "--out", tmp_path / f"diag-{name}")
        assert r.exit_code == 0, r.output
        out = tmp_path / f"{name}.toml"
        r = invoke("register", "from-diagnosis", tmp_path / f"diag-{name}" / "physics.json", "--bench", bench,
                   "--out", out)
        assert r.exit_code == 0, r.output
        return out

    b1, b2 = benches / "b1.toml", benches / "b2.toml"
    assert invoke("register", "robot-array", "--bench", benches / "sim-misregistered.toml", "--out", b1).exit_code == 0
    assert invoke("register", "tracker-array", "--bench", b1, "--out", b2).exit_code == 0
    _, bad = lm_error(benches / "sim-misregistered.toml", "bad")
    _, fixed = lm_error(corrected(b2, "fixed"), "fixed")
    _, clean = lm_error(corrected(benches / "sim.toml", "clean"), "clean")
    pl = make_plant(load_bench(MISREG))
    reg = load_bench(tmp_path / "fixed.toml").registration
    assert np.linalg.norm(reg.magnet_offset_body_m - pl.magnet_offset_body) < TOL_M
    assert axis_angle_between(reg.magnet_axis_body, pl.magnet_axis_body) < TOL_RAD
    assert bad > clean + 1.0  # the errors are there
    assert abs(fixed - clean) < 0.05 * clean, (bad, fixed, clean)
