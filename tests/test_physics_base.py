"""PIRNet on the diagnosed physics: subsets of a run, bench configs that extend another, the
physics as the model's base, re-registered labels, and the commands that tie them together."""

import json

import numpy as np
import pytest
import torch
from helpers import random_poses
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.loader import ProcedureError, load_toml_extending
from calib.config.plan import Plan, grid_plan_poses
from calib.data.dataset import read_dataset
from calib.data.frames import prepare_frames
from calib.data.subsets import Subset
from calib.learning.checkpoint import load_checkpoint
from calib.learning.evaluation import evaluate_pirnet
from calib.learning.tuning import FINETUNE_DEFAULTS, finetune, mean_rows, pirnet_model, prepare
from calib.sim.simulate import simulate_dataset
from calib.studies.few_shot import UNMODELLED_BENCH
from pirnet.augmented import Physics
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import NetConfig, PIRNet
from pirnet.pirnet_model import Checkpoint, PIRNetModel
from pirnet.scaling import Scaling
from pirnet.training import TrainConfig, fit_pirnet

runner = CliRunner()
ARRAY = SensorArray.grid(5, 5, 0.04)
MAGNET = MagnetSpec.paper_ring()
SMALL = dict(channels=16, stem_channels=8, blocks=1, mlp_hidden=16, kernel_channels=False)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


WORKSPACE = {"xy": (-0.06, 0.06), "z": (0.07, 0.12)}  # the run's plan box


def a_physics(seed=3) -> Physics:
    rng = np.random.default_rng(seed)
    return Physics(ARRAY, MAGNET, {"sensor_gain": rng.normal(scale=0.03, size=75),
                                   "sensor_misalignment": rng.normal(scale=0.02, size=75),
                                   "moment_scale": np.array([0.02])})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("physbase")
    p = grid_plan_poses((-0.06, 0.06, 3), (-0.06, 0.06, 3), (0.07, 0.12, 2), 2, (30, 150), 5)
    path = d / "run.h5"
    simulate_dataset(str(path), load_bench(), Plan("small-36", p, samples_per_config=6, background_samples=6),
                     seed=11)
    return d, path


# ----------------------------------------------------------------------------- Dataset.take


def test_take_slices_every_per_configuration_array_and_keeps_the_background(run):
    _, path = run
    ds = read_dataset(str(path))
    idx = [5, 0, 7]
    sub = ds.take(idx)
    assert sub.n_configs == 3 and sub.n_samples == ds.n_samples
    np.testing.assert_array_equal(sub.pose, ds.pose[idx])
    np.testing.assert_array_equal(sub.B, ds.B[idx])
    np.testing.assert_array_equal(sub.extras["body_quat_wxyz"], ds.extras["body_quat_wxyz"][idx])
    sub_fr, fr = prepare_frames(sub), prepare_frames(ds)
    np.testing.assert_array_equal(sub_fr.B, fr.B[idx])
    np.testing.assert_array_equal(sub_fr.count, fr.count[idx])
    assert sub.attrs["configs_taken"] == idx and "configs_taken" not in ds.attrs
    assert sub.background_B is ds.background_B and sub.array is ds.array
    with pytest.raises(IndexError):
        ds.take([ds.n_configs])


# ----------------------------------------------------------------------------- bench configs


def test_a_bench_config_extends_another(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text('[a]\nx = 1\ny = [1, 2]\n[a.b]\nz = "base"\nw = 2\n')
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\n[a]\ny = [3]\n[a.b]\nz = "child"\n')
    t = load_toml_extending(child)
    assert t.data == {"a": {"x": 1, "y": [3], "b": {"z": "child", "w": 2}}} and t.file == str(child)
    base.write_text('extends = "child.toml"\n')
    with pytest.raises(ProcedureError, match="extends itself"):
        load_toml_extending(child)


def test_the_unmodelled_bench_is_the_default_bench_plus_one_effect():
    default, um = load_bench(), load_bench(UNMODELLED_BENCH)
    assert set(um.sim.effects.enabled) - set(default.sim.effects.enabled) == {"cross_axis_nonlinearity"}
    assert um.sim.seed == default.sim.seed and um.name == "sim-unmodelled"
    assert um.sim.effects["sensor_gain"] == default.sim.effects["sensor_gain"]
    np.testing.assert_array_equal(um.array.positions, default.array.positions)


# ----------------------------------------------------------------------------- the model


def test_an_untrained_pirnet_on_a_physics_base_is_that_physics():
    phys = a_physics()
    torch.manual_seed(0)
    m = PIRNetModel(ARRAY, MAGNET.nominal_moment_Am2, PIRNet(NetConfig(**SMALL)), Scaling(), base=phys)
    P = random_poses(0, 6, **WORKSPACE)
    B, J = m.field_and_jacobian(P)
    Bp, Jp = phys.field_and_jacobian(P)
    np.testing.assert_allclose(B, Bp, rtol=0, atol=1e-15)
    np.testing.assert_allclose(J, Jp, rtol=0, atol=1e-12)


def test_jacobian_on_a_physics_base_matches_finite_differences():
    torch.manual_seed(1)
    net = PIRNet(NetConfig(**{**SMALL, "zero_head": False}))
    m = PIRNetModel(ARRAY, MAGNET.nominal_moment_Am2, net, Scaling(), base=a_physics())
    P = random_poses(5, 3, **WORKSPACE)
    B, J = m.field_and_jacobian(P)
    assert np.abs(B - a_physics().field(P)).max() > 1e-7  # the residual is not zero
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-6
        fd = (m.field(P + d) - m.field(P - d)) / 2e-6
        np.testing.assert_allclose(J[..., k], fd, rtol=1e-4, atol=1e-9)


def test_prepare_on_physics_targets_the_remainder_and_re_registers_the_poses(run):
    _, path = run
    ds = read_dataset(str(path))
    tilt = Physics(ds.array, ds.magnet, {"magnetization_tilt": np.array([0.05, -0.02]),
                                         "sensor_gain": np.full(75, 0.01)})
    prep = prepare(ds, tilt)
    assert prep.notes and "magnetization_tilt" in prep.notes[0]
    moved = np.degrees(np.arccos(np.clip(np.sum(prep.pose[:, 3:] * ds.pose[:, 3:], 1), -1, 1)))
    # the body orientation and the recorded axis are averaged separately over the burst
    np.testing.assert_allclose(moved, np.degrees(np.arctan(np.hypot(0.05, 0.02))), atol=0.05)
    np.testing.assert_allclose(prep.B_base, tilt.for_localization().field(prep.pose), rtol=1e-12)
    # the network's target is B_real − B_physics, in its own scaled units
    rows = mean_rows(prep, range(4), Scaling(), torch.float64)
    plain = mean_rows(prepare(ds), range(4), Scaling(), torch.float64)
    assert not torch.allclose(rows.target, plain.target)
    ev = evaluate_pirnet(None, prep)
    assert "dipole" in ev and ev["field_rms_uT_before"] != evaluate_pirnet(None, prepare(ds), loop=False)[
        "field_rms_uT_before"]


# ----------------------------------------------------------------------------- training


def test_training_that_cannot_improve_returns_the_starting_weights():
    torch.manual_seed(0)
    net = PIRNet(NetConfig(**SMALL))  # zero head: ΔB ≡ 0, exactly right for the validation set
    start = {k: v.clone() for k, v in net.state_dict().items()}
    from pirnet.training import field_set

    P = random_poses(2, 32, **WORKSPACE)
    from pirnet.dipole import dipole_field

    Bs = dipole_field(P, ARRAY.positions, MAGNET.nominal_moment_Am2)
    noisy = Bs * (1 + np.random.default_rng(0).normal(scale=0.05, size=Bs.shape))  # noise to fit
    train = field_set(Scaling(), P[:24], Bs[:24], noisy[:24], np.ones_like(Bs[:24], bool), np.arange(24))
    val = field_set(Scaling(), P[24:], Bs[24:], Bs[24:], np.ones_like(Bs[24:], bool), np.arange(8))
    log = fit_pirnet(net, Scaling(), train, val, TrainConfig(epochs=20, batch_size=8, lr=3e-3, patience=20,
                                                              max_time_s=None), pitch_m=(0.04, 0.04))
    assert log.best_epoch == 0 and log.start_val == 0.0 and min(log.val_loss) > 0.0
    for k, v in net.state_dict().items():
        torch.testing.assert_close(v, start[k], rtol=0, atol=0)


def test_finetuning_on_the_true_physics_leaves_little_to_learn(run):
    """With the physics the data were made from as the base, the dipole's pose error is gone
    before any training; the fine-tuned correction must not bring it back."""
    _, path = run
    ds = read_dataset(str(path))
    plain = prepare(ds)
    phys_res = runner.invoke(app, ["diagnose", str(path), "--out", str(run[0] / "diag-all")])
    assert phys_res.exit_code == 0, phys_res.output
    from calib.diagnosis.files import load_physics

    phys = load_physics(run[0] / "diag-all" / "physics.json", ds.array, ds.magnet)
    prep = prepare(ds, phys)
    torch.manual_seed(0)
    cfg = NetConfig(**SMALL)
    ck = Checkpoint("pirnet", PIRNet(cfg), cfg, Scaling(), ARRAY, MAGNET, {}, None)
    sub = Subset(list(range(0, 24)), list(range(24, 30)), 36, "manual", 0.8, 0)
    ft = finetune(ck, prep, sub, TrainConfig(**{**FINETUNE_DEFAULTS.to_dict(), "epochs": 40, "max_time_s": None}))
    test = np.arange(30, 36)
    dip = evaluate_pirnet(None, plain, test)
    ev = evaluate_pirnet(pirnet_model(ft.net, ck, prep), prep, test)
    assert ev["pos_err_mm"]["mean"] < 0.5 * dip["pos_err_mm"]["mean"]
    assert ev["field_rms_uT_after"] < 0.5 * dip["field_rms_uT_before"]


# ----------------------------------------------------------------------------- commands


def test_diagnose_a_subset_then_finetune_on_its_physics(run):
    d, data = run
    pre = d / "pre.pt"
    assert runner.invoke(app, ["pretrain", "--out", str(pre), "--epochs", "1", "--corpus-size", "300"]).exit_code == 0
    sub = d / "sub.json"
    r = runner.invoke(app, ["select", str(data), "--fraction", "0.75", "--out", str(sub)])
    assert r.exit_code == 0, r.output
    s = json.loads(sub.read_text())
    r = runner.invoke(app, ["diagnose", str(data), "--subset", str(sub), "--out", str(d / "diag")])
    assert r.exit_code == 0, r.output
    rep = json.loads((d / "diag" / "diagnosis.json").read_text())
    assert rep["n_configs"] == len(s["train"]) + len(s["val"])
    phys = json.loads((d / "diag" / "physics.json").read_text())
    assert phys["fitted_on"] == f"configurations {sorted(s['train'] + s['val'])}"
    assert phys["fitted_on_configs"] == sorted(s["train"] + s["val"])
    out = d / "hybrid.pt"
    r = runner.invoke(app, ["finetune", "--pretrained", str(pre), str(data), "--subset", str(sub),
                            "--physics", str(d / "diag" / "physics.json"), "--out", str(out),
                            "--epochs", "5", "--max-time", "600"])
    assert r.exit_code == 0, r.output
    assert "not held-out scores" in " ".join(r.output.split())  # the physics saw the validation configs
    ck = load_checkpoint(out)
    assert ck.meta["physics"]["params"].keys() == phys["params"].keys()
    m = PIRNetModel.from_checkpoint(load_checkpoint(out), ck.array, ck.magnet)
    assert isinstance(m.base, Physics)
    assert not set(m.base.params) & {"magnet_offset", "magnetization_tilt"}  # for localization
    r = runner.invoke(app, ["finetune", "--pretrained", str(pre), str(data), "--subset", str(sub),
                            "--physics", str(d / "nothing.json"), "--out", str(d / "other.pt")])
    assert r.exit_code == 2 and "no such file" in r.output
