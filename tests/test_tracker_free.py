"""A simulated run records the pose a noise-free tracker would give (/configs/tracker_free_pose),
so a position error splits into the tracker's and the method's; no method reads it."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.loader import PROCEDURES_DIR
from calib.config.plan import load_plan
from calib.data.dataset import read_dataset
from calib.data.frames import TRACKER_FREE_POSE
from calib.localize import localize
from calib.sim.simulate import simulate_dataset
from pirnet.metrics import position_error

BENCH = PROCEDURES_DIR / "bench" / "sim-patch16.toml"
PLAN = PROCEDURES_DIR / "plans" / "patch-63.toml"


@pytest.fixture(scope="module")
def patch_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("free") / "run.h5"
    simulate_dataset(str(out), load_bench(BENCH), load_plan(PLAN))
    return out


def test_the_tracker_free_pose_differs_from_the_recorded_one_by_the_tracker_noise(patch_run):
    ds = read_dataset(patch_run)
    free = np.asarray(ds.extras[TRACKER_FREE_POSE])
    assert free.shape == ds.pose.shape
    np.testing.assert_allclose(np.linalg.norm(free[:, 3:], axis=1), 1.0, atol=1e-12)
    d = ds.pose[:, :3] - free[:, :3]
    sigma = load_bench(BENCH).sim.tracker_noise_m / np.sqrt(2)  # two tracker samples averaged
    assert np.std(d) == pytest.approx(sigma, rel=0.15)
    assert abs(np.mean(d)) < 4 * sigma / np.sqrt(d.size)


def test_localize_splits_the_error_and_no_method_uses_the_truth(patch_run):
    ds = read_dataset(patch_run)
    loc = localize(ds)
    s = loc.summary()
    free = np.asarray(ds.extras[TRACKER_FREE_POSE])[loc.frames.config_index]
    assert s["pos_err_tracker_free_mm"]["mean"] == pytest.approx(
        float(np.mean(position_error(loc.pose, free))) * 1e3, rel=1e-12)
    assert s["tracker_pos_err_mm"]["mean"] == pytest.approx(
        float(np.mean(position_error(ds.pose, free))) * 1e3, rel=1e-12)
    # the estimate does not move when the truth is taken away
    ds.extras.pop(TRACKER_FREE_POSE)
    bare = localize(ds)
    np.testing.assert_array_equal(bare.pose, loc.pose)
    assert "pos_err_tracker_free_mm" not in bare.summary()


def test_the_cli_prints_both_errors(patch_run):
    r = CliRunner().invoke(app, ["localize", str(patch_run), "--json", "-"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output[r.output.index("{"):])
    assert doc["pos_err_tracker_free_mm"]["mean"] < doc["pos_err_mm"]["mean"]
    r = CliRunner().invoke(app, ["localize", str(patch_run)])
    assert "vs the noise-free tracker (mm)" in r.output and "the tracker's own error (mm)" in r.output

