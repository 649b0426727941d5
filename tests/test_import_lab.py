"""`calib import` of another lab's recording as the lab keeps it: MATLAB tables and timetables
(v7 and v7.3, through mat-io), backgrounds without time (a per-sensor table, a 3 × N or N × 3
matrix), sensors re-surveyed in every frame (reduced by a declared rule, their scatter kept in
the file and printed by `calib validate`), sensors labelled as the lab numbers or names them.
Every case runs the command line; every refusal is one line naming the file and the key.
"""

from __future__ import annotations

import html
import json
import math
import warnings
from decimal import Decimal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tomlkit
from typer.testing import CliRunner

from calib.cli import app
from calib.config.loader import PROCEDURES_DIR
from calib.data.dataset import read_dataset
from pirnet import pose as P
from pirnet.dipole import dipole_field
from pirnet.geometry import MU0, SensorArray
from pirnet.rigid import Transform

with warnings.catch_warnings():  # mat-io sets a pandas option at import that pandas 3 deprecates
    warnings.simplefilter("ignore")
    import matio
from matio.utils.converters.mattables import table_to_mat, timetable_to_mat
from matio.utils.matclass import MatlabOpaque

MAPPING = PROCEDURES_DIR / "import" / "patch16-mat-table.toml"
C, N = 63, 16
TO_TRACKER = Transform(P.rotvec_to_matrix(np.array([0.3, -0.9, 0.5])), [0.21, -0.05, 1.1])
MOMENT = 1.30 * math.pi / 4 * 0.006 ** 2 * 0.003 / MU0  # N42 Ø6 × 3 mm, as the mapping says


# ----------------------------------------------------------------------------- helpers


def matlab_table(cols: dict, times_s=None) -> MatlabOpaque:
    """A MATLAB table (a timetable with row times ``times_s``, a duration named Time) as MATLAB
    stores it, for mat-io to save: a 2-D value stays one variable of several columns (MATLAB's
    T.pos of R × 3), text becomes a string variable, a Categorical a categorical one."""
    flat = {k: (np.zeros(len(v)) if np.ndim(v) == 2 else v) for k, v in cols.items()}
    if times_s is None:
        props = table_to_mat(pd.DataFrame(flat))
        data, cls = props["data"], "table"
    else:
        index = pd.Index(pd.to_timedelta(np.round(np.asarray(times_s) * 1e3), unit="ms").as_unit("ms"),
                         name="Time")
        props = timetable_to_mat(pd.DataFrame(flat, index=index))
        data, cls = props["any"][0, 0]["data"], "timetable"
    for i, v in enumerate(cols.values()):
        if np.ndim(v) == 2:
            data[0, i] = np.asarray(v, dtype=np.float64)
    return MatlabOpaque(properties=props, classname=cls)


def save_mat(path: Path, variables: dict, version: str, **kw) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        matio.save_to_mat(path, variables, version=version, **kw)
    return path


def exact(x, exp10: int) -> np.ndarray:
    """What an exact unit conversion gives: the decimal point of each value's repr moved."""
    return np.vectorize(lambda v: float(Decimal(repr(float(v))).scaleb(exp10)))(np.asarray(x, dtype=np.float64))


def calib(*argv) -> tuple[int, list[str]]:
    r = CliRunner().invoke(app, [str(a) for a in argv])
    return r.exit_code, [ln for ln in r.output.splitlines() if ln.strip()]


def refused(*argv) -> str:
    """The one line a refused `calib ...` prints (exit 2, nothing written)."""
    code, lines = calib(*argv)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def mapping(tmp_path: Path, edit=None, base: Path = MAPPING, name: str = "m.toml") -> Path:
    doc = tomlkit.parse(base.read_text())
    if edit:
        edit(doc)
    out = tmp_path / name
    out.write_text(tomlkit.dumps(doc))
    return out


class Patch:
    """A 16-sensor patch run as the lab records it: 63 configurations of one reading, the
    tracker's frame, mm, mT, quaternion xyzw, every sensor re-surveyed in every frame
    (scatter 0.03 mm per axis), sensors numbered 1..16, the background a 3 × 16 matrix."""

    def __init__(self, seed: int = 16) -> None:
        rng = np.random.default_rng(seed)
        self.array = SensorArray.grid(4, 4, pitch_m=0.018)
        u = rng.normal(size=(C, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        self.pose = np.concatenate([np.c_[rng.uniform(-0.03, 0.03, (C, 2)), rng.uniform(0.04, 0.08, C)], u], 1)
        B = dipole_field(self.pose, self.array.positions, MOMENT)  # (C, 16, 3) T
        order = np.concatenate([rng.permutation(N) for _ in range(C)])  # rows of a frame in any order
        self.cfg, self.sensor = np.repeat(np.arange(C), N), order
        self.B_mT = np.round(B[self.cfg, self.sensor] * 1e3, 9)
        q = P.matrix_to_quat(TO_TRACKER.R @ P.quat_to_matrix(P.axis_to_quat(u)))[:, [1, 2, 3, 0]]
        self.pos_mm = np.round(TO_TRACKER.apply(self.pose[:, :3]) * 1e3, 6)[self.cfg]
        self.q = q[self.cfg]
        self.surveyed_mm = TO_TRACKER.apply(self.array.positions) * 1e3
        self.spos_mm = np.round(self.surveyed_mm[self.sensor] + rng.normal(0, 0.03, (C * N, 3)), 4)
        self.t_s = (np.arange(C) * 0.25 + 2.0)[self.cfg]
        self.bg_mT = np.round(rng.normal(0, 0.05, (3, N)), 6)  # a row per axis

    def columns(self, **more) -> dict:
        return dict({"cfg": self.cfg.astype(np.float64), "sensor": self.sensor + 1.0,
                     "bx": self.B_mT[:, 0], "by": self.B_mT[:, 1], "bz": self.B_mT[:, 2],
                     "pos": self.pos_mm, "q": self.q, "spos": self.spos_mm,
                     "t": pd.to_timedelta(np.round(self.t_s * 1e3), unit="ms").as_unit("ms")}, **more)

    def save(self, path: Path, version: str = "v7", **variables) -> Path:
        return save_mat(path, dict({"T": matlab_table(self.columns()), "bg": self.bg_mT}, **variables),
                        version)

    def survey_scatter(self) -> tuple[np.ndarray, np.ndarray]:
        """Each sensor's mean survey (m) and RMS 3-D distance of its surveys from it (m)."""
        p = exact(self.spos_mm, -3)
        mean = np.stack([p[self.sensor == n].mean(axis=0) for n in range(N)])
        rms = np.array([np.sqrt(np.mean(np.sum((p[self.sensor == n] - mean[n]) ** 2, axis=1)))
                        for n in range(N)])
        return mean, rms


# ----------------------------------------------------------------------------- MATLAB tables


@pytest.mark.parametrize("version", ["v7", "v7.3"])
def test_a_patch_recorded_in_a_matlab_table_imports_and_validates(tmp_path, version):
    """procedures/import/patch16-mat-table.toml on a MATLAB table (v7, v7.3): matrix variables
    give pos(:,1).., a duration gives seconds, the 3 × 16 background one capture at t = 0, the
    63 surveys per sensor their mean and scatter; `calib validate` prints the same scatter."""
    lab = Patch()
    table = lab.save(tmp_path / "data1.mat", version)
    code, lines = calib("import", table, "--mapping", MAPPING, "--out", tmp_path / "data1.h5")
    assert code == 0, lines
    assert lines[0].endswith(f"63 configurations × 1 readings × 16 sensors, background 1 × 1 (from "
                             f"1008 rows, 63 frames of {table})")
    b = read_dataset(tmp_path / "data1.h5")
    want = np.empty((C, N, 3))
    want[lab.cfg, lab.sensor] = exact(lab.B_mT, -3)  # rows placed by the sensor column
    assert b.B[:, 0].tolist() == want.tolist()
    assert b.t[:, 0].tolist() == (np.arange(C) * 0.25 + 2.0).tolist()
    assert b.background_B.shape == (1, 1, N, 3) and b.background_t.tolist() == [[0.0]]
    assert b.background_B[0, 0].tolist() == exact(lab.bg_mT.T, -3).tolist()
    assert any("bg, 3 × 16, one reading per sensor and no time: one capture of one reading at t = 0"
               in ln for ln in lines)
    np.testing.assert_allclose(b.array.positions, lab.array.positions, atol=2e-5)  # mean of 63
    np.testing.assert_allclose(b.pose[:, :3], lab.pose[:, :3], atol=3e-5)
    np.testing.assert_allclose(b.pose[:, 3:], lab.pose[:, 3:], atol=2e-4)  # the built frame: 0.01°
    assert b.array.labels == tuple(str(i) for i in range(1, 17)) and b.array.grid_shape == (4, 4)
    _, rms = lab.survey_scatter()
    np.testing.assert_allclose(b.survey_rms_m, rms, rtol=1e-12)  # frame-invariant
    assert b.survey_count.tolist() == [63] * N and b.survey_count.dtype == np.int64
    worst = int(np.argmax(rms))
    line = (f"sensor survey: 63 surveys per sensor, scatter RMS {np.sqrt(np.mean(rms ** 2)) * 1e3:.3f} mm "
            f"(max {rms[worst] * 1e3:.3f} mm, sensor {worst + 1})")
    assert line in lines and 0.045 < np.sqrt(np.mean(rms ** 2)) * 1e3 < 0.06  # 0.03 mm × √3
    code, shown = calib("validate", tmp_path / "data1.h5")
    assert code == 0 and shown[0].startswith("✓ ") and shown[-1] == line


def test_a_file_with_one_table_needs_no_table_variable_and_says_which_it_read(tmp_path):
    """... and a datetime variable is seconds since 1970 (here counted from the first)."""
    lab = Patch()
    when = pd.Timestamp("2024-05-01 10:00:00") + pd.to_timedelta(np.round(lab.t_s * 1e3), unit="ms")
    table = save_mat(tmp_path / "data1.mat", {"T": matlab_table(lab.columns(t=when)), "bg": lab.bg_mT}, "v7")
    m = mapping(tmp_path, lambda d: (d["table"].remove("variable"),
                                     d["readings"].__setitem__("time_origin", "first")))
    code, lines = calib("import", table, "--mapping", m, "--out", tmp_path / "o.h5")
    assert code == 0, lines
    assert f"note: read the MATLAB table 'T', the only one in {table} (table.variable)" in lines
    assert read_dataset(tmp_path / "o.h5").t[:, 0].tolist() == (np.arange(C) * 0.25).tolist()


def test_matlab_strings_outside_a_table_are_text_columns(tmp_path):
    """A file of plain variables and a MATLAB string array (read through mat-io, as any file
    holding objects): the variables are the columns, the strings text."""
    lab = Patch()
    names = [f"{r}{c}" for r in "ABCD" for c in range(1, 5)]
    cols = lab.columns(sensor=np.array(np.array(names)[lab.sensor], dtype=np.dtypes.StringDType()),
                       t=lab.t_s)
    table = save_mat(tmp_path / "vars.mat", dict(cols, bg=lab.bg_mT), "v7")

    def edit(d):
        d["table"].remove("variable")
        d["sensors"].remove("index_base")
        d["sensors"]["names"] = names
    code, lines = calib("import", table, "--mapping", mapping(tmp_path, edit), "--out", tmp_path / "o.h5")
    assert code == 0, lines
    b = read_dataset(tmp_path / "o.h5")
    first = np.flatnonzero(lab.cfg == 0)
    assert b.array.labels == tuple(names) and b.survey_count.tolist() == [63] * N
    assert b.B[0, 0, lab.sensor[first]].tolist() == exact(lab.B_mT[first], -3).tolist()


def test_a_timetable_its_row_times_text_sensor_names_and_a_survey_table_of_its_own(tmp_path):
    """v7.3: the readings in a timetable (its row times, named Time, are the time column),
    the sensors named in a string variable (sensors.names maps the rows), the configuration a
    categorical, the survey a second table in the same file (sensors.survey.variable)."""
    lab = Patch(3)
    names = [f"{r}{c}" for r in "ABCD" for c in range(1, 5)]
    cols = lab.columns(sensor=np.array(names)[lab.sensor].tolist(),
                       cfg=pd.Categorical([f"pose{c:02d}" for c in lab.cfg]))
    del cols["t"], cols["spos"]
    rng = np.random.default_rng(4)
    who = np.tile(np.arange(N), 5)
    survey_mm = np.round(lab.surveyed_mm[who] + rng.normal(0, 0.03, (who.size, 3)), 4)
    table = save_mat(tmp_path / "run.mat", {"TT": matlab_table(cols, times_s=lab.t_s), "bg": lab.bg_mT,
                                            "S": matlab_table({"id": np.array(names)[who].tolist(),
                                                               "xyz": survey_mm})}, "v7.3")

    def edit(d):
        d["table"]["variable"] = "TT"
        d["sensors"].remove("index_base")
        d["sensors"]["names"] = names
        d["sensors"]["survey"] = {"variable": "S", "index": "id",
                                  "position": ["xyz(:,1)", "xyz(:,2)", "xyz(:,3)"]}
        d["readings"]["time"] = "Time"
    code, lines = calib("import", table, "--mapping", mapping(tmp_path, edit), "--out", tmp_path / "o.h5")
    assert code == 0, lines
    b = read_dataset(tmp_path / "o.h5")
    assert b.t[:, 0].tolist() == (np.arange(C) * 0.25 + 2.0).tolist()  # row times, exactly
    assert b.array.labels == tuple(names) and b.survey_count.tolist() == [5] * N
    first = np.flatnonzero(lab.cfg == 0)
    assert b.B[0, 0, lab.sensor[first]].tolist() == exact(lab.B_mT[first], -3).tolist()  # placed by name
    np.testing.assert_allclose(b.array.positions, lab.array.positions, atol=5e-5)
    assert any(ln.startswith("sensor survey: 5 surveys per sensor") and ln.endswith(
        f"sensor {names[int(np.argmax(b.survey_rms_m))]})") for ln in lines)


@pytest.mark.parametrize("regular", ["SampleRate", "TimeStep"])
def test_a_regular_timetable_gives_its_row_times_and_matrix_variables_a_wide_pattern(tmp_path, regular):
    """A timetable made with timetable(..., 'SampleRate', 4, 'StartTime', seconds(1.5)) (or
    'TimeStep', seconds(0.25)): MATLAB stores the start and the rate or step, not the times; a
    variable per sensor of 3 columns, B1 .. B16, is read by the pattern "B{i}(:,{axis})"."""
    lab = Patch()
    frames = np.stack([lab.B_mT[lab.cfg == c][np.argsort(lab.sensor[lab.cfg == c])] for c in range(C)])
    cols = {f"B{n + 1}": frames[:, n] for n in range(N)}
    cols.update(pos=lab.pos_mm[::N], q=lab.q[::N])
    tt = matlab_table(cols, times_s=np.zeros(C))
    rt = np.empty((1, 1), dtype=[(k, object) for k in ("origin", "specifiedAsRate", "stepSize", "sampleRate")])
    rt[0, 0]["origin"] = np.array([[1500]], dtype="timedelta64[ms]")
    rt[0, 0]["specifiedAsRate"] = np.array([[regular == "SampleRate"]])
    rt[0, 0]["stepSize"] = np.array([[250]], dtype="timedelta64[ms]")
    rt[0, 0]["sampleRate"] = np.array([[4.0]])
    tt.properties["any"][0, 0]["rowTimes"] = rt
    table = save_mat(tmp_path / "wide.mat", {"TT": tt}, "v7.3")

    def edit(d):
        d["table"] = {"layout": "wide"}
        d["field"] = {"pattern": "B{i}(:,{axis})", "axes": ["1", "2", "3"], "unit": "mT"}
        d["sensors"] = {"count": 16, "index_base": 1, "unit": "mm", "grid_shape": [4, 4], "pitch": 18.0}
        d["configs"] = {"by": "frame"}
        d["readings"]["time"] = "Time"
        d.remove("frame")
        d.remove("background")
    code, lines = calib("import", table, "--mapping", mapping(tmp_path, edit), "--out", tmp_path / "o.h5")
    assert code == 0, lines
    b = read_dataset(tmp_path / "o.h5")
    assert b.t[:, 0].tolist() == (1.5 + np.arange(C) * 0.25).tolist()
    assert b.B[:, 0].tolist() == exact(frames, -3).tolist()
    assert "note: read the MATLAB timetable 'TT', the only one in " + str(table) + " (table.variable)" in lines


def test_matlab_table_refusals_name_the_file_and_the_key(tmp_path):
    lab = Patch()
    two = lab.save(tmp_path / "two.mat", S=matlab_table({"id": np.arange(3.0)}))
    m = mapping(tmp_path, lambda d: d["table"].remove("variable"))
    line = refused("import", two, "--mapping", m, "--out", tmp_path / "o.h5")
    assert line == (f"error: {m}: table.variable: missing: {two} holds 2 MATLAB tables ('T', 'S'); "
                    "name the one to read")
    one = lab.save(tmp_path / "one.mat")
    m = mapping(tmp_path, lambda d: d["table"].__setitem__("variable", "T1"))
    assert refused("import", one, "--mapping", m, "--out", tmp_path / "o.h5") == (
        f"error: {m}: table.variable: no variable 'T1' in {one} (close matches: 'T')")
    m = mapping(tmp_path, lambda d: d["table"].__setitem__("variable", "bg"))
    assert refused("import", one, "--mapping", m, "--out", tmp_path / "o.h5") == (
        f"error: {m}: table.variable: 'bg' in {one} is a MATLAB double, not a table")
    m = mapping(tmp_path, lambda d: d["pose"].__setitem__("position", ["pos_1", "pos_2", "pos_3"]))
    assert refused("import", one, "--mapping", m, "--out", tmp_path / "o.h5").startswith(
        f"error: {m}: pose.position: no column 'pos_1' in {one} (close matches: 'pos(:,1)'")
    cell = np.empty((C * N, 1), dtype=object)
    cell[:, 0] = [np.array([[1.0, 2.0]])] * (C * N)
    props = matlab_table(lab.columns())
    props.properties["data"][0, list(lab.columns()).index("t")] = cell
    odd = save_mat(tmp_path / "odd.mat", {"T": props, "bg": lab.bg_mT}, "v7")
    assert refused("import", odd, "--mapping", MAPPING, "--out", tmp_path / "o.h5") == (
        f"error: {odd}: t: a MATLAB cell, not numbers or text (readings.time); convert it in "
        "MATLAB to numbers, text or a duration")
    own = MatlabOpaque(properties={"gain": np.array([[2.0]])}, classname="LabTracker")
    flat = save_mat(tmp_path / "flat.mat", dict(lab.columns(t=lab.t_s), bg=lab.bg_mT, trk=own), "v7")
    m = mapping(tmp_path, lambda d: (d["table"].remove("variable"), d["configs"].__setitem__("column", "trk")))
    assert refused("import", flat, "--mapping", m, "--out", tmp_path / "o.h5") == (
        f"error: {flat}: trk: a MATLAB LabTracker, not numbers or text (configs.column); convert it in "
        "MATLAB to numbers, text or a duration")
    m = mapping(tmp_path, lambda d: d["table"].__setitem__("variable", "trk"))
    assert refused("import", flat, "--mapping", m, "--out", tmp_path / "o.h5") == (
        f"error: {m}: table.variable: 'trk' in {flat} is a MATLAB LabTracker, not a table")
    csv = tmp_path / "run.csv"
    csv.write_text("cfg,sensor,bx,by,bz\n")
    assert refused("import", csv, "--mapping", MAPPING, "--out", tmp_path / "o.h5") == (
        f"error: {MAPPING}: table.variable: only for a MATLAB .mat table ({csv} is csv)")
    assert not list(tmp_path.glob("*.h5"))


def test_a_matlab_file_that_cannot_be_read_says_what_it_holds_and_what_to_do(tmp_path):
    lab = Patch()
    good = save_mat(tmp_path / "good.mat", {"T": matlab_table(lab.columns()), "bg": lab.bg_mT}, "v7",
                    do_compression=False)
    raw = bytearray(good.read_bytes())
    raw[-300:-200] = b"\xff" * 100  # the objects' part (MATLAB's subsystem) damaged
    bad = tmp_path / "bad.mat"
    bad.write_bytes(bytes(raw))
    line = refused("import", bad, "--mapping", MAPPING, "--out", tmp_path / "o.h5")
    assert line.startswith(f"error: {bad}: cannot read the MATLAB file (")
    assert line.endswith("; it holds T (table), bg (double 3×16): copy it again or re-save it from "
                         "MATLAB (save(file, names..., '-v7.3')); as a last resort export each table "
                         "with writetable(T, 'T.csv')")
    # cut short (a copy that stopped half-way): not even the variables read; what to do is said
    cut = tmp_path / "cut.mat"
    cut.write_bytes(good.read_bytes()[:3000])
    line = refused("import", cut, "--mapping", MAPPING, "--out", tmp_path / "o.h5")
    assert line.startswith(f"error: {cut}: cannot read the MATLAB file (")
    assert line.endswith("; not even its list of variables reads: a damaged, cut-short or non-MATLAB file; "
                         "copy it again from the original or re-save it from MATLAB")
    assert not (tmp_path / "o.h5").exists()


# ----------------------------------------------------------------------------- backgrounds


def _csv_run(tmp_path: Path, lab: Patch) -> Path:
    """The lab's run as a long CSV (its first configurations), time in a column `t`."""
    rows = ["cfg,sensor,bx,by,bz,px,py,pz,qx,qy,qz,qw,sx,sy,sz,t"]
    for i in range(4 * N):
        rows.append(",".join([str(lab.cfg[i]), str(lab.sensor[i] + 1)] + [repr(float(x)) for x in [
            *lab.B_mT[i], *lab.pos_mm[i], *lab.q[i], *lab.spos_mm[i], lab.t_s[i]]]))
    path = tmp_path / "run1.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


def _csv_mapping(tmp_path: Path, **background) -> Path:
    def edit(d):
        d["table"].remove("variable")
        d["pose"]["position"], d["pose"]["columns"] = ["px", "py", "pz"], ["qx", "qy", "qz", "qw"]
        d["sensors"]["survey"]["position"] = ["sx", "sy", "sz"]
        d["background"] = background
    return mapping(tmp_path, edit)


@pytest.mark.parametrize("form", ["long", "wide", "matrix 3 × N", "matrix N × 3", "µT", "MATLAB table"])
def test_a_background_without_time_is_one_capture_of_one_reading(tmp_path, form):
    """A per-sensor background: a CSV with a sensor column and three field columns (no time
    column), a one-row wide CSV, a .mat matrix 3 × 16 or 16 × 3, a MATLAB table of one row per
    sensor, in field.unit or its own."""
    lab = Patch()
    bg_mT = lab.bg_mT.T  # (16, 3)
    table = _csv_run(tmp_path, lab)
    if form in ("long", "µT"):
        scale = 1e3 if form == "µT" else 1.0
        (tmp_path / "run1_background.csv").write_text("sensor,bx,by,bz\n" + "".join(
            f"{n + 1},{float(bg_mT[n, 0] * scale)!r},{float(bg_mT[n, 1] * scale)!r},"
            f"{float(bg_mT[n, 2] * scale)!r}\n" for n in range(N)))
        m = _csv_mapping(tmp_path, table="{stem}_background.csv", **({"unit": "uT"} if scale > 1 else {}))
    elif form == "wide":
        table = tmp_path / "wide.csv"
        head = ["cfg", *[f"B{n}_{a}" for n in range(1, 17) for a in "xyz"], "px", "py", "pz", "qx",
                "qy", "qz", "qw", "t"]
        def frame(c):
            return [c, *lab.B_mT[lab.cfg == c][np.argsort(lab.sensor[lab.cfg == c])].reshape(-1),
                                   *lab.pos_mm[c * N], *lab.q[c * N], lab.t_s[c * N]]
        table.write_text(",".join(head) + "\n" + "".join(",".join(map(repr, map(float, frame(c)))) + "\n"
                                                         for c in range(3)))
        (tmp_path / "wide_bg.csv").write_text(",".join(head[1:49]) + "\n" + ",".join(map(repr, bg_mT.reshape(-1).tolist())))

        def edit(d):
            d["table"] = {"layout": "wide"}
            d["field"] = {"pattern": "B{i}_{axis}", "unit": "mT"}
            d["sensors"] = {"count": 16, "index_base": 1, "unit": "mm", "grid_shape": [4, 4], "pitch": 18.0}
            d["pose"]["position"], d["pose"]["columns"] = ["px", "py", "pz"], ["qx", "qy", "qz", "qw"]
            d["configs"] = {"by": "frame"}
            d["background"] = {"table": "wide_bg.csv"}
            d.remove("frame")
        m = mapping(tmp_path, edit)
    elif form == "MATLAB table":
        save_mat(tmp_path / "bg.mat", {"B0": matlab_table({"sensor": np.arange(1.0, 17.0), "bx": bg_mT[:, 0],
                                                           "by": bg_mT[:, 1], "bz": bg_mT[:, 2]})}, "v7.3")
        m = _csv_mapping(tmp_path, table="bg.mat", variable="B0")
    else:
        mat = bg_mT.T if form == "matrix 3 × N" else bg_mT
        save_mat(tmp_path / "bg.mat", {"bg": mat, "note": "the lab's background"}, "v7")
        m = _csv_mapping(tmp_path, table="bg.mat", variable="bg")
    code, lines = calib("import", table, "--mapping", m, "--out", tmp_path / "o.h5")
    assert code == 0, lines
    b = read_dataset(tmp_path / "o.h5")
    want = exact(bg_mT * 1e3, -6) if form == "µT" else exact(bg_mT, -3)
    assert b.background_B.tolist() == [[want.tolist()]] and b.background_t.tolist() == [[0.0]]
    assert lines[0].split(", background ")[1].startswith("1 × 1 ")
    assert any(ln.startswith("note: background: ") and ln.endswith("one capture of one reading at t = 0")
               for ln in lines)


@pytest.mark.parametrize("case", ["shape", "3 × 3", "rows disagree", "timeless with two frames",
                                  "a variable in a CSV run", "unit with flagged rows", "rows without variable",
                                  "sensor missing", "timeless value missing", "not a matrix"])
def test_background_refusals(tmp_path, case):
    lab = Patch()
    table = _csv_run(tmp_path, lab)
    out = tmp_path / "o.h5"
    if case == "shape":
        save_mat(tmp_path / "bg.mat", {"bg": np.zeros((4, 16))}, "v7")
        m = _csv_mapping(tmp_path, table="bg.mat", variable="bg")
        want = (f"error: {tmp_path / 'bg.mat'}: bg: is 4 × 16; a background of 16 sensors is 3 × 16 "
                "(a row per axis) or 16 × 3 (a row per sensor) (background.variable)")
    elif case in ("3 × 3", "rows disagree"):
        save_mat(tmp_path / "bg.mat", {"bg": np.arange(9.0).reshape(3, 3), "bg16": np.zeros((3, 16))}, "v7")
        rows = tmp_path / "three.csv"
        rows.write_text("cfg,sensor,bx,by,bz,px,py,pz,qx,qy,qz,qw,t\n" + "".join(
            f"0,{n},1,2,3,0,0,50,0,0,0,1,0\n" for n in (1, 2, 3)))

        def edit(d):
            d["table"].remove("variable")
            d["sensors"] = {"count": 3, "index": "sensor", "index_base": 1,
                            "positions": [[0, 0, 0], [10, 0, 0], [0, 10, 0]], "unit": "mm"}
            d["pose"]["position"], d["pose"]["columns"] = ["px", "py", "pz"], ["qx", "qy", "qz", "qw"]
            d["background"] = {"table": "bg.mat", "variable": "bg16" if case == "rows disagree" else "bg"}
            if case == "rows disagree":
                d["background"]["rows"] = "sensors"
            d.remove("frame")
        m = mapping(tmp_path, edit)
        table = rows
        want = (f"error: {m}: background.rows: {tmp_path / 'bg.mat'}: bg is 3 × 3 and there are 3 "
                'sensors: say whether its rows are the axes x, y, z ("axes") or the sensors ("sensors")'
                if case == "3 × 3" else
                f"error: {tmp_path / 'bg.mat'}: bg16: is 3 × 16, but background.rows = 'sensors' says "
                "3 × 3 for 3 sensors (background.rows)")
        if case == "3 × 3":  # and once the rows are declared, either way round
            for rows_are, first in (("axes", [0.0, 3e-3, 6e-3]), ("sensors", [0.0, 1e-3, 2e-3])):
                m2 = mapping(tmp_path, lambda d, r=rows_are: d["background"].__setitem__("rows", r), base=m,
                             name="m2.toml")
                code, lines = calib("import", table, "--mapping", m2, "--out", tmp_path / f"{rows_are}.h5")
                assert code == 0, lines
                assert read_dataset(tmp_path / f"{rows_are}.h5").background_B[0, 0, 0].tolist() == first
    elif case == "timeless with two frames":
        (tmp_path / "run1_background.csv").write_text("sensor,bx,by,bz\n" + "".join(
            f"{n % 16 + 1},0.01,0.02,0.03\n" for n in range(32)))
        m = _csv_mapping(tmp_path, table="{stem}_background.csv")
        want = (f"error: {tmp_path / 'run1_background.csv'}: 2 background frames and no time column 't' "
                "(readings.time): a background without time is one reading of each sensor")
    elif case == "a variable in a CSV run":
        m = _csv_mapping(tmp_path, variable="bg")
        want = f"error: {m}: background.variable: only for a MATLAB .mat file ({table} is csv)"
    elif case == "unit with flagged rows":
        m = _csv_mapping(tmp_path, column="bg", unit="uT")
        want = (f"error: {m}: background.unit: only with background.table or background.variable "
                "(flagged rows are in field.unit)")
    elif case == "rows without variable":
        m = _csv_mapping(tmp_path, table="x.csv", rows="axes")
        want = f"error: {m}: background.rows: only with background.variable (a 3 × N or N × 3 matrix)"
    elif case == "sensor missing":
        bg = np.zeros((3, 16))
        bg[1, 6] = np.nan
        save_mat(tmp_path / "bg.mat", {"bg": bg}, "v7")
        m = _csv_mapping(tmp_path, table="bg.mat", variable="bg")
        want = (f"error: {tmp_path / 'bg.mat'}: bg: sensor 7: missing or non-finite background value "
                "(background.variable)")
    elif case == "timeless value missing":
        (tmp_path / "run1_background.csv").write_text("sensor,bx,by,bz\n" + "".join(
            f"{n + 1},0.01,{'' if n == 11 else 0.02},0.03\n" for n in range(16)))
        m = _csv_mapping(tmp_path, table="{stem}_background.csv")
        want = (f"error: {tmp_path / 'run1_background.csv'}: sensor 12: missing background value "
                "(background readings must be complete)")
    else:
        save_mat(tmp_path / "bg.mat", {"bg": np.array(["x", "y"], dtype=object)}, "v7")
        m = _csv_mapping(tmp_path, table="bg.mat", variable="bg")
        want = (f"error: {tmp_path / 'bg.mat'}: bg: a MATLAB cell of shape (1, 2), not a 3 × 16 or "
                "16 × 3 matrix of numbers (background.variable)")
    assert refused("import", table, "--mapping", m, "--out", out) == want
    assert not out.exists()


# ----------------------------------------------------------------------------- surveys


def test_repeated_surveys_are_reduced_by_the_declared_rule(tmp_path):
    """reduce = "mean" keeps each sensor's mean survey, "first" its first one (as before,
    refused beyond 1 µm unless tol_m says more); both store the scatter about the kept one."""
    lab = Patch()
    table = lab.save(tmp_path / "data1.mat")
    mean, rms = lab.survey_scatter()
    m = mapping(tmp_path, lambda d: d.remove("frame"))  # the tracker's frame kept: positions as surveyed
    assert calib("import", table, "--mapping", m, "--out", tmp_path / "mean.h5")[0] == 0
    b = read_dataset(tmp_path / "mean.h5")
    assert b.array.positions.tolist() == mean.tolist()
    np.testing.assert_allclose(b.survey_rms_m, rms, rtol=1e-12)
    first = mapping(tmp_path, lambda d: (d.remove("frame"), d["sensors"]["survey"].update(reduce="first"),
                                         d["sensors"]["survey"].remove("tol_m")))
    line = refused("import", table, "--mapping", first, "--out", tmp_path / "first.h5")
    assert "sensors.survey.tol_m; sensors.survey.reduce = 'first'" in line and ", beyond 1e-06 (" in line
    loose = mapping(tmp_path, lambda d: d["sensors"]["survey"].__setitem__("tol_m", 1e-3), base=first)
    code, lines = calib("import", table, "--mapping", loose, "--out", tmp_path / "first.h5")
    assert code == 0, lines
    assert "note: sensor positions: the first survey of each sensor (sensors.survey.reduce = 'first'); " \
           "a survey beyond 1 mm or 0.01° of it is refused (sensors.survey.tol_m, tol_deg)" in lines
    c = read_dataset(tmp_path / "first.h5")
    p = exact(lab.spos_mm, -3)
    kept = np.stack([p[np.flatnonzero(lab.sensor == n)[0]] for n in range(N)])
    assert c.array.positions.tolist() == kept.tolist()
    np.testing.assert_allclose(c.survey_rms_m, [np.sqrt(np.mean(np.sum((p[lab.sensor == n] - kept[n]) ** 2, 1)))
                                                for n in range(N)], rtol=1e-12)
    assert (c.survey_rms_m > b.survey_rms_m).all()  # the first is farther from the others than the mean


def test_an_outlier_survey_is_refused_naming_the_sensor_as_the_lab_does(tmp_path):
    lab = Patch()
    i = int(np.flatnonzero(lab.sensor == 9)[20])  # the 21st survey of sensor 10
    lab.spos_mm[i, 2] += 0.8
    table = lab.save(tmp_path / "data1.mat")
    line = refused("import", table, "--mapping", MAPPING, "--out", tmp_path / "o.h5")
    assert line.startswith(f"error: {table}: row {i + 1}: sensor 10: surveyed position (m) differs from the "
                           "mean of its 63 surveys by 0.000")
    assert line.endswith(", beyond 0.0005 (sensors.survey.tol_m; sensors.survey.reduce = 'mean')")


def test_surveyed_orientations_take_their_chordal_mean(tmp_path):
    """Each sensor's orientation surveyed 63 times (scatter 0.2°): kept as the mean rotation
    projected back onto SO(3), the true one within 0.05°; a survey 3° off is refused."""
    lab = Patch()
    rng = np.random.default_rng(8)
    R_true = P.rotvec_to_matrix(rng.normal(0, 0.4, (N, 3)))
    jitter = P.rotvec_to_matrix(rng.normal(0, np.radians(0.2) / np.sqrt(3), (C * N, 3)))
    R = jitter @ R_true[lab.sensor]
    quat = P.matrix_to_quat(R)[:, [1, 2, 3, 0]] * rng.choice([-1.0, 1.0], (C * N, 1))  # q, −q alike

    def edit(d):
        d.remove("frame")
        d["sensors"]["survey"].update(orientation="quat_xyzw", columns=["sq(:,1)", "sq(:,2)", "sq(:,3)",
                                                                         "sq(:,4)"])
    m = mapping(tmp_path, edit)
    table = save_mat(tmp_path / "o.mat", {"T": matlab_table(lab.columns(sq=quat)), "bg": lab.bg_mT}, "v7")
    assert calib("import", table, "--mapping", m, "--out", tmp_path / "o.h5")[0] == 0
    got = read_dataset(tmp_path / "o.h5").array.rotations
    assert np.allclose(np.einsum("nji,njk->nik", got, got), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(got), 1.0)
    assert np.degrees(P.rotation_angle(np.einsum("nji,njk->nik", R_true, got))).max() < 0.05
    i = int(np.flatnonzero(lab.sensor == 4)[7])
    quat[i] = P.matrix_to_quat(P.rotvec_to_matrix(np.radians([3.0, 0, 0])) @ R_true[4])[[1, 2, 3, 0]]
    table = save_mat(tmp_path / "o.mat", {"T": matlab_table(lab.columns(sq=quat)), "bg": lab.bg_mT}, "v7")
    line = refused("import", table, "--mapping", m, "--out", tmp_path / "x.h5")
    assert line.startswith(f"error: {table}: row {i + 1}: sensor 5: surveyed orientation (deg) differs from "
                           "the mean of its 63 surveys by 2.")
    assert line.endswith("beyond 1 (sensors.survey.tol_deg; sensors.survey.reduce = 'mean')")


@pytest.mark.parametrize("case", ["reduce", "names twice", "names count", "names not text", "name unknown",
                                  "survey scatter alone", "survey scatter with a survey",
                                  "survey scatter length", "survey scatter negative", "survey counts",
                                  "survey table variable is a matrix", "survey variable in a CSV",
                                  "table variable and struct", "table variable in arrays"])
def test_sensor_key_refusals(tmp_path, case):
    lab = Patch()
    table = lab.save(tmp_path / "data1.mat")
    names = [f"s{i}" for i in range(1, 17)]

    def inline(d, rms, count):  # positions from the grid, the scatter as an export writes it
        d["sensors"].remove("survey")
        d.remove("frame")
        d["sensors"].update(pitch=18.0, survey_rms_m=rms, survey_count=count)
    edits = {
        "reduce": (lambda d: d["sensors"]["survey"].__setitem__("reduce", "median"),
                   "sensors.survey.reduce: must be one of mean, first; got 'median'"),
        "names twice": (lambda d: d["sensors"].__setitem__("names", names[:-1] + ["s1"]),
                        "sensors.names: 's1' names more than one sensor"),
        "names count": (lambda d: d["sensors"].__setitem__("names", names[:-1]),
                        "sensors.names: 15 sensors, but sensors.count says 16 (sensor count mismatch)"),
        "names not text": (lambda d: d["sensors"].__setitem__("names", list(range(16))),
                           "sensors.names: expected a list of sensor names (non-empty strings), got [0, 1,"),
        "name unknown": (lambda d: (d["sensors"].__setitem__("names", names),
                                    d["sensors"]["survey"].update(variable="S", index="who")),
                         "row 1: column 'who': sensor 'Z9' is not one of sensors.names "
                         "(sensors.survey.index; sensors.names)"),
        "survey scatter alone": (lambda d: (d["sensors"].__setitem__("survey_rms_m", [0.0] * 16)),
                                 "sensors.survey_count: missing (survey_rms_m and survey_count go together)"),
        "survey scatter with a survey": (lambda d: d["sensors"].update(survey_rms_m=[0.0] * 16,
                                                                       survey_count=[1] * 16),
                                         "sensors.survey_rms_m: [sensors.survey] measures the scatter "
                                         "itself; keep one"),
        "survey scatter length": (lambda d: inline(d, [0.0] * 4, [1] * 4),
                                  "sensors.survey_rms_m: 4 sensors, but sensors.count says 16 "
                                  "(sensor count mismatch)"),
        "survey scatter negative": (lambda d: inline(d, [-1e-6] * 16, [1] * 16),
                                    "sensors.survey_rms_m: expected a list of finite distances >= 0 (m), "
                                    "got [-1e-06,"),
        "survey counts": (lambda d: inline(d, [0.0] * 16, [1] * 15),
                          "sensors.survey_count: 15 counts, but survey_rms_m has 16 values"),
        "survey table variable is a matrix": (lambda d: d["sensors"]["survey"].update(variable="bg",
                                                                                     index="sensor"),
                                              f"{table}: bg: a MATLAB double, not a table "
                                              "(sensors.survey.variable)"),
        "survey variable in a CSV": (lambda d: d["sensors"]["survey"].update(table="s.csv", variable="S",
                                                                            index="sensor"),
                                     f"sensors.survey.variable: only for a MATLAB .mat file "
                                     f"({tmp_path / 's.csv'} is csv)"),
        "table variable and struct": (lambda d: d["table"].__setitem__("struct", "rec"),
                                      "table.variable: ambiguous: table.struct and table.variable both "
                                      "say it; keep one"),
        "table variable in arrays": (lambda d: d["table"].__setitem__("layout", "arrays"),
                                     "table.variable: only for layout = long or wide (this mapping: arrays)"),
    }
    edit, words = edits[case]
    (tmp_path / "s.csv").write_text("sensor,x,y,z\n")
    m = mapping(tmp_path, edit)
    if case == "name unknown":
        table = lab.save(tmp_path / "data1.mat", S=matlab_table({"who": ["Z9"] + names[1:],
                                                                 "spos": lab.spos_mm[:16]}))
        m = mapping(tmp_path, lambda d: d["sensors"]["survey"].update(
            position=["spos(:,1)", "spos(:,2)", "spos(:,3)"]), base=m)
    line = refused("import", table, "--mapping", m, "--out", tmp_path / "o.h5")
    assert words in line, (words, line)
    assert not (tmp_path / "o.h5").exists()


def test_arrays_take_a_background_matrix_without_times(tmp_path):
    """layout = arrays: background.variable a 3 × N matrix (no time_variable) is one capture at
    t = 0; K × S' × N × 3 captures without background.time_variable are refused, and a
    time_variable without its variable."""
    from scipy.io import savemat

    rng = np.random.default_rng(2)
    bg = rng.normal(0, 1e-5, (3, 4))
    pose = np.array([[0.0, 0.0, 0.05, 0.0, 0.0, 1.0], [0.01, 0.0, 0.06, 1.0, 0.0, 0.0]])
    savemat(tmp_path / "a.mat", {"B": rng.normal(0, 1e-5, (2, 1, 4, 3)), "pose": pose, "t": [[0.0], [1.0]],
                                 "positions": rng.normal(0, 0.01, (4, 3)), "bg": bg,
                                 "bg4": rng.normal(0, 1e-5, (2, 1, 4, 3))})
    base = {"table": {"layout": "arrays"}, "field": {"variable": "B", "unit": "T"},
            "sensors": {"positions_variable": "positions", "unit": "m"},
            "pose": {"variable": "pose", "unit": "m", "orientation": "axis"},
            "readings": {"time": "t"}, "magnet": {"shape": "dipole", "moment_Am2": 0.1}}
    m = tmp_path / "a.toml"
    m.write_text(tomlkit.dumps(dict(base, background={"variable": "bg"})))
    code, lines = calib("import", tmp_path / "a.mat", "--mapping", m, "--out", tmp_path / "a.h5")
    assert code == 0, lines
    b = read_dataset(tmp_path / "a.h5")
    assert b.background_B.tolist() == [[bg.T.tolist()]] and b.background_t.tolist() == [[0.0]]
    m.write_text(tomlkit.dumps(dict(base, background={"variable": "bg4"})))
    assert refused("import", tmp_path / "a.mat", "--mapping", m, "--out", tmp_path / "b.h5") == (
        f"error: {tmp_path / 'a.mat'}: bg4: a MATLAB double of shape (2, 1, 4, 3), not a 3 × 4 or 4 × 3 "
        "matrix of numbers (background.variable; K × S' × N × 3 captures need background.time_variable)")
    m.write_text(tomlkit.dumps(dict(base, background={"time_variable": "t"})))
    assert refused("import", tmp_path / "a.mat", "--mapping", m, "--out", tmp_path / "b.h5") == (
        f"error: {m}: background.variable: missing (background.time_variable gives the times of "
        "background.variable)")


def test_a_numeric_sensor_column_is_numbered_even_when_the_names_are_numbers(tmp_path):
    """sensors.names = ["16", ..., "1"] with index_base = 1: the sensor column's numbers count
    from index_base (sensor 1 is the first, labelled "16"); only text is matched to the names,
    so an export (a numbered column beside any labels) reads back in place."""
    lab = Patch()

    def edit(d):
        d["sensors"]["names"] = [str(i) for i in range(16, 0, -1)]
        d["background"] = {}
        d.remove("frame")
    m = mapping(tmp_path, edit, base=_csv_mapping(tmp_path), name="names.toml")
    code, lines = calib("import", _csv_run(tmp_path, lab), "--mapping", m, "--out", tmp_path / "o.h5")
    assert code == 0, lines
    b = read_dataset(tmp_path / "o.h5")
    row = int(np.flatnonzero((lab.cfg == 0) & (lab.sensor == 0))[0])  # the lab's sensor 1
    assert b.array.label(0) == "16" and b.B[0, 0, 0].tolist() == exact(lab.B_mT[row], -3).tolist()


def test_labels_name_the_sensors_in_survey_messages(tmp_path):
    """A sensor the survey never saw is named as the lab numbers it (index_base = 1)."""
    lab = Patch()
    keep = lab.sensor != 15
    lab.spos_mm[~keep] = np.nan  # sensor 16 never surveyed
    table = lab.save(tmp_path / "data1.mat")
    assert refused("import", table, "--mapping", MAPPING, "--out", tmp_path / "o.h5") == (
        f"error: {table}: no survey of sensor 16 (sensors.survey.position)")


def test_an_export_keeps_the_labels_and_the_survey_scatter(tmp_path):
    """calib export writes sensors.names and the survey scatter into its mapping (and the
    MATLAB meta struct); importing the export gives them back."""
    lab = Patch()
    table = lab.save(tmp_path / "data1.mat")
    assert calib("import", table, "--mapping", MAPPING, "--out", tmp_path / "a.h5")[0] == 0
    a = read_dataset(tmp_path / "a.h5")
    for out in (tmp_path / "e.csv", tmp_path / "e.mat"):
        assert calib("export", tmp_path / "a.h5", "--out", out)[0] == 0
        doc = tomlkit.parse(Path(f"{out}.mapping.toml").read_text())
        assert doc["sensors"]["names"] == list(a.array.labels)
        assert doc["sensors"]["survey_count"] == [63] * N
        back = out.with_name(out.name + ".h5")
        code, lines = calib("import", out, "--mapping", f"{out}.mapping.toml", "--out", back)
        assert code == 0, lines
        b = read_dataset(back)
        assert b.array.labels == a.array.labels and b.survey_rms_m.tolist() == a.survey_rms_m.tolist()
        assert b.survey_count.tolist() == a.survey_count.tolist()
        assert [ln for ln in lines if ln.startswith("sensor survey:")] == [
            ln for ln in calib("validate", tmp_path / "a.h5")[1] if ln.startswith("sensor survey:")]
    from scipy.io import loadmat

    names = loadmat(tmp_path / "e.mat")["meta"]["array"][0, 0]["names"][0, 0]  # a 16 × 1 cell
    assert names.shape == (N, 1) and [str(x[0]) for x in names[:, 0]] == list(a.array.labels)


# ----------------------------------------------------------------------------- the user's path


def test_the_labs_table_goes_from_import_to_a_diagnosis_in_its_own_words(tmp_path):
    """The whole path of the issue: the lab's MATLAB table imported as it is, then diagnosed:
    the report and diagnosis.json name sensors 1..16 as the lab does, the repeated surveys'
    scatter is reported beside the tracker's error, the noise is called assumed with its
    source, and two such runs are compared in the tracker's frame (the second moved 0.5 mm)."""
    lab = Patch()
    out = {}
    for name, shift in (("run1", 0.0), ("run2", 0.5)):
        moved = Patch()
        moved.pos_mm = lab.pos_mm + np.array([shift, 0.0, 0.0])
        moved.spos_mm = lab.spos_mm + np.array([shift, 0.0, 0.0])
        code, lines = calib("import", moved.save(tmp_path / f"{name}.mat"), "--mapping", MAPPING,
                            "--out", tmp_path / f"{name}.h5")
        assert code == 0, lines
        out[name] = tmp_path / f"{name}.h5"
    code, lines = calib("diagnose", out["run1"], out["run2"], "--out", tmp_path / "d")
    assert code == 0, lines
    rep = json.loads((tmp_path / "d" / "diagnosis.json").read_text())
    labels = [str(i) for i in range(1, 17)]
    assert rep["sensor_labels"] == labels
    assert set(rep["unexplained"]["where"]["worst_sensor_labels"]) <= set(labels)
    assert [g["sensor_label"] for g in rep["unexplained"]["regions"] if g["kind"] == "sensor"] == labels
    marker = rep["tracker_sigma_m"]["survey_marker_sigma_m"]
    assert marker == pytest.approx(0.03e-3, rel=0.2)  # the surveys' 0.03 mm per axis
    assert not rep["noise_source"]["measured"] and rep["noise_source"]["to_measure"]
    page = html.unescape((tmp_path / "d" / "report.html").read_text())
    assert "assumed" in page and "bounds the tracker's error from above" in page
    worst = rep["unexplained"]["where"]["worst_sensor_labels"]
    assert f"worst sensors ({', '.join(worst)})" in page
    # run 2 is the same patch 0.5 mm further along the tracker's x: its own array frame hides
    # the move, the import's recorded frame gives it back
    second = rep["survey_vs_run_1"][1]
    assert second["rigid_move_m"] == pytest.approx(0.5e-3, abs=2e-6)
    assert second["deformation_max_m"] < 1e-9 and second["deformation_max_sensor"] in labels
    assert "tracker's" in rep["survey_frames"]["rigid"]
