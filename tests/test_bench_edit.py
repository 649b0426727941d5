"""Editing bench files (calib.config.edit): new values, the user's comments and layout kept,
``extends`` still naming the same parent, nothing published that does not load."""

import difflib
import os
import re
import shutil
import tomllib
from datetime import UTC, datetime

import numpy as np
import pytest

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.edit import BenchFileEdit, float_text, short_float
from calib.config.loader import ProcedureError, load_toml_extending
from calib.data.files import OutputError
from pirnet.pose import quat_to_matrix
from pirnet.rigid import Transform

BENCH_DIR = DEFAULT_BENCH.parent
SIM, TEMPLATE, INTERFERENCE = (BENCH_DIR / n for n in ("sim.toml", "real-template.toml", "sim-interference.toml"))


def copy(tmp_path, *files, folder="src"):
    d = tmp_path / folder
    d.mkdir(parents=True, exist_ok=True)
    for f in files:
        shutil.copy(f, d / f.name)
    return d


def changed_lines(old: str, new: str) -> tuple[list[str], list[str]]:
    """The lines a diff removes and adds."""
    gone, added = [], []
    for op, a0, a1, b0, b1 in difflib.SequenceMatcher(None, old.splitlines(True), new.splitlines(True),
                                                      autojunk=False).get_opcodes():
        if op != "equal":
            gone += old.splitlines(True)[a0:a1]
            added += new.splitlines(True)[b0:b1]
    return gone, added


def comments(text: str) -> list[str]:
    return [line[line.index("#"):] for line in text.splitlines() if "#" in line and '"#' not in line]


def stub_validate(path):
    """For the record-layout tests only (their records are not the bench's: no date): valid
    TOML, its extends resolved. test_a_record_loads_with_the_real_bench_loader uses load_bench."""
    return load_toml_extending(path)


# --------------------------------------------------------------------------------------
# numbers
# --------------------------------------------------------------------------------------


def test_floats_are_short_and_read_back_exactly():
    rng = np.random.default_rng(15)
    for x in np.concatenate([rng.normal(size=200) * 10.0 ** rng.integers(-12, 4, 200), [0.1 + 0.2, 1 / 3]]):
        text = float_text(x)
        assert tomllib.loads(f"v = {text}")["v"] == short_float(x)  # exactly what is written
        # half a unit of the 10th significant digit: under 0.05 nm on a coordinate below 1 m
        assert abs(short_float(x) - x) <= 5e-10 * 10.0 ** np.floor(np.log10(abs(x))) * (1 + 1e-15)
        assert len(text) <= 17
    assert float_text(0.1 + 0.2) == "0.3" and float_text(1.5e-05) == "1.5e-5" and float_text(2.0) == "2.0"
    assert float_text(1 / 3) == "0.3333333333"


# --------------------------------------------------------------------------------------
# set: the file's own keys, comments and layout kept
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("src", [SIM, TEMPLATE])
def test_set_changes_only_the_lines_of_the_keys_set(tmp_path, src):
    d = copy(tmp_path, src)
    old = (d / src.name).read_text()
    pose = [-0.4012345678901, 0.0021, 0.05 + 1 / 3 * 1e-3, 0.001, -0.002, 0.0105]
    q = np.array([0.7, 0.1, -0.1, 0.7])
    q /= np.linalg.norm(q)
    e = BenchFileEdit(d / src.name)
    e.set("robot", "array_in_base", pose)
    e.set("tracker.tracker_to_array", "translation_m", np.array([0.21, -0.1, -0.8]))  # numpy is fine
    e.set("tracker.tracker_to_array", "quat_wxyz", q)
    e.set("tracker.body_to_magnet", "offset_m", [1.2e-3, -4e-4, 0.0])
    out = e.write(tmp_path / "src" / "new.toml")  # the real load_bench validates it
    new = out.read_text()

    gone, added = changed_lines(old, new)
    keys = ["array_in_base", "translation_m", "quat_wxyz", "offset_m"]
    assert [line.split(" = ")[0] for line in gone] == keys
    assert [line.split(" = ")[0] for line in added] == keys
    assert comments(new) == comments(old)  # every comment, the changed lines' trailing ones too
    assert new.count("\n") == old.count("\n")
    assert (d / src.name).read_text() == old  # the source is left alone
    # the first line's trailing comment stays where it was, after the new value
    aib_old = next(line for line in old.splitlines() if line.startswith("array_in_base"))
    aib_new = next(line for line in new.splitlines() if line.startswith("array_in_base"))
    assert ("#" in aib_old) == ("#" in aib_new)
    if "#" in aib_old:
        assert aib_new.endswith(aib_old[aib_old.index("#"):])

    bench = load_bench(out)
    expected = Transform.from_pose6([short_float(x) for x in pose]).inverse()
    np.testing.assert_allclose(bench.geometry.base_to_array.matrix, expected.matrix, atol=1e-12)
    np.testing.assert_allclose(bench.registration.tracker_to_array.R, quat_to_matrix(q), atol=1e-9)
    np.testing.assert_allclose(bench.registration.tracker_to_array.t, [0.21, -0.1, -0.8], atol=0)
    np.testing.assert_allclose(bench.registration.magnet_offset_body_m, [1.2e-3, -4e-4, 0.0], atol=0)
    assert tomllib.loads(new)["robot"]["array_in_base"] == [short_float(x) for x in pose]


def test_an_unchanged_value_keeps_its_text(tmp_path):
    d = copy(tmp_path, SIM)
    e = BenchFileEdit(d / "sim.toml")
    e.set("tracker.tracker_to_array", "translation_m", [0.2, -0.1, -0.8])  # the file says [0.20, -0.10, -0.80]
    e.set("array", "rate_hz", 100.0)  # the file says 100
    assert e.text() == SIM.read_text() and e.changed == []
    e.set("array", "rate_hz", 200.0)
    assert e.changed == ["array.rate_hz"]
    assert changed_lines(SIM.read_text(), e.text())[1] == ["rate_hz = 200.0\n"]


def test_a_matrix_is_one_row_per_line(tmp_path):
    d = copy(tmp_path, SIM)
    T = load_bench(d / "sim.toml").geometry.base_to_array.inverse()  # array_in_base
    e = BenchFileEdit(d / "sim.toml")
    e.set("robot", "array_in_base", T.matrix)
    out = e.write(d / "matrix.toml")
    text = out.read_text()
    start = text.index("array_in_base = [\n")
    rows = text[start:].splitlines()[1:5]
    assert all(re.fullmatch(r" {4}\[[-0-9.e, ]+\],", r) for r in rows), rows
    assert text[start:].splitlines()[5].startswith("]")
    np.testing.assert_allclose(load_bench(out).geometry.base_to_array.inverse().matrix, T.matrix, atol=1e-10)


# --------------------------------------------------------------------------------------
# keys only in the parent, new tables, extends
# --------------------------------------------------------------------------------------


def test_a_key_only_in_the_parent_is_added_to_the_files_own_table(tmp_path):
    d = copy(tmp_path, SIM, INTERFERENCE)
    child = d / INTERFERENCE.name
    old = child.read_text()
    e = BenchFileEdit(child)
    assert e.has("robot", "array_in_base") and e.has("tracker.body_to_magnet", "axis")  # from sim.toml
    assert not e.has("robot", "base_to_array") and not e.has("nope", "x")
    e.set("robot", "array_in_base", [-0.41, 0.0, 0.05, 0.0, 0.0, 0.01])
    e.set("tracker.body_to_magnet", "offset_m", [0.0, 5e-4, 0.0])
    e.set("sim", "seed", 7)  # the file has [sim.effects] but no [sim]
    out = e.write(d / "edited.toml")
    new = out.read_text()

    gone, added = changed_lines(old, new)
    assert gone == []  # the file's text is kept; lines are only added
    assert len(added) == 9
    assert "\n\n[sim]\nseed = 7\n\n[sim.effects]\n" in new  # a header TOML accepts before its sub-tables
    assert new.endswith("\n\n[robot]\narray_in_base = [-0.41, 0.0, 0.05, 0.0, 0.0, 0.01]\n"
                        "\n[tracker.body_to_magnet]\noffset_m = [0.0, 0.0005, 0.0]\n")
    assert new.count("[robot]") == 1 and new.count("[tracker.body_to_magnet]") == 1
    assert "[tracker]" not in new and new.count("[sim]") == 1
    own = tomllib.loads(new)
    assert own["robot"] == {"array_in_base": [-0.41, 0.0, 0.05, 0.0, 0.0, 0.01]}  # only the key set
    assert own["tracker"] == {"body_to_magnet": {"offset_m": [0.0, 5e-4, 0.0]}}
    merged = load_toml_extending(out).data
    parent = load_toml_extending(SIM).data
    assert merged["robot"]["park_pose_m"] == parent["robot"]["park_pose_m"]  # the rest still from sim.toml
    assert merged["tracker"]["body_to_magnet"]["axis"] == parent["tracker"]["body_to_magnet"]["axis"]
    assert merged == e.effective()
    bench, before = load_bench(out), load_bench(child)
    assert bench.sim.seed == 7
    np.testing.assert_allclose(bench.registration.magnet_offset_body_m, [0.0, 5e-4, 0.0])
    np.testing.assert_allclose(bench.geometry.array_to_base.t, [-0.41, 0.0, 0.05], atol=1e-15)
    assert not np.allclose(before.geometry.array_to_base.t, [-0.41, 0.0, 0.05])


def test_a_missing_sub_table_is_made_after_its_parent_table(tmp_path):
    d = copy(tmp_path, SIM)
    lab = d / "lab.toml"
    lab.write_text('extends = "sim.toml"   # the default bench\n\n[bench]\nname = "lab"\n\n'
                   '[tracker]\nrate_hz = 200            # our tracker\n\n'
                   '[collect]\nmax_retakes = 5\n')
    e = BenchFileEdit(lab)
    e.set("tracker.tracker_to_array", "translation_m", [0.1, 0.2, -0.7])
    e.set("tracker.tracker_to_array", "quat_wxyz", [1.0, 0.0, 0.0, 0.0])
    out = e.write(d / "lab2.toml")
    new = out.read_text()
    assert new == ('extends = "sim.toml"   # the default bench\n\n[bench]\nname = "lab"\n\n'
                   '[tracker]\nrate_hz = 200            # our tracker\n\n'
                   '[tracker.tracker_to_array]\ntranslation_m = [0.1, 0.2, -0.7]\n'
                   'quat_wxyz = [1.0, 0.0, 0.0, 0.0]\n\n'
                   '[collect]\nmax_retakes = 5\n')
    bench = load_bench(out)
    assert bench.tracker_rate_hz == 200 and bench.collect.max_retakes == 5
    np.testing.assert_allclose(bench.registration.tracker_to_array.t, [0.1, 0.2, -0.7])
    np.testing.assert_allclose(bench.registration.tracker_to_array.R, np.eye(3))


def test_extends_is_rewritten_for_another_folder(tmp_path):
    d = copy(tmp_path, SIM, INTERFERENCE)
    e = BenchFileEdit(d / INTERFERENCE.name)
    e.set("tracker", "lag_s", 0.004)
    far = tmp_path / "elsewhere" / "deeper"
    far.mkdir(parents=True)
    out = e.write(far / "bench.toml")
    text = out.read_text()
    assert tomllib.loads(text)["extends"] == "../../src/sim.toml"
    assert 'extends = "../../src/sim.toml"\n' in text
    gone, added = changed_lines(INTERFERENCE.read_text(), text)
    assert gone == ['extends = "sim.toml"\n']
    assert added == ['extends = "../../src/sim.toml"\n', "\n", "[tracker]\n", "lag_s = 0.004\n"]
    assert load_toml_extending(out).data == e.effective()  # the same parent, the same values
    assert load_bench(out).tracker_lag_s == 0.004
    # beside the source, extends is left as it is
    assert 'extends = "sim.toml"\n' in e.write(d / "beside.toml").read_text()
    # a file without extends is written as it is, wherever it goes
    plain = BenchFileEdit(d / "sim.toml")
    assert plain.text(far / "x.toml") == SIM.read_text()


# --------------------------------------------------------------------------------------
# validation and publication
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("table,key,value", [
    ("robot", "array_in_base", [0.1, 0.2, 0.3, 0.0, 0.0]),
    ("tracker.tracker_to_array", "quat_wxyz", [1.0, 1.0, 0.0, 0.0]),
    ("tracker.body_to_magnet", "axis", "up"),
])
def test_a_value_the_bench_refuses_is_not_written(tmp_path, table, key, value):
    d = copy(tmp_path, SIM)
    before = sorted(os.listdir(d))
    e = BenchFileEdit(d / "sim.toml")
    e.set(table, key, value)
    with pytest.raises(ProcedureError, match=re.escape(f"{table}.{key}")) as err:
        e.write(d / "bad.toml")
    assert str(d / "bad.toml") in str(err.value) and ".tmp" not in str(err.value)
    assert "\n" not in str(err.value)
    assert sorted(os.listdir(d)) == before  # no file, no temporary left behind
    with pytest.raises(ProcedureError, match=re.escape(f"{table}.{key}")):
        e.write_in_place()
    assert sorted(os.listdir(d)) == before and (d / "sim.toml").read_bytes() == SIM.read_bytes()


def test_non_finite_values_are_refused_naming_the_key(tmp_path):
    e = BenchFileEdit(copy(tmp_path, SIM) / "sim.toml")
    with pytest.raises(ProcedureError, match=r"robot\.array_in_base\[2\]: not a finite number"):
        e.set("robot", "array_in_base", [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    assert e.text() == SIM.read_text()


def test_write_refuses_to_overwrite_and_never_writes_over_the_source(tmp_path):
    d = copy(tmp_path, SIM)
    e = BenchFileEdit(d / "sim.toml")
    e.set("array", "rate_hz", 50.0)
    (d / "taken.toml").write_text("# someone else's\n")
    with pytest.raises(OutputError, match="exists"):
        e.write(d / "taken.toml")
    assert (d / "taken.toml").read_text() == "# someone else's\n"
    with pytest.raises(OutputError, match="does not exist"):
        e.write(tmp_path / "missing" / "x.toml")
    with pytest.raises(OutputError, match="being edited"):
        e.write(d / "sim.toml", overwrite=True)
    with pytest.raises(OutputError, match="being edited"):
        e.write(d / ".." / "src" / "sim.toml", overwrite=True)
    assert (d / "sim.toml").read_bytes() == SIM.read_bytes()
    e.write(d / "taken.toml", overwrite=True)
    assert load_bench(d / "taken.toml").rate_hz == 50.0


def test_in_place_keeps_a_backup_each_time(tmp_path):
    d = copy(tmp_path, SIM)
    path = d / "sim.toml"
    e = BenchFileEdit(path)
    e.set("array", "rate_hz", 50.0)
    b1 = e.write_in_place()
    assert b1.parent == d and re.fullmatch(r"sim\.toml\.bak-\d{8}T\d{6}Z", b1.name), b1.name
    stamp = datetime.strptime(b1.name[-16:], "%Y%m%dT%H%M%SZ").replace(tzinfo=UTC)
    assert abs((datetime.now(UTC) - stamp).total_seconds()) < 60
    assert b1.read_bytes() == SIM.read_bytes()
    assert load_bench(path).rate_hz == 50.0
    e.set("array", "rate_hz", 60.0)  # the same editor again: the file it wrote is its new original
    b2 = e.write_in_place()
    assert b2 != b1 and b1.exists() and load_bench(b2).rate_hz == 50.0 and load_bench(path).rate_hz == 60.0
    # a fixed suffix twice: the second backup does not replace the first
    for rate in (70.0, 80.0):
        f = BenchFileEdit(path)
        f.set("array", "rate_hz", rate)
        f.write_in_place(backup_suffix=".bak-test")
    assert load_bench(d / "sim.toml.bak-test").rate_hz == 60.0
    assert load_bench(d / "sim.toml.bak-test-1").rate_hz == 70.0
    assert load_bench(path).rate_hz == 80.0
    assert sorted(p.name for p in d.iterdir() if not p.name.startswith("sim.toml.bak-2")) == [
        "sim.toml", "sim.toml.bak-test", "sim.toml.bak-test-1"]


def test_in_place_refuses_a_file_changed_since_it_was_read(tmp_path):
    d = copy(tmp_path, SIM)
    path = d / "sim.toml"
    e = BenchFileEdit(path)
    e.set("array", "rate_hz", 50.0)
    path.write_text(SIM.read_text().replace("rate_hz = 100", "rate_hz = 120"))
    with pytest.raises(ProcedureError, match="changed since it was read; run again"):
        e.write_in_place()
    assert sorted(os.listdir(d)) == ["sim.toml"]  # no backup, no temporary
    assert load_bench(path).rate_hz == 120.0


def test_a_file_tomlkit_cannot_parse_is_named_with_its_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[bench]\nname = "x"\nkind = = "sim"\n')
    with pytest.raises(ProcedureError, match=r"bad\.toml: line 3: not valid TOML"):
        BenchFileEdit(bad)
    with pytest.raises(ProcedureError, match="no such file"):
        BenchFileEdit(tmp_path / "none.toml")


# --------------------------------------------------------------------------------------
# [registrations.<name>] records
# --------------------------------------------------------------------------------------


def test_a_record_is_a_table_with_a_comment_and_a_toml_datetime(tmp_path):
    d = copy(tmp_path, SIM)
    when = datetime(2026, 5, 1, 12, 30, 5, tzinfo=UTC)
    e = BenchFileEdit(d / "sim.toml")
    e.set("robot", "array_in_base", [-0.4, 0.001, 0.05, 0.0, 0.0, 0.002])
    e.set_record("robot_array", {
        "date": when, "rms_m": 1.2e-5, "worst": "F3",
        "points_base_m": [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.95]],
        "fit": {"worst_m": 2.5e-5, "n_points": 3},
    })
    out = e.write(d / "reg.toml", validate=stub_validate)
    text = out.read_text()
    gone, added = changed_lines(SIM.read_text(), text)
    assert [line.split(" = ")[0] for line in gone] == ["array_in_base"]
    last = "sigma_T = 2.5e-7                # per axis and reading\n"  # sim.toml's last line
    tail = text[text.index(last) + len(last):]
    assert tail.startswith("\n# written by calib register")
    assert "\n[registrations.robot_array]\ndate = 2026-05-01T12:30:05Z\n" in tail
    assert "points_base_m = [\n    [0.1, 0.2, 0.3],\n    [0.4, 0.5, 0.6],\n    [0.7, 0.8, 0.95],\n]\n" in tail
    assert "\n[registrations.robot_array.fit]\n" in tail and "[registrations]" not in tail
    rec = tomllib.loads(text)["registrations"]["robot_array"]
    assert rec["date"] == when and rec["date"].tzinfo is not None and isinstance(rec["date"], datetime)
    assert rec["points_base_m"][2] == [0.7, 0.8, 0.95] and rec["fit"] == {"worst_m": 2.5e-5, "n_points": 3}
    assert tomllib.loads(text)["robot"]["array_in_base"][5] == 0.002


def test_a_record_is_replaced_where_it_is(tmp_path):
    d = copy(tmp_path, SIM)
    e = BenchFileEdit(d / "sim.toml")
    e.set_record("robot_array", {"rms_m": 1e-5, "fit": {"n_points": 4}})
    e.set_record("tracker_array", {"rms_m": 3e-5})
    first = e.write(d / "one.toml", validate=stub_validate)
    f = BenchFileEdit(first)
    f.set_record("robot_array", {"rms_m": 2e-5, "fit": {"n_points": 5}})
    second = f.write(d / "two.toml", validate=stub_validate).read_text()
    assert second.count("# written by calib register") == 2  # one above each record, none added
    gone, added = changed_lines(first.read_text(), second)
    assert gone == ["rms_m = 1e-5\n", "n_points = 4\n"] and added == ["rms_m = 2e-5\n", "n_points = 5\n"]
    regs = tomllib.loads(second)["registrations"]
    assert list(regs) == ["robot_array", "tracker_array"] and regs["tracker_array"] == {"rms_m": 3e-5}


def test_a_parent_record_with_keys_the_new_one_lacks_is_refused(tmp_path):
    d = copy(tmp_path, SIM)
    e = BenchFileEdit(d / "sim.toml")
    e.set_record("robot_array", {"rms_m": 1e-5, "points_base_m": [[0.0, 0.0, 0.0]]})
    e.write(d / "base.toml", validate=stub_validate)
    (d / "child.toml").write_text('extends = "base.toml"\n')
    c = BenchFileEdit(d / "child.toml")
    with pytest.raises(ProcedureError, match=r"registrations\.robot_array\.points_base_m: set in the parent"):
        c.set_record("robot_array", {"rms_m": 2e-5})
    c.set_record("robot_array", {"rms_m": 2e-5, "points_base_m": [[1.0, 0.0, 0.0]]})
    assert c.effective()["registrations"]["robot_array"] == {"rms_m": 2e-5, "points_base_m": [[1.0, 0.0, 0.0]]}


def test_a_record_loads_with_the_real_bench_loader(tmp_path):
    d = copy(tmp_path, SIM)
    when = datetime(2026, 5, 1, 12, 30, 5, tzinfo=UTC)
    e = BenchFileEdit(d / "sim.toml")
    e.set_record("robot_array", {"date": when, "method": "fiducials", "rms_m": 4e-5, "worst_m": 7e-5,
                                 "worst_point": "F2", "n_points": 4})
    rec = load_bench(e.write(d / "ok.toml")).registrations["robot_array"]
    assert (rec.date, rec.rms_m, rec.worst_point, rec.n_points) == (when, 4e-5, "F2", 4)
    e.set_record("robot_array", {"date": when, "rms_m": -1.0})  # the loader refuses a negative residual
    with pytest.raises(ProcedureError, match=r"registrations\.robot_array\.rms_m"):
        e.write(d / "bad.toml")
    assert not (d / "bad.toml").exists()
