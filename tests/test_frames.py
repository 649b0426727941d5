"""calib.data.frames: the one preparation of readings that localize, diagnose, finetune and
pretrain share — the validity rule, background subtraction, the pooled within-burst σ and
the burst means with their counts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib.data.dataset import Dataset, DatasetError, read_dataset
from calib.data.frames import SATURATION_MARGIN, prepare_frames, prepare_readings
from calib.data.writer import write_dataset
from calib.diagnosis.data import prepare as diagnosis_prepare
from calib.learning.tuning import prepare as finetune_prepare
from pirnet.dipole import dipole_field
from pirnet.geometry import MagnetSpec, SensorArray

U = 2.0**-30  # T: every reading is a whole multiple, so sums and means below are exact
FS = 8e-4  # ±8 G
ARRAY = SensorArray.grid(3, 3, 0.03, sensor_model="QMC5883L", full_scale_T=FS, lsb_T=8.3e-8)
MAGNET = MagnetSpec.paper_ring()
C, S, N = 4, 7, 9
K = 4  # the hand-chosen sensor; configuration 1 holds one bad reading of every kind
SIGMA_COUNTS = 300  # noise of one reading, in units of U (≈ 0.28 µT)


def _poses() -> np.ndarray:
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-0.02, 0.02, C), rng.uniform(-0.02, 0.02, C), np.full(C, 0.1)])
    u = rng.normal(size=(C, 3))
    return np.concatenate([p, u / np.linalg.norm(u, axis=1, keepdims=True)], axis=1)


def _dataset() -> tuple[Dataset, np.ndarray]:
    """A run with a background capture and, at sensor K of configuration 1: a clipped axis
    (sample 0), an OVL-flagged reading (1), an invalid sample holding an outlier (2) and an
    invalid sample holding NaN (3). Returns the dataset and the background (N, 3)."""
    rng = np.random.default_rng(7)
    pose = _poses()
    clean = dipole_field(pose, ARRAY.positions, MAGNET.nominal_moment_Am2)  # (C, N, 3)
    bg = np.round(rng.normal(scale=4e-5, size=(N, 3)) / U) * U
    noise = rng.integers(-SIGMA_COUNTS, SIGMA_COUNTS + 1, size=(C, S, N, 3)) * U
    B = np.round((clean + bg)[:, None] / U) * U + noise
    assert np.abs(B).max() < 0.5 * FS  # the only readings near full scale are the ones made so
    valid = np.ones((C, S), dtype=bool)
    overflow = np.zeros((C, S, N), dtype=bool)
    B[1, 0, K, 2] = FS  # clipped on one axis: that axis only is left out
    B[1, 1, K] += 5e-5  # garbage the firmware flags: all three axes are left out
    overflow[1, 1, K] = True
    valid[1, 2] = False
    B[1, 2] += 1e-4  # an outlier in an invalid sample
    valid[1, 3] = False
    B[1, 3] = np.nan  # a dropout, marked invalid as the format requires
    B[1, 4:, K, 2] = B[1, 4, K, 2] + np.array([0, 1, 2]) * U  # three readings with an exact mean
    t = np.arange(C)[:, None] * 10.0 + np.arange(S)[None] * 0.01
    bgB = np.broadcast_to(bg, (2, 8, N, 3)).copy()
    ds = Dataset(path=None, attrs={"source": "sim"}, array=ARRAY, magnet=MAGNET, pose=pose, B=B,
                 t=t, valid=valid, background_B=bgB, background_t=np.zeros((2, 8)),
                 extras={"overflow": overflow})
    return ds, bg


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("frames") / "run.h5"
    ds, bg = _dataset()
    write_dataset(str(path), ds)
    return str(path), ds, bg


def three_commands(ds: Dataset) -> dict:
    """Burst means, masks and counts as localize, diagnose and finetune see them."""
    fr = prepare_frames(ds)
    dg = diagnosis_prepare(ds)
    ft = finetune_prepare(ds)
    return {"localize": (fr.B, fr.valid, fr.count),
            "diagnose": (dg.B, dg.w > 0, dg.count),
            "finetune": (ft.Bm, ft.valid_m, ft.valid.sum(axis=1))}


def assert_same_frames(ds: Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    got = three_commands(ds)
    B, valid, count = got["localize"]
    for name, (Bx, vx, cx) in got.items():
        assert Bx.tobytes() == B.tobytes(), f"{name}: other burst means"
        np.testing.assert_array_equal(vx, valid, err_msg=f"{name}: other mask")
        np.testing.assert_array_equal(cx, count, err_msg=f"{name}: other counts")
    # the single readings and the noise of the burst means agree as well
    per, ft = prepare_frames(ds, per_sample=True), finetune_prepare(ds)
    assert per.B.tobytes() == ft.B.reshape(-1, N, 3).tobytes()
    np.testing.assert_array_equal(per.valid, ft.valid.reshape(-1, N, 3))
    assert prepare_frames(ds).noise_T.tobytes() == ft.noise_m.tobytes()
    return B, valid, count


def test_localize_diagnose_and_finetune_get_the_same_frames_from_one_file(run_file):
    path, _, bg = run_file
    ds = read_dataset(path)
    assert ds.extras["overflow"].any() and not ds.valid.all() and np.isnan(ds.B).any()
    B, valid, count = assert_same_frames(ds)

    b = ds.B[1, :, K].astype(np.float64)  # (S, 3) as stored
    # axis 0: sample 0 (only its axis 2 is clipped), 4, 5, 6; the flagged sample 1 and the
    # invalid samples 2 (outlier) and 3 (NaN) are left out
    assert count[1, K].tolist() == [4, 4, 3]
    assert B[1, K, 0] == ((b[0, 0] - bg[K, 0]) + (b[4, 0] - bg[K, 0]) + (b[5, 0] - bg[K, 0])
                          + (b[6, 0] - bg[K, 0])) / 4
    assert B[1, K, 1] == np.mean(b[[0, 4, 5, 6], 1] - bg[K, 1])
    # axis 2: the clipped sample 0 is left out too; the three that remain are w, w+U, w+2U
    assert B[1, K, 2] == b[4, 2] - bg[K, 2] + U
    # another sensor of that configuration loses only the two invalid samples
    assert count[1, 0].tolist() == [5, 5, 5]
    assert (B[1, 0] == np.sum(ds.B[1, [0, 1, 4, 5, 6], 0] - bg[0], axis=0) / 5).all()
    assert (count[[0, 2, 3]] == S).all() and valid.all()
    notes = " ".join(prepare_readings(ds).notes)
    assert "2 sensor readings at full scale or flagged as overflowed were left out" in notes
    assert "background subtracted: mean of 2 capture(s)" in notes


def test_a_non_finite_reading_in_a_valid_sample_is_left_out_by_every_command():
    # the file format refuses this; a dataset built in memory (an importer) may still hold it
    ds, bg = _dataset()
    B = ds.B.copy()
    B[2, 5, K, 1] = np.nan
    B[3, 0, 0, 0] = np.inf
    ds = dataclasses.replace(ds, B=B)
    Bm, valid, count = assert_same_frames(ds)
    assert count[2, K].tolist() == [S, S - 1, S] and count[3, 0].tolist() == [S - 1, S, S]
    keep = [s for s in range(S) if s != 5]
    assert Bm[2, K, 1] == np.sum(B[2, keep, K, 1] - bg[K, 1]) / (S - 1)
    assert np.isfinite(Bm).all() and valid.all()
    assert "2 non-finite sensor readings in samples marked valid were left out" in " ".join(
        prepare_readings(ds).notes)


def test_the_within_burst_sigma_is_that_of_the_valid_readings_only():
    ds, _ = _dataset()
    r = prepare_readings(ds)
    # uniform integer noise on [−300, 300] U: σ = U·√((601² − 1) / 12)
    true = U * np.sqrt((601**2 - 1) / 12)
    assert r.sigma_T.shape == (N, 3)
    assert np.sqrt(np.mean(r.sigma_T**2)) == pytest.approx(true, rel=0.1)
    # the clipped axis (≈ 700 µT off) and the flagged reading (50 µT off) would dominate
    # sensor K's scatter if they were counted: pooled from the kept readings only, with
    # n − 1 degrees of freedom per burst
    b = ds.B[:, :, K, 2]
    kept = [b[0], b[1, [4, 5, 6]], b[2], b[3]]
    dof = np.array([k.size - 1 for k in kept])
    var = np.array([np.var(k, ddof=1) for k in kept])
    assert r.sigma_T[K, 2] == pytest.approx(np.sqrt((dof * var).sum() / dof.sum()), rel=1e-12)
    assert r.sigma_T[K].max() < 2 * true
    # the σ of each burst mean is σ/√(readings behind it)
    np.testing.assert_allclose(r.noise_mean_T[1, K], r.sigma_T[K] / np.sqrt([4, 4, 3]), rtol=1e-15)


def test_one_reading_per_configuration_leaves_the_noise_unmeasured():
    ds, _ = _dataset()
    one = dataclasses.replace(ds, B=ds.B[:, 4:5], t=ds.t[:, 4:5], valid=ds.valid[:, 4:5],
                              extras={"overflow": ds.extras["overflow"][:, 4:5]})
    fr = prepare_frames(one)
    assert prepare_readings(one).sigma_T is None and fr.noise_T is None
    assert any("noise not measured" in n for n in fr.notes)
    assert not diagnosis_prepare(one).noise_measured


def test_saturation_is_at_the_margin_of_full_scale():
    ds, _ = _dataset()
    B = ds.B.copy()
    B[0, 0, 0] = [SATURATION_MARGIN * FS, -SATURATION_MARGIN * FS * (1 - 1e-6), 0.0]
    v = prepare_readings(dataclasses.replace(ds, B=B)).valid
    assert v[0, 0, 0].tolist() == [False, True, True]


def test_an_overflow_flag_of_the_wrong_shape_is_refused():
    ds, _ = _dataset()
    bad = dataclasses.replace(ds, extras={"overflow": np.zeros((C, S), bool)})
    with pytest.raises(DatasetError, match=r"/configs/overflow: has shape \(4, 7\)"):
        prepare_readings(bad)


def test_burst_means_exclude_invalid_samples():
    rng = np.random.default_rng(0)
    B = rng.normal(size=(3, 5, 2, 3))
    valid = np.ones((3, 5), dtype=bool)
    valid[0, [1, 3]] = False
    B[0, 1] = 1e3  # outlier excluded
    B[0, 3] = np.nan  # NaN excluded
    valid[2] = False  # no valid sample at all
    ds = Dataset(path=None, attrs={}, array=SensorArray.grid(1, 2), magnet=MAGNET,
                 pose=np.zeros((3, 6)), B=B, t=np.zeros((3, 5)), valid=valid)
    fr = prepare_frames(ds)
    assert fr.B.shape == (3, 2, 3)
    np.testing.assert_allclose(fr.B[0], B[0, [0, 2, 4]].mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(fr.B[1], B[1].mean(axis=0), rtol=1e-14)
    assert fr.count[0].tolist() == [[3] * 3] * 2 and (fr.count[1] == 5).all()
    assert (fr.count[2] == 0).all() and not fr.valid[2].any() and fr.valid[:2].all()
