"""A fine-tuned PIRNet judged against its base: the paired test, the shrinkage, and the
checkpoint that is its base exactly when it shows no gain."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses
from calib.learning.checkpoint import load_checkpoint, save_checkpoint
from calib.learning.gain import P_GAIN, paired_gain, shrink_factor, shrink_head, significant, verdict_line
from calib.sim.simulate import simulate_dataset
from pirnet.network import NetConfig, PIRNet
from pirnet.scaling import Scaling

runner = CliRunner()


def small_prior(path, cfg):
    """A small untrained PIRNet (ΔB ≡ 0) for the bench ``cfg``: a prior as plain pretraining leaves it."""
    net_cfg = NetConfig(channels=16, stem_channels=8, blocks=1, mlp_hidden=16, kernel_channels=False)
    torch.manual_seed(0)
    save_checkpoint(path, PIRNet(net_cfg), kind="pirnet", net_config=net_cfg, scaling=Scaling(), array=cfg.array,
                    magnet=cfg.magnet)
    return path


def test_the_paired_test_sees_a_real_gain_and_no_gain_in_noise():
    r = np.random.default_rng(1)
    base = 1.0 + r.random(80)
    better = paired_gain(base, 0.7 * base + 0.02 * r.normal(size=80))
    assert significant(better) and better["gain"] == pytest.approx(0.3, abs=0.03)
    assert better["ci95"][0] > 0.2 and better["ci95"][1] < 0.4 and better["p"] < 1e-6
    same = paired_gain(base, base + 0.05 * r.normal(size=80))
    assert not significant(same) and same["ci95"][0] < 0 < same["ci95"][1]
    worse = paired_gain(base, 1.2 * base)
    assert not significant(worse) and worse["gain"] == pytest.approx(-0.2) and worse["p"] > 0.99
    identical = paired_gain(base, base)
    assert not significant(identical) and identical["p"] == 1.0
    # few configurations: a 10 % gain in 5 of them is not shown at p < 0.01
    assert not significant(paired_gain(base[:5], 0.9 * base[:5]))
    assert P_GAIN == 0.01


def test_shrinkage_scales_the_correction_and_zero_is_the_base():
    torch.manual_seed(0)
    net = PIRNet(NetConfig(channels=8, stem_channels=4, blocks=1, mlp_hidden=8, kernel_channels=False,
                           zero_head=False, sensor_linear=True)).double()
    torch.nn.init.normal_(net.sensor_lin, std=0.01)  # the per-sensor term is scaled with the head
    b, pose = torch.randn(6, 3, 5, 5, dtype=torch.float64), torch.randn(6, 6, dtype=torch.float64)
    y = net(b, pose).detach()
    assert shrink_factor(y, 0.5 * y) == pytest.approx(0.5)
    assert shrink_factor(y, -y) == 0.0 and shrink_factor(y, 3 * y) == 1.0  # clipped to [0, 1]
    assert shrink_factor(torch.zeros_like(y), y) == 1.0  # nothing predicted: nothing to shrink
    shrink_head(net, 0.25)
    torch.testing.assert_close(net(b, pose), 0.25 * y)
    shrink_head(net, 0.0)
    assert torch.count_nonzero(net(b, pose)) == 0


def test_the_held_out_configurations_are_at_positions_training_never_saw():
    """A plan with two axes per position: the configurations that share a position with a
    training one are not held out (another axis at a trained place is easier than a new one)."""
    from types import SimpleNamespace

    from calib.data.subsets import Subset
    from calib.learning.judgement import held_out_configs, position_groups

    pos = np.repeat(np.array([[0.0, 0, 0.1], [0.02, 0, 0.1], [0.04, 0, 0.1], [0.06, 0, 0.1]]), 2, axis=0)
    pose = np.c_[pos + np.r_[0, 0, 3e-4][None] * (np.arange(8) % 2)[:, None], np.tile([0, 0, 1.0], (8, 1))]
    assert list(position_groups(pose)) == [0, 0, 2, 2, 4, 4, 6, 6]
    prep = SimpleNamespace(n_configs=8, pose=pose)
    assert list(held_out_configs(prep, Subset([0], [5], 8, "spread", 0.25, 0))) == [2, 3, 6, 7]


def test_verdict_line_says_which_base_and_by_how_much():
    g = {"base": "the diagnosed physics", "n_configs": 50, "measured_on": "held-out configurations",
         "improves": True, "position": {"base_mean": 2e-4, "model_mean": 1e-4, "gain": 0.5, "ci95": [0.4, 0.6],
                                        "p": 1e-8}}
    assert verdict_line(g).startswith("PIRNet improves on the diagnosed physics by 50 %")
    g.update(improves=False)
    g["position"].update(gain=0.02, ci95=[-0.05, 0.08], p=0.3)
    line = verdict_line(g)
    assert line.startswith("PIRNet does not improve on its base here") and "the diagnosed physics is the model to use" in line


@pytest.fixture(scope="module")
def ideal_run(tmp_path_factory):
    """An ideal bench (noise and the ADC only): the point dipole is the truth, nothing to learn."""
    d = tmp_path_factory.mktemp("gain")
    cfg = load_bench()
    poses = grid_plan_poses((-0.06, 0.06, 4), (-0.06, 0.06, 3), (0.07, 0.12, 2), 1, (30, 150), 5)
    path = d / "ideal.h5"
    from dataclasses import replace

    from calib.config.sim import EffectConfig
    from calib.sim.effects import FLOOR

    cfg = replace(cfg, sim=replace(cfg.sim, effects=EffectConfig(set(FLOOR), {})))
    simulate_dataset(str(path), cfg, Plan("ideal-24", poses, samples_per_config=6, background_samples=6), seed=3)
    pre = small_prior(d / "pre.pt", cfg)
    return d, path, pre


def test_a_finetuning_that_shows_no_gain_writes_its_base_and_says_so(ideal_run, tmp_path):
    """On an ideal bench the fine-tuned network can only fit noise: on the held-out
    configurations it is no better than the dipole, so the checkpoint written is the dipole
    (ΔB ≡ 0), the record and the log say so, and --keep-if-no-gain keeps the weights."""
    d, data, pre = ideal_run
    out = tmp_path / "m.pt"
    r = runner.invoke(app, ["finetune", str(data), "--pretrained", str(pre), "--fraction", "0.5", "--out", str(out),
                            "--epochs", "40", "--lambda-pdiv", "0", "--max-time", "600"])
    assert r.exit_code == 0, r.output
    assert "PIRNet does not improve on its base here" in r.output and "the point dipole is the model to use" in r.output
    ck = load_checkpoint(out)
    g = ck.meta["gain_over_base"]
    assert g["schema"] == "pirnet-gain-over-base/1" and not g["improves"] and g["base"] == "the point dipole"
    assert g["measured_on"].startswith("held-out configurations (at positions training never saw")
    assert g["n_configs"] == 12  # 24 − 12 selected, each at its own position
    assert g["written"].startswith("its base") and g["position"]["p"] >= P_GAIN
    assert torch.count_nonzero(ck.net.head.weight) == 0 and torch.count_nonzero(ck.net.head.bias) == 0
    log = json.loads(out.with_suffix(".log.json").read_text())
    assert log["gain_over_base"] == g
    kept = tmp_path / "kept.pt"
    r = runner.invoke(app, ["finetune", str(data), "--pretrained", str(pre), "--fraction", "0.5", "--out", str(kept),
                            "--epochs", "40", "--lambda-pdiv", "0", "--max-time", "600", "--keep-if-no-gain"])
    assert r.exit_code == 0, r.output
    kg = load_checkpoint(kept)
    assert kg.meta["gain_over_base"]["written"] == "the fine-tuned network"
    assert kg.meta["gain_over_base"]["position"] == g["position"]  # the same training, the same judgement
    trained = kg.meta["shrink"] > 0 and kg.meta["train_log"]["best_epoch"] > 0
    assert bool(torch.count_nonzero(kg.net.head.weight) > 0) == trained  # the network as trained and shrunk
    # a subset of every configuration: judged by cross-validation, every configuration scored by a
    # fine-tuning that never saw it, and the record says so
    r = runner.invoke(app, ["finetune", str(data), "--pretrained", str(pre), "--fraction", "1", "--out",
                            str(tmp_path / "all.pt"), "--epochs", "5", "--max-time", "600"])
    assert r.exit_code == 0, r.output
    g = load_checkpoint(tmp_path / "all.pt").meta["gain_over_base"]
    assert g["measured_on"].startswith("held-out folds (5 folds by position") and g["n_configs"] == 24


@pytest.fixture(scope="module")
def three_surveys(tmp_path_factory):
    """Three runs of one bench, the array re-surveyed for each (sensors ~0.5 mm elsewhere)."""
    from dataclasses import replace

    d = tmp_path_factory.mktemp("runs")
    base = load_bench()
    rng = np.random.default_rng(4)
    paths = []
    for r in range(3):
        arr = replace(base.array, positions=base.array.positions + rng.normal(scale=5e-4, size=(25, 3)))
        poses = grid_plan_poses((-0.05, 0.05, 3), (-0.05, 0.05, 2), (0.07, 0.11, 2), 1, (30, 150), 10 + r)
        p = d / f"run{r + 1}.h5"
        simulate_dataset(str(p), replace(base, array=arr), Plan(f"r{r}", poses, samples_per_config=4,
                                                                background_samples=4), seed=5 + r)
        paths.append(p)
    pre = small_prior(d / "pre.pt", base)
    return paths, pre


def test_several_runs_are_fine_tuned_together_and_judged_by_leaving_each_run_out(three_surveys, tmp_path):
    from calib.data.dataset import read_dataset

    paths, pre = three_surveys
    out = tmp_path / "m.pt"
    r = runner.invoke(app, ["finetune", *map(str, paths), "--pretrained", str(pre), "--out", str(out),
                            "--epochs", "10", "--max-time", "600"])
    assert r.exit_code == 0, r.output
    assert "12 configurations of 3 runs" not in r.output and "of 3 runs" in r.output
    assert r.output.count("withheld ") >= 3 and "another survey of this array" in r.output
    ck = load_checkpoint(out)
    g = ck.meta["gain_over_base"]
    assert g["n_runs"] == 3 and g["measured_on"].startswith("withheld runs") and len(g["per_run"]) == 3
    assert g["n_configs"] == 3 * 12  # every configuration of every run, each by a model that never saw it
    assert [x["data_path"] for x in ck.meta["runs"]] == list(map(str, paths))
    assert np.allclose(ck.array.positions, read_dataset(str(paths[0])).array.positions)  # the first run's survey
    assert len(ck.meta["evaluation"]["runs"]) == 3
    # --subset is for one run; a run given twice is refused
    r = runner.invoke(app, ["finetune", *map(str, paths[:2]), "--pretrained", str(pre), "--subset", "s.json",
                            "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2 and "--subset is for one run" in r.output
    r = runner.invoke(app, ["finetune", str(paths[0]), str(paths[0]), "--pretrained", str(pre),
                            "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2 and "given twice" in r.output
    # accepting on one of the training runs leaves out what the model saw of it: here all of it
    r = runner.invoke(app, ["accept", str(paths[1]), "--model", str(out), "--out", str(tmp_path / "acc")])
    assert r.exit_code == 2 and "configuration" in r.output, r.output


def test_a_chips_sheared_axes_are_learnt_by_the_per_sensor_term_and_the_gain_is_shown(tmp_path):
    """Something left to learn: each chip's axes sheared (outside every catalog), nothing else
    but the floor. PIRNet on the dipole with the per-sensor linear term learns it from 16
    configurations and is judged better on the 16 at positions it never saw."""
    from dataclasses import replace

    from calib.config.sim import EffectConfig
    from calib.sim.effects import FLOOR

    cfg = load_bench()
    eff = EffectConfig(set(FLOOR) | {"chip_nonorthogonality"}, {"chip_nonorthogonality": {"sigma_deg": 1.5}})
    cfg = replace(cfg, sim=replace(cfg.sim, effects=eff, registration_error={}))
    poses = grid_plan_poses((-0.06, 0.06, 4), (-0.06, 0.06, 4), (0.07, 0.11, 2), 1, (30, 150), 8)
    data = tmp_path / "shear.h5"
    simulate_dataset(str(data), cfg, Plan("shear-32", poses, samples_per_config=10, background_samples=10), seed=4)
    pre = small_prior(tmp_path / "pre.pt", cfg)
    out = tmp_path / "m.pt"
    r = runner.invoke(app, ["finetune", str(data), "--pretrained", str(pre), "--fraction", "0.5", "--out", str(out),
                            "--max-time", "600"])
    assert r.exit_code == 0, r.output
    assert "PIRNet improves on the point dipole by" in r.output
    ck = load_checkpoint(out)
    g = ck.meta["gain_over_base"]
    assert g["improves"] and g["position"]["gain"] > 0.3 and g["field"]["gain"] > 0.3, g
    assert ck.net_config.sensor_linear and torch.count_nonzero(ck.net.sensor_lin) > 0


@pytest.mark.slow
def test_on_the_remainder_bench_pirnet_on_the_physics_cuts_the_held_out_error_and_on_sim_toml_it_is_its_base(tmp_path):
    """The issue's numbers through the commands (about 3 minutes): on sim-remainder.toml PIRNet
    fine-tuned at 20 % on the physics diagnosed from the same 20 % cuts the physics LM's error on
    another run by at least 40 %; on sim.toml it shows no gain and is its base (within 5 %)."""
    import json as _json

    from calib.config.loader import PROCEDURES_DIR

    prior = str(PROCEDURES_DIR.parent / "calib" / "sim" / "priors" / "sim-plain.pt")
    errors = {}
    for bench in ("sim-remainder", "sim"):
        b = str(PROCEDURES_DIR / "bench" / f"{bench}.toml")
        tr, te, sub = tmp_path / f"{bench}-train.h5", tmp_path / f"{bench}-test.h5", tmp_path / f"{bench}-sub.json"
        for out, plan in ((tr, "paper-288"), (te, "test-120")):
            r = runner.invoke(app, ["simulate", "--bench", b, "--plan", str(PROCEDURES_DIR / "plans" / f"{plan}.toml"),
                                    "--out", str(out)])
            assert r.exit_code == 0, r.output
        assert runner.invoke(app, ["select", str(tr), "--fraction", "0.2", "--out", str(sub)]).exit_code == 0
        diag = tmp_path / f"diag-{bench}"
        r = runner.invoke(app, ["diagnose", str(tr), "--subset", str(sub), "--out", str(diag)])
        assert r.exit_code in (0, 1), r.output
        model = tmp_path / f"{bench}.pt"
        r = runner.invoke(app, ["finetune", str(tr), "--pretrained", prior, "--subset", str(sub), "--physics",
                                str(diag / "physics.json"), "--out", str(model)])
        assert r.exit_code == 0, r.output
        for key, args in (("physics", ["--physics", str(diag / "physics.json")]),
                          ("loop", ["--method", "loop", "--model", str(model)])):
            r = runner.invoke(app, ["localize", str(te), *args, "--json", "-"])
            errors[bench, key] = _json.loads(r.stdout[r.stdout.index("{"):])["pos_err_mm"]["mean"]
    assert errors["sim-remainder", "loop"] <= 0.6 * errors["sim-remainder", "physics"], errors
    assert errors["sim-remainder", "physics"] >= 2 * errors["sim", "physics"], errors
    assert errors["sim", "loop"] <= 1.05 * errors["sim", "physics"], errors
