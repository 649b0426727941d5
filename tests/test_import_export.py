"""`calib import` / `calib export`: other labs' tables into pirnet-calib/1 and back out.

Round trips are bitwise (CSV long, CSV wide, MATLAB v5, MATLAB v7.3); orientation
conventions all give the same 5-DoF axes; unit conversions are exact; each malformed
mapping or table is refused with one line naming the mapping key; a one-reading-per-
configuration run with a per-run survey imports with S = 1 and the surveyed positions.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomlkit
from scipy.io import loadmat, whosmat

from calib.config.loader import PROCEDURES_DIR, ProcedureError
from calib.data.dataset import DatasetError, read_dataset
from calib.data.exporter import export_dataset, mapping_path_for
from calib.data.files import OutputError
from calib.data.importer import import_table
from calib.data.writer import write_dataset
from pirnet import pose as P
from pirnet.dipole import dipole_field
from pirnet.geometry import MU0, SensorArray
from pirnet.rigid import Transform

IMPORT_DIR = PROCEDURES_DIR / "import"


# ----------------------------------------------------------------------------- helpers


def toml_text(d: dict) -> str:
    """A mapping given as a dict of tables, as TOML (tomlkit, as the exporter writes it)."""
    return tomlkit.dumps(d)


def write_csv(path: Path, header: list[str], rows: list[list], delimiter: str = ",") -> Path:
    def cell(x):
        if x is None:
            return ""
        return repr(float(x)) if isinstance(x, (float, np.floating)) else str(x)

    path.write_text("\n".join([delimiter.join(header)] +
                              [delimiter.join(cell(x) for x in r) for r in rows]) + "\n")
    return path


def same(a, b) -> bool:
    """Bitwise equal arrays: dtype, shape, values (NaN where NaN), signs of zeros."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b)))
    return bool(np.array_equal(a, b))


def assert_same_dataset(a, b, *, extras: bool) -> None:
    for key in ("B", "t", "pose", "valid", "pose_std", "temperature", "tcp", "background_B",
                "background_t"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None), key
        if x is not None:
            assert same(x, y), key
    assert same(a.array.positions, b.array.positions)
    assert same(a.array.rotation_stack, b.array.rotation_stack)
    assert (a.array.rotations is None) == (b.array.rotations is None)
    for key in ("grid_shape", "sensor_model", "full_scale_T", "lsb_T", "labels"):
        assert getattr(a.array, key) == getattr(b.array, key), key
    for key in ("survey_rms_m", "survey_count"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None) and (x is None or same(x, y)), key
    assert a.magnet == b.magnet and a.magnet.extras == b.magnet.extras
    assert b.attrs["source"] == "imported" and b.attrs["original_source"] == a.attrs["source"]
    for k, v in a.attrs.items():
        if k not in ("source", "schema"):
            assert np.array_equal(v, b.attrs[k]) if isinstance(v, np.ndarray) else v == b.attrs[k], k
    if extras:
        assert set(a.extras) == set(b.extras)
        for k in a.extras:
            assert same(a.extras[k], b.extras[k]), k


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A simulated run as the simulator writes it (float32 readings, no valid, extras) and a
    richer one: float64 readings, invalid readings one of them NaN, sensor rotations, TCP,
    sensor labels and a reduced survey's scatter."""
    from calib.config.bench import load_bench
    from calib.config.plan import Plan, grid_plan_poses
    from calib.sim.simulate import simulate_dataset

    d = tmp_path_factory.mktemp("interop")
    poses = grid_plan_poses((-0.04, 0.04, 2), (-0.04, 0.04, 2), (0.07, 0.1, 1), 1, (30, 150), 5)
    sim = d / "sim.h5"
    simulate_dataset(str(sim), load_bench(), Plan("tiny-4", poses, samples_per_config=3,
                                                  background_samples=2), seed=11)
    ds = read_dataset(sim)
    rng = np.random.default_rng(4)
    N = ds.n_sensors
    rot = P.rotvec_to_matrix(rng.normal(0, 0.3, (N, 3)))
    rot[0] = np.diag([1.0, -1.0, -1.0])
    B = ds.B.astype(np.float64) * (1 + 1e-9 * rng.normal(size=ds.B.shape))  # not float32-exact
    B[1, 2, 3, 0] = np.nan
    valid = np.ones(ds.B.shape[:2], bool)
    valid[1, 2] = valid[3, 0] = False
    C, S = ds.B.shape[:2]
    extras = {"overflow": rng.random((C, S, N)) < 0.3,  # per reading and sensor
              "gain_code": rng.integers(-2**40, 2**40, (C, S)),  # per reading, int64
              "drift": rng.normal(size=(C, S, N, 2)).astype(np.float32),  # per sensor, a tail
              "sensor": np.arange(C, dtype=np.uint8) + 250,  # per configuration; a taken name
              "block": rng.normal(size=(C, 2, 3))}  # per configuration, flattened row-major
    extras["block"][1, 0, 2] = np.nan
    labels = tuple(f"{row}{col}" for row in "ABCDE" for col in range(1, 6))  # the lab's names
    rich = replace(ds, B=B, valid=valid, array=replace(ds.array, rotations=rot, labels=labels),
                   tcp=rng.normal(size=(ds.n_configs, 6)), extras=extras,
                   survey_rms_m=rng.uniform(0, 8e-5, N), survey_count=rng.integers(1, 64, N))
    rich.pose[0, 0] = -0.0  # a negative zero survives too
    rich_path = d / "rich.h5"
    write_dataset(rich_path, rich)
    from calib.bench.collect import collect

    col = d / "collect.h5"
    res = collect(load_bench(), Plan("tiny-4", poses, samples_per_config=3, settle_s=0.05,
                                     background_samples=2), str(col))
    assert res.complete
    return d, {"sim": sim, "rich": rich_path, "collect": col}


def write_v73(path: Path, mat_v5: Path) -> None:
    """The variables of a v5 file as MATLAB v7.3 writes them: HDF5 with a 512-byte MATLAB
    header, every array column-major (its dimensions reversed), MATLAB_class attributes,
    structs as groups, char as uint16, cells as references into #refs#."""
    variables = loadmat(mat_v5, squeeze_me=False, struct_as_record=True)
    logical = {name for name, _, cls in whosmat(mat_v5) if cls == "logical"}

    def put(g, name, v):
        if isinstance(v, np.ndarray) and v.dtype.names:
            sub = g.create_group(name)
            sub.attrs["MATLAB_class"] = np.bytes_("struct")
            for k in v.dtype.names:
                put(sub, k, v[k][0, 0])
            return
        if v.dtype.kind == "U":
            codes = np.array([[ord(c) for c in str(v.reshape(-1)[0])]], dtype=np.uint16)
            ds = g.create_dataset(name, data=codes.T)
            ds.attrs["MATLAB_class"] = np.bytes_("char")
            return
        if v.dtype.kind == "O":  # a cell: references to its elements in #refs#
            refs = g.file.require_group("#refs#")
            cells = np.empty(v.shape, dtype=h5py.ref_dtype)
            for idx, x in np.ndenumerate(v):
                key = f"c{len(refs)}"
                put(refs, key, x)
                cells[idx] = refs[key].ref
            ds = g.create_dataset(name, data=np.ascontiguousarray(cells.T))
            ds.attrs["MATLAB_class"] = np.bytes_("cell")
            return
        cls = "logical" if name in logical else {"f8": "double", "f4": "single", "i8": "int64",
                                                  "u1": "uint8"}[v.dtype.str[1:]]
        data = v.astype(np.uint8) if v.dtype == bool else v
        ds = g.create_dataset(name, data=np.ascontiguousarray(data.T))  # column-major on disk
        ds.attrs["MATLAB_class"] = np.bytes_(cls)

    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in variables.items():
            if not k.startswith("__"):
                put(f, k, v)
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 .".ljust(116)
                 + b"\x00" * 8 + b"\x00\x02" + b"IM")


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("which", ["sim", "rich", "collect"])
@pytest.mark.parametrize("fmt,layout", [("csv", "long"), ("csv", "wide"), ("mat", "long"), ("v73", "long")])
def test_export_import_round_trip_is_bitwise(runs, which, fmt, layout):
    d, paths = runs
    src = paths[which]
    a = read_dataset(src)
    stem = d / f"{which}-{fmt}-{layout}"
    out = stem.with_suffix(".mat" if fmt != "csv" else ".csv")
    summary = export_dataset(src, out, fmt="mat" if fmt == "v73" else fmt, layout=layout)
    assert (summary.C, summary.S, summary.N, summary.K) == (4, 3, 25, 2)
    mapping = Path(summary.mapping)
    assert mapping == mapping_path_for(out) and mapping.exists()
    table = out
    if fmt == "v73":
        table = stem.with_name(stem.name + "-73.mat")
        write_v73(table, out)
        with h5py.File(table) as f:  # MATLAB's C × S × N × 3 lies on disk as 3 × N × S × C
            assert f["B"].shape == (3, 25, 3, 4) and h5py.is_hdf5(table)
    got = import_table(table, mapping, stem.with_suffix(".h5"))
    assert (got.C, got.S, got.N, got.K, got.background_samples) == (4, 3, 25, 2, 2)
    b = read_dataset(stem.with_suffix(".h5"))
    assert_same_dataset(a, b, extras=True)
    if which == "rich":
        assert np.isnan(b.B[1, 2, 3, 0]) and not b.valid[1, 2] and b.B.dtype == np.float64
        assert b.array.label(0) == "A1" and b.survey_count.dtype == np.int64
    else:  # the project's own datasets: per sensor (bool), per configuration (float, int)
        want = {"overflow": ((4, 3, 25), bool), "target_pose": ((4, 6), np.float64),
                "body_quat_wxyz": ((4, 4), np.float64)}
        if which == "collect":
            want.update(retakes=((4,), np.int64), lost_frames=((4,), np.int64))
        else:  # a simulated run records the pose a noise-free tracker would have given
            want.update(tracker_free_pose=((4, 6), np.float64))
        assert {k: (v.shape, v.dtype) for k, v in b.extras.items()} == want
        assert b.extras["body_quat_wxyz"].any() and b.extras["target_pose"][:, 2].min() > 0
    assert not any("not exported" in n for n in summary.notes)


def test_csv_numbers_are_written_exactly(runs):
    d, paths = runs
    out = d / "exact.csv"
    export_dataset(paths["rich"], out, layout="long")
    rows = out.read_text().splitlines()
    head = rows[0].split(",")
    a = read_dataset(paths["rich"])
    first = dict(zip(head, next(r for r in rows[1:] if r.startswith("0,")).split(",")))
    assert float(first["x_m"]) == a.pose[0, 0] and first["x_m"] == "-0.0"
    assert float(first["Bx_T"]) == a.B[0, 0, 0, 0] and first["Bx_T"] == repr(float(a.B[0, 0, 0, 0]))


def test_shipped_mappings_read_the_exports(runs):
    """procedures/import/long-csv.toml and mat-v5.toml read `calib export` output of the
    default bench: same readings, poses, background; positions from the mapping's grid."""
    d, paths = runs
    a = read_dataset(paths["sim"])
    for fmt, mapping in (("csv", "long-csv.toml"), ("mat", "mat-v5.toml")):
        out = d / f"shipped.{fmt}"
        export_dataset(paths["sim"], out, fmt=fmt)
        import_table(out, IMPORT_DIR / mapping, d / f"shipped-{fmt}.h5")
        b = read_dataset(d / f"shipped-{fmt}.h5")
        for key in ("B", "t", "pose", "pose_std", "temperature", "background_B", "background_t"):
            assert same(getattr(a, key), getattr(b, key)), (mapping, key)
        assert same(a.array.positions, b.array.positions)  # 5 × 5 at 40 mm, exactly
        assert b.magnet.nominal_moment_Am2 == a.magnet.nominal_moment_Am2  # N45 Br·V/µ0
        if fmt == "csv":  # long-csv.toml names the simulator's own datasets too
            assert set(b.extras) == set(a.extras) == {"overflow", "target_pose", "body_quat_wxyz",
                                                      "tracker_free_pose"}
            assert all(same(a.extras[k], b.extras[k]) for k in a.extras)


# ----------------------------------------------------------------------------- conventions


def _bodies(u: np.ndarray, magnetic_axis: str, rng) -> np.ndarray:
    """Body rotations R with R @ a = u (a = the body's magnetic axis), random roll about it."""
    sign = -1.0 if magnetic_axis[0] == "-" else 1.0
    a = sign * np.eye(3)["xyz".index(magnetic_axis[-1])]
    to_z = P.quat_to_matrix(P.quat_conj(P.axis_to_quat(a)))  # a → +z
    roll = P.rotvec_to_matrix(rng.uniform(-np.pi, np.pi, (u.shape[0], 1)) * np.array([0.0, 0.0, 1.0]))
    R = P.quat_to_matrix(P.axis_to_quat(u)) @ roll @ to_z
    assert np.allclose(R @ a, u, atol=1e-14)
    return R


ROTATION_CASES = [("rotvec", {}), ("rotvec", {"angle_unit": "deg"}), ("quat_wxyz", {}),
                  ("quat_xyzw", {}), ("matrix", {}), ("matrix", {"matrix_order": "column"})]
CONVENTION_CASES = [("axis", {}, "+z")] + [(c, e, a) for c, e in ROTATION_CASES for a in ("+z", "-x", "+y")]


@pytest.mark.parametrize("convention,extra,magnetic_axis", CONVENTION_CASES)
def test_orientation_conventions_give_the_same_axes(tmp_path, convention, extra, magnetic_axis):
    rng = np.random.default_rng(7)
    u = rng.normal(size=(14, 3))
    u[0], u[1], u[2] = [0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    R = _bodies(u, magnetic_axis, rng)
    if convention == "axis":
        cols = u
    elif convention == "rotvec":
        cols = P.matrix_to_rotvec(R)
        cols = np.degrees(cols) if extra else cols
    elif convention.startswith("quat"):
        q = P.matrix_to_quat(R) * rng.choice([-1.0, 1.0], (len(u), 1))  # q and −q: one rotation
        cols = q if convention == "quat_wxyz" else q[:, [1, 2, 3, 0]]
    else:
        cols = (np.swapaxes(R, 1, 2) if extra else R).reshape(-1, 9)
    k = cols.shape[1]
    names = [f"o{j}" for j in range(k)]
    pos = rng.uniform(-0.05, 0.05, (len(u), 3))
    rows = [[i, 1e-6, 2e-6, 3e-6, *pos[i], *cols[i]] for i in range(len(u))]
    table = write_csv(tmp_path / "t.csv", ["i", "B0_x", "B0_y", "B0_z", "x", "y", "z", *names], rows)
    pose = {"position": ["x", "y", "z"], "unit": "m", "orientation": convention, "columns": names, **extra}
    if convention != "axis":
        pose["magnetic_axis"] = magnetic_axis
    mapping = tmp_path / "m.toml"
    mapping.write_text(toml_text({
        "table": {"layout": "wide"}, "field": {"pattern": "B{i}_{axis}", "unit": "T"},
        "sensors": {"positions": [[0.0, 0.0, 0.0]], "unit": "m"}, "pose": pose,
        "configs": {"by": "frame"}, "readings": {"period_s": 0.5},
        "magnet": {"shape": "dipole", "moment_Am2": 0.5}}))
    import_table(table, mapping, tmp_path / "o.h5")
    b = read_dataset(tmp_path / "o.h5")
    np.testing.assert_allclose(b.pose[:, 3:], u, atol=1e-12, rtol=0)
    assert same(b.pose[:, :3], pos)
    if convention == "axis":  # given axes are kept bit for bit
        assert same(b.pose[:, 3:], u)
    assert same(b.t[:, 0], np.arange(len(u)) * 0.5) and "0.5 s" in b.attrs["import_time"]


def test_a_quarter_turn_about_x_tilts_the_axis_to_minus_y(tmp_path):
    """Worked by hand: q = (x, y, z, w) = (sin 45°, 0, 0, cos 45°) is 90° about +x, taking
    the body's +z to (0, −sin 90°, cos 90°) = −y; with magnetic_axis = "-x" the same
    rotation leaves the axis at −x."""
    s = repr(math.sqrt(0.5))
    table = tmp_path / "q.csv"
    table.write_text(f"B0_x,B0_y,B0_z,x,y,z,qx,qy,qz,qw\n0,0,1e-6,0,0,0.1,{s},0,0,{s}\n")
    for axis, want in (("+z", [0.0, -1.0, 0.0]), ("-x", [-1.0, 0.0, 0.0])):
        mapping = tmp_path / "q.toml"
        mapping.write_text(toml_text({
            "table": {"layout": "wide"}, "field": {"pattern": "B{i}_{axis}", "unit": "T"},
            "sensors": {"positions": [[0.0, 0.0, 0.0]], "unit": "m"},
            "pose": {"position": ["x", "y", "z"], "unit": "m", "orientation": "quat_xyzw",
                     "columns": ["qx", "qy", "qz", "qw"], "magnetic_axis": axis},
            "configs": {"by": "frame"}, "readings": {"period_s": 1.0},
            "magnet": {"shape": "dipole", "moment_Am2": 0.1}}))
        import_table(table, mapping, tmp_path / "q.h5", overwrite=True)
        np.testing.assert_allclose(read_dataset(tmp_path / "q.h5").pose[0, 3:], want, atol=1e-15)


@pytest.mark.parametrize("unit,cells,want", [
    ("mT", ["0.0417", "1.05", "-0.0333"], ["4.17e-05", "0.00105", "-3.33e-05"]),
    ("uT", ["41.7", "1050", "-33.3"], ["4.17e-05", "0.00105", "-3.33e-05"]),
    ("µT", ["41.7", "1050", "-33.3"], ["4.17e-05", "0.00105", "-3.33e-05"]),
    ("G", ["0.417", "10.5", "-0.333"], ["4.17e-05", "0.00105", "-3.33e-05"]),
    ("nT", ["41700", "1.05e6", "-33300"], ["4.17e-05", "0.00105", "-3.33e-05"]),
    ("T", ["4.17e-05", "0.00105", "-3.33e-05"], ["4.17e-05", "0.00105", "-3.33e-05"]),
])
def test_field_and_length_units_convert_exactly(tmp_path, unit, cells, want):
    """12.2 mm is exactly float("0.0122") m and 1.05 mT exactly float("0.00105") T: the decimal
    point moves on the text, where a float division or multiplication would be an ulp off."""
    for x, k, want_ in ((1.05, 3, "0.00105"), (12.2, 3, "0.0122")):
        assert x / 10 ** k != float(want_) and x * 10.0 ** -k != float(want_)  # naive fails
    table = write_csv(tmp_path / "u.csv", ["B0_x", "B0_y", "B0_z", "x", "y", "z", "ux", "uy", "uz"],
                      [[*cells, "12.2", "-4.1", "80.7", 0, 0, 1]])
    mapping = tmp_path / "u.toml"
    mapping.write_text(toml_text({
        "table": {"layout": "wide"}, "field": {"pattern": "B{i}_{axis}", "unit": unit},
        "sensors": {"positions": [[1.1, 2.2, 0.0]], "unit": "mm"},
        "pose": {"position": ["x", "y", "z"], "unit": "mm", "orientation": "axis",
                 "columns": ["ux", "uy", "uz"]},
        "configs": {"by": "frame"}, "readings": {"period_s": 1.0},
        "magnet": {"shape": "cylinder", "unit": "cm", "outer_diameter": 1.1, "length": 0.3,
                   "moment_Am2": 0.1}}))
    import_table(table, mapping, tmp_path / "u.h5")
    b = read_dataset(tmp_path / "u.h5")
    assert b.B[0, 0, 0].tolist() == [float(w) for w in want]
    assert b.pose[0, :3].tolist() == [float("0.0122"), float("-0.0041"), float("0.0807")]
    assert b.array.positions[0].tolist() == [float("0.0011"), float("0.0022"), 0.0]
    assert (b.magnet.outer_diameter_m, b.magnet.length_m) == (float("0.011"), float("0.003"))


# ----------------------------------------------------------------------------- another lab


LAB_CSV = """\
# Lab X tracker export v2.1 -- units: positions mm, field mT, time ms
# quaternion order x y z w
frame;sensor;bx;by;bz;px;py;pz;qx;qy;qz;qw;bg;t_ms
0;1;0.0012;-0.0003;0.0450;;;;;;;;1;0
0;2;0.0010;0.0001;0.0448;;;;;;;;1;0
1;1;0.0417;-1.1;2.5;12.5;-3.2;80.0;0;0;0;1;0;100
1;2;0.0399;-1.05;2.4;12.5;-3.2;80.0;0;0;0;1;0;100
2;2;-0.3;0.2;0.9;0.0;10.0;95.5;0.70710678;0;0;0.70710678;0;200
2;1;-0.25;0.25;0.85;0.0;10.0;95.5;0.70710678;0;0;0.70710678;0;200
"""

LAB_MAPPING = {
    "table": {"layout": "long", "comment": "#"},
    "field": {"columns": ["bx", "by", "bz"], "unit": "mT"},
    "sensors": {"index": "sensor", "index_base": 1, "unit": "mm",
                "positions": [[-7.5, 0.0, 0.0], [7.5, 0.0, 0.0]]},
    "pose": {"position": ["px", "py", "pz"], "unit": "mm", "orientation": "quat_xyzw",
             "columns": ["qx", "qy", "qz", "qw"], "magnetic_axis": "+z"},
    "configs": {"by": "column", "column": "frame"},
    "background": {"column": "bg", "values": [1]},
    "readings": {"time": "t_ms", "time_unit": "ms"},
    "magnet": {"shape": "cylinder", "unit": "mm", "outer_diameter": 10.0, "length": 10.0,
               "remanence_T": 1.32},
    "attrs": {"array_id": "labx-2", "created": "2024-03-05T10:00:00Z"},
}


def test_another_labs_csv_imports_to_the_values_worked_by_hand(tmp_path):
    table = tmp_path / "labx.csv"
    table.write_text(LAB_CSV)
    mapping = tmp_path / "labx.toml"
    mapping.write_text(toml_text(LAB_MAPPING))
    s = import_table(table, mapping, tmp_path / "labx.h5")
    assert (s.C, s.S, s.N, s.K, s.background_samples, s.rows, s.frames) == (2, 1, 2, 1, 1, 6, 3)
    b = read_dataset(tmp_path / "labx.h5")
    assert b.attrs["source"] == "imported" and b.attrs["created"] == "2024-03-05T10:00:00Z"
    assert b.B[0, 0].tolist() == [[4.17e-05, -0.0011, 0.0025], [3.99e-05, -0.00105, 0.0024]]
    # rows of frame 2 come sensor 2 first: placed by the sensor column, not by row order
    assert b.B[1, 0].tolist() == [[-0.00025, 0.00025, 0.00085], [-0.0003, 0.0002, 0.0009]]
    assert b.background_B[0, 0].tolist() == [[1.2e-06, -3e-07, 4.5e-05], [1e-06, 1e-07, 4.48e-05]]
    assert b.pose[0].tolist() == [0.0125, -0.0032, 0.08, 0.0, 0.0, 1.0]
    assert b.pose[1, :3].tolist() == [0.0, 0.01, 0.0955]
    np.testing.assert_allclose(b.pose[1, 3:], [0.0, -1.0, 0.0], atol=1e-8)  # 90° about x
    assert b.t.tolist() == [[0.1], [0.2]] and b.background_t.tolist() == [[0.0]]
    assert b.array.positions.tolist() == [[-0.0075, 0.0, 0.0], [0.0075, 0.0, 0.0]]
    assert b.valid is None and b.array.rotations is None
    # the moment from remanence and volume: Br · π/4 d² h / µ0 = 1.32 · 0.625 A·m²
    assert b.magnet.nominal_moment_Am2 == pytest.approx(1.32 * math.pi / 4 * 0.01 ** 2 * 0.01 / MU0,
                                                        rel=1e-15)
    assert b.magnet.nominal_moment_Am2 == pytest.approx(0.825, rel=1e-12)


# ----------------------------------------------------------------------------- refusals


def _lab_with(tmp_path, mapping_edit=None, text_edit=None):
    m = json.loads(json.dumps(LAB_MAPPING))
    if mapping_edit:
        mapping_edit(m)
    text = text_edit(LAB_CSV) if text_edit else LAB_CSV
    (tmp_path / "labx.csv").write_text(text)
    (tmp_path / "labx.toml").write_text(toml_text(m))
    return tmp_path / "labx.csv", tmp_path / "labx.toml"


def _set(table, key, value):
    def edit(m):
        if value is None:
            del m[table][key]
        else:
            m[table][key] = value
    return edit


def _matrix_table(R2):
    """The lab table with rotation-matrix columns; configuration 2's matrix replaced."""
    def edit(text):
        lines = text.splitlines()
        out = []
        for line in lines:
            if line.startswith("frame;"):
                out.append(line + ";" + ";".join(f"r{i}" for i in range(9)))
            elif line.startswith("#") or line.startswith("0;"):
                out.append(line + ";" * 9 if line.startswith("0;") else line)
            else:
                R = np.eye(3) if line.startswith("1;") else R2
                out.append(line + ";" + ";".join(repr(float(x)) for x in R.reshape(-1)))
        return "\n".join(out) + "\n"
    return edit


def _matrix_mapping(m):
    m["pose"].update(orientation="matrix", columns=[f"r{i}" for i in range(9)])


REFUSALS = {
    "column not in the table": (ProcedureError, ["pose.columns", "'qw'"],
                                _set("pose", "columns", ["qx", "qy", "qz", "q_w"]), None),
    "quaternion not unit": (DatasetError, ["pose.unit_tol", "line 6"], None,
                            lambda t: t.replace("0;0;0;1;0;100", "0;0;0;0.9;0;100", 1)),
    "rotation matrix det -1": (DatasetError, ["pose.columns", "det"], _matrix_mapping,
                               _matrix_table(np.diag([1.0, 1.0, -1.0]))),
    "rotation matrix not orthonormal": (DatasetError, ["pose.unit_tol", "orthonormal"], _matrix_mapping,
                                        _matrix_table(np.diag([1.0, 1.01, 1.0]))),
    "frames of a configuration disagree": (DatasetError, ["pose.agree_tol_m", "line 7"], None,
                                           lambda t: t.replace("0.0399;-1.05;2.4;12.5", "0.0399;-1.05;2.4;14.5")),
    "sensor count mismatch": (DatasetError, ["sensors.index", "sensor count mismatch"], None,
                              lambda t: t.replace("2;1;-0.25", "2;3;-0.25")),
    "count disagrees with positions": (ProcedureError, ["sensors.positions", "sensor count mismatch"],
                                       _set("sensors", "count", 3), None),
    "duplicate sensor rows": (DatasetError, ["sensors.index", "duplicate sensor 1"], None,
                              lambda t: t.replace("1;2;0.0399", "1;1;0.0399")),
    "missing component": (ProcedureError, ["field.columns", "3 column names"],
                          _set("field", "columns", ["bx", "by"]), None),
    "left-handed sensor axes": (ProcedureError, ["sensors.axes", "left-handed"],
                                _set("sensors", "axes", ["x", "y", "-z"]), None),
    "magnetic_axis with an axis vector": (ProcedureError, ["pose.magnetic_axis"],
                                          lambda m: m["pose"].update(orientation="axis",
                                                                     columns=["qx", "qy", "qz"]), None),
    "not a body axis": (ProcedureError, ["pose.magnetic_axis", "'+w'"],
                        _set("pose", "magnetic_axis", "+w"), None),
    "unknown unit": (ProcedureError, ["field.unit", "'mTesla'"], _set("field", "unit", "mTesla"), None),
    "unknown key": (ProcedureError, ["pose.colums", "unknown key"], _set("pose", "colums", ["a"]), None),
    "time column and period": (ProcedureError, ["readings.period_s", "ambiguous"],
                               _set("readings", "period_s", 0.01), None),
    "configurations of unequal size": (DatasetError, ["configs.pad_short"], None,
                                       lambda t: t + "1;1;0.04;-1.1;2.5;12.5;-3.2;80.0;0;0;0;1;0;150\n"
                                                     "1;2;0.04;-1.1;2.5;12.5;-3.2;80.0;0;0;0;1;0;150\n"),
    "no sensor positions": (ProcedureError, ["sensors.positions"], _set("sensors", "positions", None), None),
    "dipole without moment": (ProcedureError, ["magnet.moment_Am2"],
                              lambda m: m.__setitem__("magnet", {"shape": "dipole"}), None),
    "not a number": (DatasetError, ["field.columns", "'0.04x'", "line 6"], None,
                     lambda t: t.replace("0.0417", "0.04x")),
    "extra: a pattern in the long layout": (ProcedureError, ["configs.extras.flag.pattern", "wide"],
                                            _set("configs", "extras", {"flag": {"per": "sensor",
                                                                                "pattern": "f{i}"}}), None),
    "extra: shape disagrees with its columns": (ProcedureError, ["configs.extras.q.shape", "2 column"],
                                                _set("configs", "extras", {"q": {"columns": ["qx", "qy"],
                                                                                 "shape": [3]}}), None),
    "extra: a name of the format": (ProcedureError, ["configs.extras.pose", "not a name"],
                                    _set("configs", "extras", {"pose": ["px"]}), None),
    "extra: rows of a configuration disagree": (DatasetError, ["configs.extras.gain", "disagree", "line 7"],
                                                _set("configs", "extras", {"gain": "bx"}), None),
    "extra: not an integer": (DatasetError, ["configs.extras.code", "'12.5'", "line 6"],
                              _set("configs", "extras", {"code": {"column": "px", "dtype": "int64"}}), None),
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_malformed_mappings_and_tables_are_refused_in_one_line(tmp_path, case):
    kind, words, mapping_edit, text_edit = REFUSALS[case]
    table, mapping = _lab_with(tmp_path, mapping_edit, text_edit)
    out = tmp_path / "never.h5"
    with pytest.raises(kind) as e:
        import_table(table, mapping, out)
    msg = str(e.value)
    assert "\n" not in msg and "Traceback" not in msg
    for w in words:
        assert w in msg, (w, msg)
    assert not out.exists() and not list(tmp_path.glob(".never.h5*"))  # nothing half-written


def test_the_unmodified_lab_table_is_accepted(tmp_path):
    """The refusals above are edits of a table that imports (so each fails for its edit)."""
    table, mapping = _lab_with(tmp_path)
    assert import_table(table, mapping, tmp_path / "ok.h5").C == 2


def test_a_labs_own_columns_import_as_extras_per_configuration_reading_and_sensor(tmp_path):
    """``[configs.extras]`` on the lab table: the quaternion (per configuration, the short
    list form), the time stamp in ms as an integer (per reading) and bx (per reading and
    sensor, by the sensor column, not the row order) come out with the values of the table."""
    extras = {"quat_xyzw": ["qx", "qy", "qz", "qw"],
              "t_ms": {"column": "t_ms", "per": "reading", "dtype": "int64"},
              "bx_mT": {"column": "bx", "per": "sensor"}}
    table, mapping = _lab_with(tmp_path, _set("configs", "extras", extras))
    import_table(table, mapping, tmp_path / "x.h5")
    b = read_dataset(tmp_path / "x.h5")
    assert b.extras["quat_xyzw"].tolist() == [[0.0, 0.0, 0.0, 1.0], [0.70710678, 0.0, 0.0, 0.70710678]]
    assert b.extras["t_ms"].dtype == np.int64 and b.extras["t_ms"].tolist() == [[100], [200]]
    assert b.extras["bx_mT"].shape == (2, 1, 2)  # C × S × N
    assert b.extras["bx_mT"][:, 0].tolist() == [[0.0417, 0.0399], [-0.25, -0.3]]


def test_mapping_is_tomlkit_text_whose_floats_read_back_exactly(runs, tmp_path):
    """The exporter writes the mapping through tomlkit: a comment on every table, and every
    float (17-digit positions, a subnormal, -0.0, a huge moment) reads back through tomllib as
    the same double; lists of numbers and nested extras tables too."""
    import tomllib

    _, paths = runs
    a = read_dataset(paths["rich"])
    rng = np.random.default_rng(9)
    pos = a.array.positions * (1 + rng.normal(0, 1e-9, a.array.positions.shape))  # 17 digits
    odd = {"subnormal": 5e-324, "neg_zero": -0.0, "third": 1 / 3, "huge": 1.7976931348623157e308,
           "gains": [0.1 + 0.2, 1e-300, -2.5e-7], "text": 'µT "quoted" \\ back'}
    ds = replace(a, array=replace(a.array, positions=pos, lsb_T=1 / 3e7), attrs=dict(a.attrs, **odd))
    src = tmp_path / "odd.h5"
    write_dataset(src, ds)
    for fmt in ("csv", "mat"):
        out = tmp_path / f"odd.{fmt}"
        export_dataset(src, out)
        text = mapping_path_for(out).read_text(encoding="utf-8")
        doc = tomllib.loads(text)
        got = doc["attrs"]
        for k, v in odd.items():
            assert got[k] == v and math.copysign(1, got[k]) == math.copysign(1, v) \
                if isinstance(v, float) else got[k] == v, k
        assert doc["sensors"]["lsb_T"] == 1 / 3e7
        assert doc["magnet"]["moment_Am2"] == a.magnet.nominal_moment_Am2
        if fmt == "csv":
            assert same(np.array(doc["sensors"]["positions"]), pos)
            assert same(np.array(doc["sensors"]["rotations"]).reshape(-1, 3, 3), a.array.rotations)
            assert doc["configs"]["extras"]["drift"] == {"per": "sensor", "columns": ["drift_0", "drift_1"],
                                                        "dtype": "float32", "shape": [2]}
        else:
            assert doc["configs"]["extras"]["sensor"] == {"variable": "extra_sensor", "dtype": "uint8",
                                                         "shape": []}
        for table in ("table", "field", "sensors", "pose", "readings", "attrs", "magnet"):
            head = text.index(f"\n[{table}]")
            assert text[:head].rstrip().rsplit("\n", 1)[-1].startswith("# "), table  # commented
        assert tomlkit.parse(text) == doc  # tomlkit reads its own text the same


def test_a_wide_table_missing_one_component_is_refused(tmp_path):
    table = write_csv(tmp_path / "w.csv", ["B0_x", "B0_y", "B0_z", "B1_x", "B1_y", "x", "y", "z",
                                           "ux", "uy", "uz"], [[0, 0, 0, 0, 0, 0, 0, 0.1, 0, 0, 1]])
    mapping = tmp_path / "w.toml"
    mapping.write_text(toml_text({
        "table": {"layout": "wide"}, "field": {"pattern": "B{i}_{axis}", "unit": "T"},
        "sensors": {"positions": [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]], "unit": "m"},
        "pose": {"position": ["x", "y", "z"], "unit": "m", "orientation": "axis",
                 "columns": ["ux", "uy", "uz"]},
        "configs": {"by": "frame"}, "readings": {"period_s": 1.0},
        "magnet": {"shape": "dipole", "moment_Am2": 0.1}}))
    with pytest.raises(ProcedureError, match=r"field\.pattern: missing component: no column 'B1_z'"):
        import_table(table, mapping, tmp_path / "w.h5")


def test_outputs_are_never_clobbered(runs, tmp_path):
    d, paths = runs
    out = tmp_path / "e.csv"
    export_dataset(paths["sim"], out)
    before = out.read_bytes()
    with pytest.raises(OutputError):
        export_dataset(paths["sim"], out)
    with pytest.raises(OutputError):  # the mapping it would write counts as well
        export_dataset(paths["sim"], tmp_path / "f.csv", mapping_path=mapping_path_for(out))
    assert out.read_bytes() == before and not (tmp_path / "f.csv").exists()
    h5 = tmp_path / "e.h5"
    import_table(out, mapping_path_for(out), h5)
    with pytest.raises(OutputError):
        import_table(out, mapping_path_for(out), h5)
    import_table(out, mapping_path_for(out), h5, overwrite=True)


# ----------------------------------------------------------------------------- single readings, surveys


def _patch_run(tmp_path: Path, rng, *, C=63, pitch=0.015):
    """A 4 × 4 patch run as an optical tracker records it: everything in the tracker's frame
    (mm, mT, quaternion xyzw), one reading per configuration, a flagged background capture
    of three frames, the sensor survey in its own table. Fields are the dipole field."""
    arr = SensorArray.grid(4, 4, pitch_m=pitch)
    u = rng.normal(size=(C, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pose = np.concatenate([np.c_[rng.uniform(-0.03, 0.03, (C, 2)), rng.uniform(0.04, 0.09, C)], u], axis=1)
    moment = 1.30 * math.pi / 4 * 0.01 ** 2 * 0.01 / MU0  # N42 Ø10 × 10 mm
    B = dipole_field(pose, arr.positions, moment)  # (C, 16, 3), array frame = sensor axes
    to_tracker = Transform(P.rotvec_to_matrix(np.array([0.4, -1.1, 0.7])), [0.31, -0.12, 1.45])
    body = to_tracker.R @ _bodies(u, "+z", rng)
    q = P.matrix_to_quat(body)[:, [1, 2, 3, 0]]
    mpos = to_tracker.apply(pose[:, :3]) * 1e3
    spos = to_tracker.apply(arr.positions) * 1e3
    header = ["cfg", "sensor", "bx_mT", "by_mT", "bz_mT", "mx_mm", "my_mm", "mz_mm",
              "qx", "qy", "qz", "qw", "bg", "t_ms"]
    rows = []
    for k in range(3):
        rows += [["", n + 1, *rng.normal(0, 5e-5, 3), "", "", "", "", "", "", "", 1, 10 * k + 1000]
                 for n in range(16)]
    for c in range(C):
        order = rng.permutation(16)  # rows of a frame in any order
        rows += [[c, n + 1, *(B[c, n] * 1e3), *mpos[c], *q[c], 0, 1100 + 40 * c] for n in order]
    table = write_csv(tmp_path / "run07.csv", header, rows)
    table.write_text("# tracker export\n" + table.read_text())
    perm = rng.permutation(16)
    write_csv(tmp_path / "run07_survey.csv", ["sensor", "sx", "sy", "sz"],
              [[n + 1, *spos[n]] for n in perm])
    return table, arr, pose, B, moment


def test_patch16_run_with_a_per_run_survey_imports_with_single_readings(tmp_path):
    """procedures/import/patch16-example.toml on a synthetic run: S = 1, the array frame built
    from the surveyed sensors recovers the patch and the poses, and the imported readings
    are the dipole field of the imported poses at the imported positions."""
    rng = np.random.default_rng(16)
    table, arr, pose, B, moment = _patch_run(tmp_path, rng)
    s = import_table(table, IMPORT_DIR / "patch16-example.toml", tmp_path / "run07.h5")
    assert (s.C, s.S, s.N, s.K, s.background_samples) == (63, 1, 16, 1, 48 // 16)
    assert s.survey == "sensor survey: one survey per sensor (no scatter measured)"
    b = read_dataset(tmp_path / "run07.h5")
    assert b.survey_count.tolist() == [1] * 16 and b.survey_rms_m.tolist() == [0.0] * 16
    assert b.array.labels == tuple(str(i) for i in range(1, 17))  # index_base = 1
    np.testing.assert_allclose(b.array.positions, arr.positions, atol=1e-12)
    np.testing.assert_allclose(b.pose[:, :3], pose[:, :3], atol=1e-12)
    np.testing.assert_allclose(b.pose[:, 3:], pose[:, 3:], atol=1e-7)  # quaternions to 17 digits
    np.testing.assert_allclose(b.B[:, 0], B, rtol=1e-12, atol=1e-20)
    assert b.magnet.nominal_moment_Am2 == pytest.approx(moment, rel=1e-15)
    model = dipole_field(b.pose, b.array.positions, b.magnet.nominal_moment_Am2)
    np.testing.assert_allclose(model, b.B[:, 0], rtol=1e-6, atol=1e-15)
    assert b.t[0, 0] == pytest.approx(0.1) and b.background_t[0].tolist() == [0.0, 0.01, 0.02]
    assert b.pose_std is None and b.array.grid_shape == (4, 4)
    # another survey of the same run (the patch re-surveyed wider): its positions are used
    wider = tmp_path / "wider_survey.csv"
    spos = (arr.positions * (0.017 / 0.015))
    to_tracker = Transform(P.rotvec_to_matrix(np.array([0.4, -1.1, 0.7])), [0.31, -0.12, 1.45])
    write_csv(wider, ["sensor", "sx", "sy", "sz"],
              [[n + 1, *(to_tracker.apply(spos[n]) * 1e3)] for n in range(16)])
    import_table(table, IMPORT_DIR / "patch16-example.toml", tmp_path / "w.h5", survey_path=wider)
    w = read_dataset(tmp_path / "w.h5")
    np.testing.assert_allclose(w.array.positions, SensorArray.grid(4, 4, pitch_m=0.017).positions, atol=1e-12)
    # the frame it was built with is recorded: the table's survey (mm, tracker) → the array frame
    built = Transform.from_matrix(w.attrs["import_frame_matrix"])
    np.testing.assert_allclose(built.apply(to_tracker.apply(spos)), w.array.positions, atol=1e-12)


def test_survey_columns_in_a_long_table_give_exact_positions(tmp_path):
    """One reading per configuration, the survey repeated on every row (given frame): S = 1,
    positions exactly the surveyed millimetres in metres."""
    header = ["c", "s", "bx", "by", "bz", "px", "py", "pz", "ux", "uy", "uz", "sx", "sy", "sz"]
    survey_mm = [["-12.3", "4.1", "0.7"], ["12.3", "-4.1", "0.2"], ["0.0", "9.9", "-0.3"]]
    rows = [[c, s, 1e-6 * c, 2e-6, 3e-6, 0.0, 0.0, 0.07 + 0.01 * c, 0, 0, 1, *survey_mm[s]]
            for c in range(5) for s in range(3)]
    table = write_csv(tmp_path / "s.csv", header, rows)
    mapping = tmp_path / "s.toml"
    mapping.write_text(toml_text({
        "table": {"layout": "long"}, "field": {"columns": ["bx", "by", "bz"], "unit": "T"},
        "sensors": {"index": "s", "unit": "mm", "survey": {"position": ["sx", "sy", "sz"]}},
        "pose": {"position": ["px", "py", "pz"], "unit": "m", "orientation": "axis",
                 "columns": ["ux", "uy", "uz"]},
        "configs": {"by": "column", "column": "c"}, "readings": {"period_s": 2.0},
        "magnet": {"shape": "sphere", "unit": "mm", "outer_diameter": 5.0, "grade": "N52"}}))
    s = import_table(table, mapping, tmp_path / "s.h5")
    b = read_dataset(tmp_path / "s.h5")
    assert (s.C, s.S, s.N) == (5, 1, 3) and b.B.shape == (5, 1, 3, 3)
    assert b.array.positions.tolist() == [[float(x + "e-3") for x in r] for r in survey_mm]
    assert b.t[:, 0].tolist() == [0.0, 2.0, 4.0, 6.0, 8.0]
    # a survey that moves during the run is refused (1.3 mm: 1.04 mm from the mean of the 5)
    rows[7][-3] = "-11.0"
    write_csv(table, header, rows)
    with pytest.raises(DatasetError, match=r"sensors\.survey\.tol_m"):
        import_table(table, mapping, tmp_path / "moved.h5")


# ----------------------------------------------------------------------------- grouping


def test_wide_example_mapping_groups_frames_and_averages_poses(tmp_path):
    """procedures/import/wide-csv.toml: 20 frames per configuration with a jittering tracker
    give one configuration each, the mean pose and its scatter; the board's chips are
    mounted (x, −y, −z)."""
    rng = np.random.default_rng(3)
    u = np.array([[0.0, 0.6, 0.8], [0.0, 0.0, 1.0]])
    R = _bodies(u, "+z", rng)
    rows = []
    for c in range(2):
        for k in range(20):
            jitter = rng.normal(0, 0.05, 3)  # mm
            rv = np.degrees(P.matrix_to_rotvec(P.rotvec_to_matrix(rng.normal(0, 2e-3, 3)) @ R[c]))
            rows.append([c * 20 + k, *rng.normal(0, 30, 48), *(np.array([5.0, -5.0, 70.0]) + jitter), *rv])
    head = ["frame_no"] + [f"s{i}{a}" for i in range(16) for a in "xyz"] + ["px", "py", "pz", "rx", "ry", "rz"]
    table = write_csv(tmp_path / "lab.csv", head, rows, delimiter=";")
    table.write_text("# 2 configurations, 20 frames each\n" + table.read_text())
    s = import_table(table, IMPORT_DIR / "wide-csv.toml", tmp_path / "lab.h5")
    b = read_dataset(tmp_path / "lab.h5")
    assert (s.C, s.S, s.N) == (2, 20, 16)
    np.testing.assert_allclose(b.pose[:, :3], [[0.005, -0.005, 0.07]] * 2, atol=5e-5)
    np.testing.assert_allclose(b.pose[:, 3:], u, atol=5e-3)
    assert b.pose_std is not None and np.all((b.pose_std[:, :3] > 1e-5) & (b.pose_std[:, :3] < 1e-4))
    assert same(b.array.rotation_stack, np.broadcast_to(np.diag([1.0, -1.0, -1.0]), (16, 3, 3)))
    np.testing.assert_allclose(b.array.positions[1] - b.array.positions[0], [0, 0.0125, 0], atol=1e-15)
    assert b.t[1, 0] == pytest.approx(0.2) and any("mean pose" in n for n in s.notes)


def test_short_configurations_are_padded_as_invalid_when_asked(tmp_path):
    extras = {"t_ms": {"column": "t_ms", "per": "reading", "dtype": "int64"},
              "bz_mT": {"column": "bz", "per": "sensor"}}
    table, mapping = _lab_with(tmp_path, lambda m: m["configs"].update(pad_short=True, extras=extras),
                               lambda t: t + "1;1;0.04;-1.1;2.5;12.5;-3.2;80.0;0;0;0;1;0;150\n"
                                             "1;2;0.04;-1.1;2.5;12.5;-3.2;80.0;0;0;0;1;0;150\n")
    s = import_table(table, mapping, tmp_path / "p.h5")
    b = read_dataset(tmp_path / "p.h5")
    assert (s.C, s.S) == (2, 2) and b.valid.tolist() == [[True, True], [True, False]]
    assert np.isnan(b.B[1, 1]).all() and b.B[0, 1, 0, 0] == 4e-05
    # the padded reading's own values: 0 for an integer, NaN for a float
    assert b.extras["t_ms"].tolist() == [[100, 150], [200, 0]]
    assert b.extras["bz_mT"][0].tolist() == [[2.5, 2.4], [2.5, 2.5]]
    assert b.extras["bz_mT"][1, 0].tolist() == [0.85, 0.9] and np.isnan(b.extras["bz_mT"][1, 1]).all()


def test_matlab_struct_table_with_background_and_oriented_survey_tables(tmp_path):
    """A MATLAB colleague's long table: a struct `rec` of column vectors plus an R × 3 matrix
    `pos` (its columns `pos(:,1)` ...), frames named by a frame column, 2 frames per
    configuration; the background in a CSV of its own, captures of 2 frames; a survey table
    with each sensor's orientation as a rotation matrix. Read as v5 and as v7.3."""
    from scipy.io import savemat

    rng = np.random.default_rng(5)
    N, C, S = 3, 2, 2
    F = C * S
    frame = np.repeat(np.arange(F), N) + 100
    sensor = np.tile(np.arange(N), F)
    B_uT = rng.normal(0, 50, (F * N, 3)).round(3)
    pos_mm = np.repeat([[0.0, 0.0, 60.0], [10.0, -5.0, 70.0]], S * N, axis=0)
    rec = {"frame": frame[:, None].astype(float), "sensor": sensor[:, None].astype(float),
           "bx": B_uT[:, :1], "by": B_uT[:, 1:2], "bz": B_uT[:, 2:], "valid": (frame != 101)[:, None],
           "ux": np.zeros((F * N, 1)), "uy": np.zeros((F * N, 1)), "uz": np.ones((F * N, 1))}
    table = tmp_path / "colleague.mat"
    savemat(table, {"rec": rec, "pos": pos_mm})
    write_csv(tmp_path / "colleague-bg.csv", ["frame", "sensor", "bx", "by", "bz"],
              [[k, n, 1.5, -2.5, 40.0 + k] for k in range(4) for n in range(N)])
    R = P.rotvec_to_matrix(rng.normal(0, 0.5, (N, 3)))
    write_csv(tmp_path / "colleague-survey.csv", ["id", "x", "y", "z", *[f"r{i}" for i in range(9)]],
              [[n, 10.0 * n, 0.0, 0.0, *R[n].reshape(-1)] for n in range(N)])
    mapping = tmp_path / "colleague.toml"
    mapping.write_text(toml_text({
        "table": {"layout": "long", "struct": "rec", "frame": "frame"},
        "field": {"columns": ["bx", "by", "bz"], "unit": "uT"},
        "sensors": {"index": "sensor", "unit": "mm",
                    "survey": {"table": "{stem}-survey.csv", "index": "id", "position": ["x", "y", "z"],
                               "orientation": "matrix", "columns": [f"r{i}" for i in range(9)]}},
        "pose": {"position": ["pos(:,1)", "pos(:,2)", "pos(:,3)"], "unit": "mm", "orientation": "axis",
                 "columns": ["ux", "uy", "uz"]},
        "configs": {"by": "every", "frames": S,
                    "extras": {"ok": {"column": "valid", "per": "sensor", "dtype": "bool"},
                               "frame_no": {"column": "frame", "per": "reading", "dtype": "int16"},
                               "z_mm": "pos(:,3)"}},
        "background": {"table": "{stem}-bg.csv", "capture": "every", "frames": 2},
        "readings": {"period_s": 0.25, "valid": "valid"},
        "magnet": {"shape": "stack", "unit": "mm", "outer_diameter": 3.0, "length": 1.0, "count": 4,
                   "grade": "N45"}}))
    v73 = tmp_path / "colleague73.mat"
    write_v73(v73, table)
    for path in (table, v73):
        if path == v73:
            for side in ("bg", "survey"):
                (tmp_path / f"colleague73-{side}.csv").write_bytes((tmp_path / f"colleague-{side}.csv").read_bytes())
        s = import_table(path, mapping, tmp_path / (path.stem + ".h5"))
        b = read_dataset(tmp_path / (path.stem + ".h5"))
        assert (s.C, s.S, s.N, s.K, s.background_samples) == (C, S, N, 2, 2)
        assert b.B[0, 1, 2].tolist() == [float(repr(x) + "e-6") for x in B_uT[1 * N + 2].tolist()]
        assert b.valid.tolist() == [[True, False], [True, True]]  # frame 101 flagged invalid
        assert b.pose[:, :3].tolist() == [[0.0, 0.0, 0.06], [0.01, -0.005, 0.07]]
        assert b.background_B[1, 0, 0].tolist() == [1.5e-06, -2.5e-06, 4.2e-05]
        assert b.t.tolist() == [[0.0, 0.25], [0.5, 0.75]] and b.background_t[1].tolist() == [0.5, 0.75]
        assert same(b.array.rotations, R) and b.array.positions[:, 0].tolist() == [0.0, 0.01, 0.02]
        assert b.magnet.count == 4 and b.magnet.length_m == 0.001
        # extras from MATLAB columns: logical per row, a frame id as int16, a matrix column
        assert b.extras["ok"].dtype == bool and b.extras["ok"].tolist() == [
            [[True] * N, [False] * N], [[True] * N, [True] * N]]
        assert b.extras["frame_no"].dtype == np.int16 and b.extras["frame_no"].tolist() == [[100, 101], [102, 103]]
        assert b.extras["z_mm"].tolist() == [60.0, 70.0]


# ----------------------------------------------------------------------------- the commands


def test_calib_export_then_import_round_trips_and_refuses_existing_outputs(runs, tmp_path):
    from typer.testing import CliRunner

    from calib.cli import app

    runner = CliRunner()
    _, paths = runs
    out = tmp_path / "run.mat"
    r = runner.invoke(app, ["export", str(paths["rich"]), "--out", str(out), "--format", "mat"])
    assert r.exit_code == 0, r.output
    assert "read back with --mapping" in r.output
    back = tmp_path / "back.h5"
    r = runner.invoke(app, ["import", str(out), "--mapping", str(mapping_path_for(out)),
                            "--out", str(back)])
    assert r.exit_code == 0, r.output
    assert_same_dataset(read_dataset(paths["rich"]), read_dataset(back), extras=True)
    stamp = back.stat().st_mtime_ns
    r = runner.invoke(app, ["import", str(out), "--mapping", str(mapping_path_for(out)),
                            "--out", str(back)])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "file exists; pass --overwrite" in lines[0]
    assert back.stat().st_mtime_ns == stamp
    r = runner.invoke(app, ["import", str(out), "--mapping", str(tmp_path / "nope.toml"),
                            "--out", str(tmp_path / "n.h5")])
    assert r.exit_code == 2 and "nope.toml: no such file" in r.output
    assert not (tmp_path / "n.h5").exists()


def _newcomer_cases(d: Path, h5: Path) -> dict:
    """(argv, words in the one line, files set up beforehand) for `calib export` / `calib import`
    used the wrong way; ``d`` holds a good export (good.csv and its mapping)."""
    good_csv, good_map = d / "good.csv", mapping_path_for(d / "good.csv")
    no_format = d / "no-format.toml"
    no_format.write_text(good_map.read_text().replace('format = "csv"\n', ""))
    return {
        "export: the table exists": (["export", str(h5), "--out", str(d / "t.csv")],
                                     ["t.csv", "file exists; pass --overwrite"], {"t.csv": "keep me\n"}),
        "export: its mapping exists": (["export", str(h5), "--out", str(d / "m.csv")],
                                       ["m.csv.mapping.toml", "file exists"], {"m.csv.mapping.toml": "x = 1\n"}),
        "export: a name that says no format": (["export", str(h5), "--out", str(d / "x.xlsx")],
                                               ["cannot tell the format", "--format"], {}),
        "export: name and --format disagree": (["export", str(h5), "--out", str(d / "x.mat"), "--format", "csv"],
                                               ["x.mat", "--format mat"], {}),
        "export: not a dataset": (["export", str(good_csv), "--out", str(d / "x.csv")],
                                  ["good.csv", "not an HDF5 file"], {}),
        "import: mapping not TOML": (["import", str(good_csv), "--mapping", str(d / "bad.toml"), "--out",
                                      str(d / "o.h5")], ["bad.toml", "not valid TOML"],
                                     {"bad.toml": "[table\nlayout = long\n"}),
        "import: mapping with a typo": (["import", str(good_csv), "--mapping", str(d / "typo.toml"), "--out",
                                         str(d / "o.h5")], ["typo.toml", "table.layuot"],
                                        {"typo.toml": good_map.read_text().replace("layout =", "layuot =", 1)}),
        "import: a binary file named .csv": (["import", str(d / "bin.csv"), "--mapping", str(good_map), "--out",
                                              str(d / "o.h5")], ["bin.csv", "not a UTF-8 text table"],
                                             {"bin.csv": b"PK\x03\x04\xff\xfe\x00garbage"}),
        "import: a spreadsheet": (["import", str(d / "run.xlsx"), "--mapping", str(no_format), "--out",
                                   str(d / "o.h5")], ["run.xlsx", "cannot tell the format", "table.format"],
                                  {"run.xlsx": b"PK\x03\x04\x14\x00"}),
        "import: not a MATLAB file": (["import", str(d / "fake.mat"), "--mapping", str(good_map), "--out",
                                       str(d / "o.h5")], ["fake.mat"], {"fake.mat": "just text\n"}),
        "import: no such table": (["import", str(d / "missing.csv"), "--mapping", str(good_map), "--out",
                                   str(d / "o.h5")], ["missing.csv", "no such file"], {}),
        "import: the output exists": (["import", str(good_csv), "--mapping", str(good_map), "--out",
                                       str(d / "o.h5")], ["o.h5", "file exists; pass --overwrite"],
                                      {"o.h5": "not yours to replace\n"}),
    }


NEWCOMER_CASES = ["export: the table exists", "export: its mapping exists",
                  "export: a name that says no format", "export: name and --format disagree",
                  "export: not a dataset", "import: mapping not TOML", "import: mapping with a typo",
                  "import: a binary file named .csv", "import: a spreadsheet", "import: not a MATLAB file",
                  "import: no such table", "import: the output exists"]


@pytest.mark.parametrize("case", NEWCOMER_CASES)
def test_cli_misuse_ends_in_one_line_and_writes_nothing(runs, tmp_path, case):
    """Each wrong use of `calib export` / `calib import` exits 2 with one `error:` line that
    names the file and the fix, and leaves the folder as it was: nothing half-written (no
    temporary files either), nothing overwritten."""
    from typer.testing import CliRunner

    from calib.cli import app

    _, paths = runs
    export_dataset(paths["sim"], tmp_path / "good.csv")
    argv, words, setup = _newcomer_cases(tmp_path, paths["sim"])[case]
    for name, content in setup.items():
        (tmp_path / name).write_bytes(content if isinstance(content, bytes) else content.encode())
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    r = CliRunner().invoke(app, argv)
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.output, r.output
    for w in words:
        assert w in lines[0], (w, lines[0])
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before


def test_datasets_that_are_not_per_configuration_are_named_in_the_notes(runs, tmp_path):
    """A /configs dataset without a row per configuration (a lookup table of 7 values) cannot
    be a column: both exports say so and the rest still round-trips; a hand mapping may name
    an exported variable in the short form (dtype and shape as stored)."""
    _, paths = runs
    a = read_dataset(paths["rich"])
    src = tmp_path / "lut.h5"
    write_dataset(src, replace(a, extras=dict(a.extras, lut=np.arange(7.0))))
    for fmt in ("csv", "mat"):
        out = tmp_path / f"lut.{fmt}"
        s = export_dataset(src, out)
        assert [n for n in s.notes if "lut" in n] == [
            "/configs/lut not exported (not a numeric per-configuration array"
            + (")" if fmt == "csv" else " with a MATLAB-legal name)")]
        import_table(out, mapping_path_for(out), tmp_path / f"lut-{fmt}.h5")
        b = read_dataset(tmp_path / f"lut-{fmt}.h5")
        assert "lut" not in b.extras and set(b.extras) == set(a.extras)
    doc = tomlkit.parse(mapping_path_for(tmp_path / "lut.mat").read_text())
    doc["configs"]["extras"] = {"ovl": "extra_overflow"}
    (tmp_path / "short.toml").write_text(tomlkit.dumps(doc))
    import_table(tmp_path / "lut.mat", tmp_path / "short.toml", tmp_path / "short.h5")
    b = read_dataset(tmp_path / "short.h5")
    assert list(b.extras) == ["ovl"] and same(b.extras["ovl"], a.extras["overflow"])


def test_calib_export_refuses_a_layout_for_a_mat_file(runs, tmp_path):
    from typer.testing import CliRunner

    from calib.cli import app

    _, paths = runs
    out = tmp_path / "run.mat"
    r = CliRunner().invoke(app, ["export", str(paths["sim"]), "--out", str(out), "--layout", "wide"])
    assert r.exit_code == 2 and "--layout: applies to CSV exports only" in r.output
    assert list(tmp_path.iterdir()) == []
    r = CliRunner().invoke(app, ["export", str(paths["sim"]), "--out", str(tmp_path / "w.csv"),
                                 "--layout", "wide"])
    assert r.exit_code == 0, r.output
