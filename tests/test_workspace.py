"""The workspace a model is made for: from the data, from a file, recorded in checkpoints,
counted and flagged where a model is used, and the lookup table's grid made from it."""

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import load_plan
from calib.config.workspace import DEFAULT_WORKSPACE, load_workspace
from calib.data.dataset import read_dataset
from calib.diagnosis.selftest import PATCH_BENCH, PATCH_PLAN
from calib.learning.checkpoint import load_checkpoint
from calib.lut.grid import grid_for_workspace
from calib.lut.table_file import read_table
from calib.sim.simulate import simulate_dataset
from pirnet.scaling import Scaling
from pirnet.workspace import Workspace

runner = CliRunner()


def test_a_workspace_is_the_datas_box_with_a_margin():
    p = np.array([[-0.02, 0.01, 0.022, 0, 0, 1], [0.03, 0.04, 0.048, 1, 0, 0]])
    ws = Workspace.from_poses(p)
    assert ws.x_m == pytest.approx((-0.025, 0.035)) and ws.z_m == pytest.approx((0.017, 0.053))  # ≥ 5 mm
    assert ws.contains(p).all() and not ws.contains(np.array([[0, 0, 0.1, 0, 0, 1]])).any()
    wide = Workspace.from_poses(np.array([[0, 0, 0], [0.2, 0.2, 0.2]]))
    assert wide.x_m == pytest.approx((-0.02, 0.22))  # 10 % of the side
    # the default is the paper's box, the one procedures/workspaces/paper.toml writes down
    d, f = Workspace(), load_workspace(DEFAULT_WORKSPACE)
    assert (d.x_m, d.y_m, d.z_m) == (f.x_m, f.y_m, f.z_m)
    # a checkpoint that records none has the box of its scaling
    s = Scaling()
    assert Workspace.from_scaling(s).z_m == pytest.approx((0.06, 0.14))
    with pytest.raises(ValueError, match="high > low"):
        Workspace(z_m=(0.1, 0.05))


def test_a_workspace_file_is_checked_key_by_key(tmp_path):
    bad = tmp_path / "w.toml"
    bad.write_text("[workspace]\nx_m = [0.1, -0.1]\ny_m = [-0.1, 0.1]\nz_m = [0.02, 0.05]\n")
    from calib.config.loader import ProcedureError

    with pytest.raises(ProcedureError, match=r"w.toml: workspace.x_m: expected \[lo, hi\] with lo < hi"):
        load_workspace(bad)
    bad.write_text("[workspace]\nx_m = [-100, 100]\ny_m = [-0.1, 0.1]\nz_m = [0.02, 0.05]\n")
    with pytest.raises(ProcedureError, match="expected metres"):
        load_workspace(bad)


def test_the_auto_grid_covers_the_workspace_at_the_steps_asked():
    ws = Workspace((-0.045, 0.045), (-0.03, 0.03), (0.02, 0.05))
    g = grid_for_workspace(ws, 0.01, np.radians(10))
    assert (g.x.start, g.x.stop, g.x.n) == pytest.approx((-0.045, 0.045, 10)) and g.x.step <= 0.01 + 1e-12
    assert (g.z.start, g.z.stop, g.z.n) == pytest.approx((0.02, 0.05, 4))
    assert g.polar.n == 19 and g.azimuth.n == 36 and g.azimuth.periodic


@pytest.fixture(scope="module")
def patch_run(tmp_path_factory):
    """Another lab's kind of data: a 4 × 4 patch, the magnet 20–50 mm away, one reading each."""
    d = tmp_path_factory.mktemp("ws")
    path = d / "patch.h5"
    simulate_dataset(str(path), load_bench(PATCH_BENCH), load_plan(PATCH_PLAN), seed=2)
    return d, path


def test_pretrain_like_takes_the_datas_workspace_and_says_the_noise_is_assumed(patch_run, tmp_path):
    d, data = patch_run
    ds = read_dataset(str(data))
    out = tmp_path / "like.pt"
    r = runner.invoke(app, ["pretrain", "--like", str(data), "--out", str(out), "--epochs", "1", "--corpus-size", "400"])
    assert r.exit_code == 0, r.output
    assert "(assumed: nothing measured or declared it)" in r.output  # single readings: no σ to measure
    assert f"from the poses of {data}" in r.output
    ck = load_checkpoint(out)
    ws = ck.workspace
    assert ws.contains(ds.pose).all() and ws.z_m[0] < 0.025 and ws.z_m[1] < 0.07  # the data's, not 60–140 mm
    assert ck.scaling.pos_center_m == pytest.approx(ws.center_m) and ck.meta["corpus"]["noise_assumed"]
    zc = ck.meta["corpus"]["grid"]["z_m"]
    assert zc == pytest.approx(list(ws.z_m))
    # the paper-box prior on these data: the configurations under 60 mm are outside its workspace,
    # counted and flagged
    paper = tmp_path / "paper.pt"
    r = runner.invoke(app, ["pretrain", "--bench", str(PATCH_BENCH), "--out", str(paper), "--epochs", "1",
                            "--corpus-size", "400"])
    assert r.exit_code == 0, r.output
    m = tmp_path / "m.pt"
    r = runner.invoke(app, ["finetune", str(data), "--pretrained", str(paper), "--fraction", "0.5", "--out", str(m),
                            "--epochs", "1", "--no-evaluate"])
    assert r.exit_code == 0, r.output
    n_out = int((ds.pose[:, 2] < 0.06 - 1e-9).sum())
    assert n_out > ds.n_configs // 2
    assert f"{n_out} of {ds.n_configs} configurations of {data} lie outside the workspace" in r.output
    r = runner.invoke(app, ["localize", str(data), "--method", "loop", "--model", str(m), "--json", "-"])
    assert r.exit_code == 1 and '"outside_workspace":' in r.output, r.output
    # the data's own workspace: nothing flagged for it, and a table on a grid made from it
    m2 = tmp_path / "m2.pt"
    r = runner.invoke(app, ["finetune", str(data), "--pretrained", str(out), "--fraction", "0.5", "--out", str(m2),
                            "--epochs", "1", "--no-evaluate", "--lut-grid", "auto:40,60",
                            "--lut-out", str(tmp_path / "t.h5")])
    assert r.exit_code == 0, r.output
    assert "lie outside the workspace" not in r.output
    assert load_checkpoint(m2).workspace == ws
    t = read_table(tmp_path / "t.h5")
    assert t.grid.z.start == pytest.approx(ws.z_m[0]) and t.grid.z.stop == pytest.approx(ws.z_m[1])
    assert str(t.attrs["grid_file"]).startswith("auto:40,60 (the model's workspace")
    r = runner.invoke(app, ["localize", str(data), "--method", "loop", "--model", str(m2), "--json", "-"])
    assert '"outside_workspace":' not in r.output, r.output
