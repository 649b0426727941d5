"""Tests for the pirnet-calib/1 reader, validator and writers (calib.data: dataset, validate, writer)."""

from __future__ import annotations

import os
import warnings
from dataclasses import replace

import h5py
import numpy as np
import pytest
from helpers import random_poses

from calib.data.dataset import Dataset, DatasetError, IncompleteDataWarning, read_dataset, validate_file
from calib.data.frames import prepare_frames
from calib.data.schema import CONFIG, LAYOUT, SCHEMA, entry, sizes_of
from calib.data.writer import DatasetWriter, write_dataset
from pirnet.geometry import MagnetSpec, SensorArray

S = 4  # samples per configuration
ROWS, COLS = 2, 3
N = ROWS * COLS


def _rotations() -> np.ndarray:
    rot = np.broadcast_to(np.eye(3), (N, 3, 3)).copy()
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    rot[1] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]  # sensor 1 turned 90° about z
    rot[4] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # sensor 4 flipped
    return rot


def make_array() -> SensorArray:
    base = SensorArray.grid(ROWS, COLS, pitch_m=0.03)
    return SensorArray(positions=base.positions, rotations=_rotations(), grid_shape=(ROWS, COLS),
                       sensor_model="QMC5883L", full_scale_T=8e-4, lsb_T=8.3e-8,
                       labels=tuple(f"s{i + 1}" for i in range(N)))


MAGNET = MagnetSpec.paper_ring()
SURVEY = (np.linspace(1e-5, 6e-5, N), np.arange(N, dtype=np.int64) + 3)  # rms (m), count per sensor


WORKSPACE = {"xy": (-0.02, 0.02), "z": (0.06, 0.10)}  # poses only stored and read back


def config_data(i: int) -> dict:
    rng = np.random.default_rng(100 + i)
    return dict(
        pose=random_poses(rng, 1, **WORKSPACE)[0],
        B=rng.normal(scale=1e-5, size=(S, N, 3)),
        t=10.0 * i + np.arange(S) * 0.01,
        valid=rng.random(S) > 0.2,
        pose_std=rng.uniform(0, 1e-4, 6),
        temperature=25 + rng.normal(size=S),
        tcp=rng.normal(size=6),
        coil_A=np.float64(0.1 * i),
        pattern=np.arange(3, dtype=np.int32) + i,
    )


def open_writer(path, **kw) -> DatasetWriter:
    kw.setdefault("optional", {"valid", "pose_std", "temperature", "tcp"})
    kw.setdefault("survey", SURVEY)
    w = DatasetWriter(path, array=make_array(), magnet=MAGNET, n_samples=S, source="sim",
                      attrs={"magnet_id": "ring-07", "array_id": "A5", "note": "test"}, **kw)
    if not kw.get("resume"):
        w.add_config_dataset("coil_A", (), np.float64)
        w.add_config_dataset("pattern", (3,), np.int32)
    return w


def append(w: DatasetWriter, i: int) -> int:
    return w.append(**config_data(i))


def write_run(path, n: int = 3, *, background: bool = True, stream: bool = True) -> None:
    with open_writer(path) as w:
        if background:
            w.write_background(np.full((5, N, 3), 1e-6), np.arange(5) * 0.1)
        for i in range(n):
            assert append(w, i) == i
        if background:
            w.write_background(np.full((5, N, 3), 3e-6), 100 + np.arange(5) * 0.1)
        if stream:
            rng = np.random.default_rng(7)
            poses = random_poses(rng, 4, **WORKSPACE)
            w.write_stream(rng.normal(size=(10, N, 3)) * 1e-5, np.arange(10) * 0.01,
                           pose=poses, pose_t=np.arange(4) * 0.025)
        w.set_attr("bench", "bench-2")


def assert_configs(ds: Dataset, n: int) -> None:
    assert ds.n_configs == n
    for i in range(n):
        c = config_data(i)
        np.testing.assert_array_equal(ds.pose[i], c["pose"])
        np.testing.assert_array_equal(ds.B[i], c["B"].astype(np.float32))
        np.testing.assert_array_equal(ds.t[i], c["t"])
        np.testing.assert_array_equal(ds.valid[i], c["valid"])
        np.testing.assert_array_equal(ds.pose_std[i], c["pose_std"])
        np.testing.assert_array_equal(ds.temperature[i], c["temperature"])
        np.testing.assert_array_equal(ds.tcp[i], c["tcp"])
        assert ds.extras["coil_A"][i] == c["coil_A"]
        np.testing.assert_array_equal(ds.extras["pattern"][i], c["pattern"])


@pytest.fixture
def run_file(tmp_path):
    path = tmp_path / "run.h5"
    write_run(path)
    return path


# ---------------------------------------------------------------------------------------
# round trip
# ---------------------------------------------------------------------------------------


def test_round_trip_preserves_everything(run_file, tmp_path):
    ds = read_dataset(run_file)
    assert validate_file(run_file) == []
    assert ds.path == str(run_file)
    assert ds.attrs["schema"] == SCHEMA and ds.attrs["source"] == "sim"
    assert ds.attrs["created"].endswith("Z")
    assert ds.attrs["magnet_id"] == "ring-07" and ds.attrs["bench"] == "bench-2"
    assert ds.attrs["note"] == "test" and "n_complete" not in ds.attrs
    arr = make_array()
    np.testing.assert_array_equal(ds.array.positions, arr.positions)
    np.testing.assert_allclose(ds.array.rotations, _rotations(), atol=0)
    assert ds.array.grid_shape == (ROWS, COLS)
    assert ds.array.labels == tuple(f"s{i + 1}" for i in range(N)) and ds.array.label(2) == "s3"
    assert ds.survey_rms_m.tolist() == SURVEY[0].tolist() and ds.survey_count.dtype == np.int64
    assert ds.survey_count.tolist() == SURVEY[1].tolist()
    assert (ds.array.sensor_model, ds.array.full_scale_T, ds.array.lsb_T) == ("QMC5883L", 8e-4, 8.3e-8)
    assert ds.magnet.shape == "ring" and ds.magnet.grade == "N45"
    assert (ds.magnet.outer_diameter_m, ds.magnet.inner_diameter_m, ds.magnet.length_m) == (0.010, 0.005, 0.010)
    assert ds.magnet.moment_Am2 == pytest.approx(MAGNET.nominal_moment_Am2, rel=1e-12)
    assert (ds.n_configs, ds.n_samples, ds.n_sensors) == (3, S, N)
    assert ds.B.dtype == np.float32 and ds.pose.dtype == np.float64 and ds.valid.dtype == bool
    assert_configs(ds, 3)
    assert ds.background_B.shape == (2, 5, N, 3)
    np.testing.assert_allclose(ds.background_B[1], 3e-6, rtol=1e-6)
    np.testing.assert_array_equal(ds.background_t[1], 100 + np.arange(5) * 0.1)
    np.testing.assert_allclose(ds.background_mean(), np.full((N, 3), 2e-6), rtol=1e-6)
    assert set(ds.stream) == {"B", "t", "pose", "pose_t"}
    assert ds.stream["B"].shape == (10, N, 3) and ds.stream["pose"].shape == (4, 6)

    # whole-dataset write of what was read gives the same content back
    copy = tmp_path / "copy.h5"
    write_dataset(copy, ds)
    ds2 = read_dataset(copy)
    for key in ("pose", "B", "t", "valid", "pose_std", "temperature", "tcp", "background_B",
                "background_t"):
        np.testing.assert_array_equal(getattr(ds2, key), getattr(ds, key))
    for key in ds.stream:
        np.testing.assert_array_equal(ds2.stream[key], ds.stream[key])
    assert ds2.extras.keys() == ds.extras.keys()
    np.testing.assert_array_equal(ds2.extras["pattern"], ds.extras["pattern"])
    assert ds2.attrs == ds.attrs
    np.testing.assert_array_equal(ds2.array.rotations, ds.array.rotations)
    assert ds2.magnet == ds.magnet
    with h5py.File(copy) as f:  # one configuration per chunk, resizable along C
        assert f["configs/B"].chunks == (1, S, N, 3) and f["configs/B"].maxshape[0] is None


def test_written_file_follows_the_declared_layout(run_file):
    """Every dataset the writer puts in a file (but the project's own extras) is a line of
    LAYOUT, with its number of dimensions, its sizes and a type the reader accepts."""
    sizes = {"C": 3, "S": S, "N": N, "K": 2, "F": 10, "G": 4}
    seen = set()

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and name not in ("configs/coil_A", "configs/pattern"):
            e = entry("/" + name)  # StopIteration: a dataset the table does not declare
            seen.add(e.path)
            here = dict(sizes, S=5) if e.group == "background" else sizes  # captures of 5
            assert obj.shape == sizes_of(e.shape, **here) and obj.dtype.kind in e.kinds, name

    with h5py.File(run_file) as f:
        f.visititems(visit)
    declared = {e.path for e in LAYOUT if e.kind == "dataset"}
    assert seen == declared  # write_run records every optional dataset: all of them are there
    assert {e.name for e in CONFIG} == {"pose", "B", "t", "valid", "pose_std", "temperature", "tcp"}


def test_take_slices_every_per_configuration_dataset(run_file):
    ds = read_dataset(run_file)
    sub = ds.take([2, 0])
    for e in CONFIG:
        np.testing.assert_array_equal(getattr(sub, e.name), getattr(ds, e.name)[[2, 0]])
    np.testing.assert_array_equal(sub.extras["pattern"], ds.extras["pattern"][[2, 0]])
    assert sub.background_B is ds.background_B and sub.stream is ds.stream
    assert sub.attrs["configs_taken"] == [2, 0] and "configs_taken" not in ds.attrs
    with pytest.raises(IndexError):
        ds.take([3])


def test_written_files_get_the_usual_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    write_run(tmp_path / "run.h5", 1)
    write_dataset(tmp_path / "copy.h5", read_dataset(tmp_path / "run.h5"))
    for name in ("run.h5", "copy.h5"):  # not the 0600 of a private temp file
        assert os.stat(tmp_path / name).st_mode & 0o777 == 0o666 & ~umask


def test_minimal_file_identity_rotations_no_optionals(tmp_path):
    path = tmp_path / "min.h5"
    with DatasetWriter(path, array=SensorArray.grid(2, 2), magnet=MAGNET, n_samples=2,
                       source="bench", dtype=np.float64) as w:
        w.append([0, 0, 0.05, 0, 0, 1], np.zeros((2, 4, 3)), [0.0, 0.1])
    ds = read_dataset(path)
    assert ds.array.rotations is None and ds.valid is None and ds.background_B is None
    assert ds.stream is None and ds.extras == {} and ds.B.dtype == np.float64
    assert ds.background_mean() is None
    assert ds.valid_mask().all() and ds.valid_mask().shape == (1, 2)


def test_writer_creates_atomically_and_refuses_overwrite(tmp_path):
    path = tmp_path / "run.h5"
    write_run(path, 1)
    assert sorted(os.listdir(tmp_path)) == ["run.h5"]  # no temp file left behind
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        open_writer(path)
    assert read_dataset(path).n_configs == 1  # untouched
    with open_writer(path, overwrite=True) as w:
        assert w.n_written == 0
    assert read_dataset(path).n_configs == 0
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        write_dataset(path, read_dataset(path))


def test_writer_refuses_what_the_reader_would_refuse(tmp_path):
    with open_writer(tmp_path / "w.h5") as w:
        c = config_data(0)
        c["pose"] = np.array([0, 0, 0.05, 0, 0, 1.01])
        with pytest.raises(DatasetError, match="/configs/pose"):
            w.append(**c)
        c = config_data(0)
        c["B"][0, 0, 0] = np.nan
        c["valid"][0] = True
        with pytest.raises(DatasetError, match="/configs/B"):
            w.append(**c)
        c["valid"][0] = False  # the same NaN marked invalid is fine
        assert w.append(**c) == 0
        assert w.n_written == 1
    ds = read_dataset(tmp_path / "w.h5")
    assert np.isnan(ds.B[0, 0, 0, 0]) and not ds.valid[0, 0]


# ---------------------------------------------------------------------------------------
# malformed files
# ---------------------------------------------------------------------------------------


def _resize(f, key, n):
    f[key].resize(n, axis=0)


def _replace(f, key, data):
    del f[key]
    f.create_dataset(key, data=data)


def _nan_unmarked(f):
    f["configs/valid"][...] = True
    B = f["configs/B"][...]
    B[1, 2, 0, 0] = np.nan
    f["configs/B"][...] = B


MALFORMED = {
    "no schema": (lambda f: f.attrs.__delitem__("schema"), "/@schema", "missing"),
    "unknown major": (lambda f: f.attrs.__setitem__("schema", "pirnet-calib/2"), "/@schema",
                      "major version 2"),
    "pose too long": (lambda f: (f.attrs.__delitem__("n_complete"), _resize(f, "configs/pose", 4)),
                      "/configs/pose", "4 rows but /configs/B has 3 configurations"),
    "pose too short": (lambda f: _resize(f, "configs/pose", 2), "/configs/pose", "2 rows"),
    "t shape": (lambda f: _replace(f, "configs/t", np.zeros((3, S + 1))), "/configs/t",
                f"expected (3, {S})"),
    "nan unmarked": (_nan_unmarked, "/configs/B", "configuration 1, sample 2"),
    "non-unit axis": (lambda f: f["configs/pose"].__setitem__((0, slice(3, 6)), [1.0, 1.0, 0.0]),
                      "/configs/pose", "axis of row 0"),
    "stream axis": (lambda f: f["stream/pose"].__setitem__((2, slice(3, 6)), [0.0, 0.0, 0.5]),
                    "/stream/pose", "axis of row 2"),
    "grid_shape": (lambda f: f["array"].attrs.__setitem__("grid_shape", [3, 3]), "/array@grid_shape",
                   f"N = {N}"),
    "no moment": (lambda f: f["magnet"].attrs.__delitem__("moment_Am2"), "/magnet@moment_Am2",
                  "missing"),
    "bad magnet shape": (lambda f: f["magnet"].attrs.__setitem__("shape", "donut"), "/magnet@shape",
                         "donut"),
    "ring without length": (lambda f: f["magnet"].attrs.__delitem__("length_m"), "/magnet@length_m",
                            "missing"),
    "rotations shape": (lambda f: _replace(f, "array/rotations", np.zeros((N, 3, 2))),
                        "/array/rotations", "expected"),
    "B is a group": (lambda f: (f.__delitem__("configs/B"), f.create_group("configs/B")),
                     "/configs/B", "is a group"),
    "B is text": (lambda f: _replace(f, "configs/B", np.array([b"x"] * 3)), "/configs/B", "dtype"),
    "positions NaN": (lambda f: f["array/positions"].__setitem__((0, 0), np.nan), "/array/positions",
                      "non-finite"),
    "labels short": (lambda f: _replace(f, "array/labels", np.array([b"a", b"b"])), "/array/labels",
                     f"expected N = {N}"),
    "labels twice": (lambda f: _replace(f, "array/labels", np.array([b"a"] * N)), "/array/labels",
                     "'a' names more than one sensor"),
    "labels numbers": (lambda f: _replace(f, "array/labels", np.arange(N)), "/array/labels", "not text"),
    "background t": (lambda f: _replace(f, "background/t", np.zeros((2, 3))), "/background/t",
                     "expected"),
    "survey without count": (lambda f: f.__delitem__("array/survey_count"), "/array/survey_count",
                             "go together"),
    "survey short": (lambda f: _replace(f, "array/survey_rms_m", np.zeros(N - 1)),
                     "/array/survey_rms_m", f"expected N = {N}"),
    "survey negative": (lambda f: f["array/survey_rms_m"].__setitem__(2, -1e-6), "/array/survey_rms_m",
                        ">= 0"),
    "survey NaN": (lambda f: f["array/survey_rms_m"].__setitem__(0, np.nan), "/array/survey_rms_m",
                   "finite"),
    "survey count 0": (lambda f: f["array/survey_count"].__setitem__(1, 0), "/array/survey_count",
                       ">= 1"),
    "survey count float": (lambda f: _replace(f, "array/survey_count", np.ones(N)),
                           "/array/survey_count", "not integer"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_file_is_refused_with_one_line_naming_the_path(run_file, case):
    mutate, where, what = MALFORMED[case]
    with h5py.File(run_file, "r+") as f:
        mutate(f)
    with pytest.raises(DatasetError) as exc:
        read_dataset(run_file)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{run_file}: {where}: "), msg
    assert what in msg, msg
    problems = validate_file(run_file)
    assert problems and any(p.startswith(f"{run_file}: {where}: ") for p in problems)


def test_nan_marked_invalid_is_accepted(run_file):
    with h5py.File(run_file, "r+") as f:
        _nan_unmarked(f)
        f["configs/valid"][1, 2] = False
    ds = read_dataset(run_file)
    assert np.isnan(ds.B[1, 2, 0, 0])
    fr = prepare_frames(ds)
    assert np.isfinite(fr.B).all() and fr.valid.all()
    assert (fr.count[1] == ds.valid[1].sum()).all()


def test_minor_version_is_accepted(run_file):
    with h5py.File(run_file, "r+") as f:
        f.attrs["schema"] = "pirnet-calib/1.3"
    assert read_dataset(run_file).n_configs == 3


def test_not_hdf5_and_missing_file(tmp_path):
    txt = tmp_path / "notes.h5"
    txt.write_text("not hdf5\n")
    with pytest.raises(DatasetError, match=r"^.*notes\.h5: not an HDF5 file$"):
        read_dataset(txt)
    missing = tmp_path / "nope.h5"
    with pytest.raises(DatasetError) as exc:
        read_dataset(missing)
    assert str(exc.value) == f"{missing}: no such file"
    assert validate_file(missing) == [f"{missing}: no such file"]


def test_validate_file_lists_every_problem(run_file):
    with h5py.File(run_file, "r+") as f:
        del f.attrs["schema"]
        del f["magnet"].attrs["moment_Am2"]
        f["array"].attrs["grid_shape"] = [5, 5]
    problems = validate_file(run_file)
    wheres = [p.split(": ")[1] for p in problems]
    assert wheres == ["/@schema", "/array@grid_shape", "/magnet@moment_Am2"]


# ---------------------------------------------------------------------------------------
# crash and resume
# ---------------------------------------------------------------------------------------


def _crash_mid_append(path, *, all_resized: bool) -> None:
    """What an interrupted 4th append leaves: rows resized/written, n_complete not updated."""
    with h5py.File(path, "r+") as f:
        assert f.attrs["n_complete"] == 3
        g = f["configs"]
        keys = list(g) if all_resized else ["pose", "B"]
        for key in keys:
            g[key].resize(4, axis=0)
        g["B"][3, :2] = 1.0  # garbage half-written burst


@pytest.mark.parametrize("all_resized", [True, False])
def test_crash_then_read_and_resume(tmp_path, all_resized):
    path = tmp_path / "run.h5"
    write_run(path, 3, background=False, stream=False)
    _crash_mid_append(path, all_resized=all_resized)

    with pytest.warns(IncompleteDataWarning, match="1 incomplete configuration"):
        ds = read_dataset(path)
    assert_configs(ds, 3)

    with pytest.warns(IncompleteDataWarning, match="discarded"):
        open_writer(path, resume=True).close()  # resume truncates the partial rows
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_configs(read_dataset(path), 3)
    with h5py.File(path) as f:
        assert all(f["configs"][k].shape[0] == 3 for k in f["configs"])

    with open_writer(path, resume=True) as w:
        assert w.n_written == 3
        assert append(w, 3) == 3
        assert append(w, 4) == 4
        assert w.n_written == 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # complete file: no warning any more
        ds = read_dataset(path)
    assert_configs(ds, 5)
    with h5py.File(path) as f:
        assert f.attrs["n_complete"] == 5
        assert all(f["configs"][k].shape[0] == 5 for k in f["configs"])


def test_resume_missing_file_creates_it(tmp_path):
    path = tmp_path / "fresh.h5"
    with open_writer(path, resume=True) as w:
        w.add_config_dataset("coil_A", (), np.float64)
        w.add_config_dataset("pattern", (3,), np.int32)
        append(w, 0)
    assert_configs(read_dataset(path), 1)


def test_crash_during_background_capture_is_ignored(tmp_path):
    path = tmp_path / "run.h5"
    write_run(path, 1, stream=False)
    with h5py.File(path, "r+") as f:
        f["background/B"].resize(3, axis=0)  # third capture begun, t not resized
    with pytest.warns(IncompleteDataWarning, match="/background"):
        ds = read_dataset(path)
    assert ds.background_B.shape[0] == 2
    with pytest.warns(IncompleteDataWarning):
        w = open_writer(path, resume=True)
    with w:
        w.write_background(np.zeros((5, N, 3)), np.arange(5.0))
    ds = read_dataset(path)
    assert ds.background_B.shape[0] == 3 and ds.background_t.shape[0] == 3


def test_file_without_n_complete_is_read_in_full(run_file):
    with h5py.File(run_file, "r+") as f:
        del f.attrs["n_complete"]
        del f["background"].attrs["n_complete"]
    ds = read_dataset(run_file)
    assert ds.n_configs == 3 and ds.background_B.shape[0] == 2


def test_resume_refuses_mismatched_array_magnet_or_samples(run_file):
    other = SensorArray.grid(ROWS, COLS, pitch_m=0.03)  # same positions, no rotations
    with pytest.raises(DatasetError, match=r"/array: .*rotations"):
        DatasetWriter(run_file, array=other, magnet=MAGNET, n_samples=S, source="sim", resume=True)
    shifted = SensorArray(positions=make_array().positions + [0.001, 0, 0], rotations=_rotations(),
                          grid_shape=(ROWS, COLS), sensor_model="QMC5883L", full_scale_T=8e-4,
                          lsb_T=8.3e-8)
    with pytest.raises(DatasetError, match=r"/array: .*positions"):
        DatasetWriter(run_file, array=shifted, magnet=MAGNET, n_samples=S, source="sim", resume=True)
    with pytest.raises(DatasetError, match="/magnet: "):
        DatasetWriter(run_file, array=make_array(), magnet=MagnetSpec.paper_capsule(), n_samples=S,
                      source="sim", resume=True)
    with pytest.raises(DatasetError, match="/configs/B: .*samples"):
        DatasetWriter(run_file, array=make_array(), magnet=MAGNET, n_samples=S + 1, source="sim",
                      resume=True)
    with pytest.raises(DatasetError, match="/array/survey_rms_m: does not match the sensor survey"):
        DatasetWriter(run_file, array=make_array(), magnet=MAGNET, n_samples=S, source="sim",
                      resume=True, survey=(SURVEY[0] * 2, SURVEY[1]))
    assert read_dataset(run_file).n_configs == 3  # the file is left as it was


def test_calib_validate_prints_the_survey_scatter(run_file):
    """The RMS over every survey (each sensor's RMS weighted by its count), and the sensor of
    the largest, named by its label."""
    from typer.testing import CliRunner

    from calib.cli import app

    r = CliRunner().invoke(app, ["validate", str(run_file)])
    rms, n = SURVEY
    total = np.sqrt(np.sum(n * rms ** 2) / np.sum(n)) * 1e3
    assert r.exit_code == 0 and r.output.splitlines()[-1] == (
        f"sensor survey: 3 to 8 surveys per sensor, scatter RMS {total:.3f} mm (max 0.060 mm, sensor s6)")


def test_writers_refuse_a_survey_scatter_the_format_does_not_allow(tmp_path):
    """Both writers check /array/survey_rms_m and survey_count before anything lands."""
    write_run(tmp_path / "run.h5", 1, stream=False)
    ds = read_dataset(tmp_path / "run.h5")
    for survey, what in (((SURVEY[0], None), "go together"), ((SURVEY[0][:2], SURVEY[1]), "shape"),
                         ((-SURVEY[0], SURVEY[1]), ">= 0"), ((SURVEY[0], SURVEY[1] * 0), ">= 1"),
                         ((SURVEY[0], SURVEY[1] + 0.5), "integers")):
        with pytest.raises(DatasetError, match=what):
            write_dataset(tmp_path / "w.h5", replace(ds, survey_rms_m=survey[0], survey_count=survey[1]))
        with pytest.raises(DatasetError, match=what):
            open_writer(tmp_path / "d.h5", survey=survey)
        assert not (tmp_path / "w.h5").exists() and not (tmp_path / "d.h5").exists()


def test_the_cli_prints_a_warning_as_one_line(tmp_path):
    """Localizing a partial file says so in one line, without Python's source-line echo."""
    from typer.testing import CliRunner

    from calib.cli import app

    path = tmp_path / "run.h5"
    write_run(path, 3, background=False, stream=False)
    _crash_mid_append(path, all_resized=True)
    r = CliRunner().invoke(app, ["localize", str(path)])
    lines = [ln for ln in r.output.splitlines() if "incomplete configuration" in ln]
    assert lines and all(ln.startswith("warning: ") for ln in lines), r.output
    assert "warnings.warn" not in r.output and "DatasetWriter(" not in r.output
