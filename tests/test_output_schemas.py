"""Every JSON output names its schema and the sha256 of the files it was computed from, and
every schema the code writes is documented (docs/outputs.md)."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import PROCEDURES_DIR
from calib.config.plan import Plan, grid_plan_poses, load_plan
from calib.data.dataset import read_dataset
from calib.data.files import sha256_file, write_json
from calib.data.subsets import select_dataset, write_subset
from calib.diagnosis.files import physics_file_document
from calib.learning.checkpoint import save_checkpoint
from calib.sim.simulate import simulate_dataset
from pirnet.augmented import Physics
from pirnet.network import NetConfig, PIRNet
from pirnet.scaling import Scaling
from pirnet.training import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
SMALL_NET = dict(channels=8, stem_channels=4, blocks=1, mlp_hidden=8, kernel_channels=False)
TINY_GRID = PROCEDURES_DIR / "lut" / "tiny.toml"
TINY_PLAN = """\
[plan]
name = "tiny-8"
samples_per_config = 3
settle_s = 0.1
background = ["before", "after"]
background_samples = 4

[plan.grid]
x_m = [-0.05, 0.05, 2]
y_m = [-0.05, 0.05, 2]
z_m = [0.08, 0.11, 2]
axes_per_position = 1
axis_polar_deg = [30.0, 150.0]
seed = 3
"""


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A small simulated run (8 configurations × 3 readings) and the files the learning
    commands read beside it: a pretrained checkpoint, a subset, a physics.json."""
    d = tmp_path_factory.mktemp("schemas")
    cfg = load_bench()
    plan = Plan("tiny-8", grid_plan_poses((-0.05, 0.05, 2), (-0.05, 0.05, 2), (0.08, 0.11, 2), 1, (30, 150), 3),
                samples_per_config=3, background_samples=4)
    data = d / "run.h5"
    simulate_dataset(str(data), cfg, plan, seed=5)
    ds = read_dataset(str(data))
    net_cfg = NetConfig(grid_shape=tuple(cfg.array.grid_shape), **SMALL_NET)
    torch.manual_seed(0)
    pre = save_checkpoint(d / "pre.pt", PIRNet(net_cfg), kind="pirnet", net_config=net_cfg, scaling=Scaling(),
                          array=ds.array, magnet=ds.magnet, meta={"stage": "pretrained"})
    sub = d / "sub.json"
    write_subset(sub, select_dataset(data, 0.5, "spread", 0, poses=ds.pose))
    rng = np.random.default_rng(0)
    physics = d / "physics.json"
    write_json(physics, physics_file_document(
        Physics(ds.array, ds.magnet, {"sensor_gain": rng.normal(0.0, 0.01, 3 * ds.array.n)}), ds))
    return {"dir": d, "data": data, "pretrained": Path(pre), "subset": sub, "physics": physics}


def assert_hashes(doc: dict, files: dict) -> None:
    """Each ``role: path`` of ``files`` is in ``doc`` as ``<role>_sha256``, the file's sha256."""
    for role, path in files.items():
        assert doc.get(f"{role}_sha256") == sha256_file(path), role


def test_finetune_log_names_its_schema_and_every_input_by_sha256(run):
    from calib.learning.finetune import finetune_job, run_finetune
    from calib.learning.finetune_files import log_paths

    out = run["dir"] / "models" / "ft.pt"
    job = finetune_job(run["pretrained"], run["data"], subset=run["subset"], physics=run["physics"], out=out)
    cfg = TrainConfig(epochs=2, batch_size=16, lr=1e-3, lambda_pdiv=0.0, patience=5, max_time_s=None)
    run_finetune(job, cfg, evaluate=False)
    log = json.loads(log_paths(out)[0].read_text())
    assert log["schema"] == "pirnet-finetune-log/1"
    assert_hashes(log, {k: run[k] for k in ("data", "pretrained", "physics", "subset")})
    assert log["pretrained_path"] == str(run["pretrained"]) and log["physics_path"] == str(run["physics"])
    # without a physics or a subset file, neither is named
    out2 = run["dir"] / "models" / "ft2.pt"
    job = finetune_job(run["pretrained"], run["data"], fraction=0.5, out=out2)
    run_finetune(job, cfg, evaluate=False)
    log = json.loads(log_paths(out2)[0].read_text())
    assert_hashes(log, {k: run[k] for k in ("data", "pretrained")})
    assert "physics_sha256" not in log and "subset_sha256" not in log


def test_resnet_log_names_its_schema_and_its_inputs_by_sha256(run):
    from calib.learning.finetune_files import log_paths
    from calib.learning.resnet import resnet_job, run_resnet

    out = run["dir"] / "rn.pt"
    log = run_resnet(resnet_job(run["data"], subset=run["subset"], out=out), epochs=1)
    doc = json.loads(log_paths(out)[0].read_text())
    assert doc == json.loads(json.dumps(log))
    assert doc["schema"] == "pirnet-resnet-log/1"
    assert_hashes(doc, {"data": run["data"], "subset": run["subset"]})


def test_few_shot_json_head_names_the_bench_and_plans_by_sha256():
    from calib.studies.few_shot import StudySettings, study_inputs

    st = StudySettings()
    head = study_inputs(st)
    assert head["schema"] == "pirnet-few-shot/1"
    files = {"bench": st.bench, "train_plan": st.train_plan, "test_plan": st.test_plan,
             "unmodelled_bench": st.unmodelled_bench}
    assert_hashes(head, files)
    assert {head[f"{k}_file"] for k in files} == {str(p) for p in files.values()}
    assert "unmodelled_bench_sha256" not in study_inputs(StudySettings(unmodelled_fractions=()))


def test_solver_benchmark_names_its_schema_and_bench(tmp_path):
    from calib.studies.solver_benchmark import benchmark_solver

    res = benchmark_solver(n_single=3, n_batch=40)
    assert res["schema"] == "pirnet-solver-benchmark/1"
    assert res["bench_file"] == str(DEFAULT_BENCH)
    assert_hashes(res, {"bench": DEFAULT_BENCH})


def test_lut_benchmark_names_its_schema_bench_and_grids():
    from calib.lut.grid import COARSE_GRID
    from calib.studies.lut_benchmark import benchmark_lut

    res = benchmark_lut(shards=1, ray=False, query_frames=20, single_frames=3, grid=TINY_GRID,
                        warmup_grid=COARSE_GRID, accuracy=False)
    assert res["schema"] == "pirnet-lut-benchmark/1"
    assert (res["grid"], res["grid_file"], res["warmup_grid_file"]) == ("tiny", str(TINY_GRID), str(COARSE_GRID))
    assert_hashes(res, {"bench": DEFAULT_BENCH, "grid": TINY_GRID, "warmup_grid": COARSE_GRID})
    assert res["paper_grid"]["entries"] == 162  # the grid it was given
    assert "accuracy" not in res


def test_effects_document_names_its_schema_bench_and_plan(tmp_path):
    from calib.sim.effects_study import effect_contributions, effects_document

    plan_path = tmp_path / "tiny.toml"
    plan_path.write_text(TINY_PLAN)
    cfg, plan = load_bench(DEFAULT_BENCH), load_plan(plan_path)
    rows = effect_contributions(cfg, plan)
    doc = effects_document(cfg, plan, rows, DEFAULT_BENCH, plan_path)
    assert doc["schema"] == "pirnet-effects/1"
    assert (doc["bench"], doc["plan"], doc["rows"]) == (cfg.name, "tiny-8", rows)
    assert (doc["bench_file"], doc["plan_file"]) == (str(DEFAULT_BENCH), str(plan_path))
    assert_hashes(doc, {"bench": DEFAULT_BENCH, "plan": plan_path})


# ----------------------------------------------------------------------------- documentation

SCHEMA_RE = re.compile(r"""["'](pirnet-[a-z0-9-]+/[0-9]+)["']""")


def schemas_in_code() -> set[str]:
    """Every schema name the code spells as a string literal."""
    found: set[str] = set()
    for folder in ("calib", "pirnet"):
        for path in (ROOT / folder).rglob("*.py"):
            found |= set(SCHEMA_RE.findall(path.read_text(encoding="utf-8")))
    return found


def documented_sections(path: Path) -> set[str]:
    """Schema names in the Markdown headings of ``path`` (``## … `pirnet-x/1` …``)."""
    if not path.exists():
        return set()
    return {m for line in path.read_text(encoding="utf-8").splitlines() if line.startswith("#")
            for m in re.findall(r"`(pirnet-[a-z0-9-]+/[0-9]+)`", line)}


def test_every_schema_the_code_writes_has_a_section_in_the_docs():
    code = schemas_in_code()
    assert {"pirnet-localize/1", "pirnet-finetune-log/1", "pirnet-effects/1", "pirnet-lut/1"} <= code
    documented = (documented_sections(ROOT / "docs" / "outputs.md") | documented_sections(ROOT / "docs" / "lut.md")
                  | documented_sections(ROOT.parent / "shared" / "spec" / "dataset-format.md")
                  | documented_sections(ROOT / "shared" / "spec" / "dataset-format.md"))
    assert sorted(code - documented) == []
