"""`calib study paper-recipe`: why PIRNet on the point dipole (the paper's recipe) does not
beat the dipole LM on the simulated bench, measured.

Three experiments on one simulated bench (default ``sim.toml``; training run ``paper-288``,
held-out run ``test-120``, same plant), every error on the held-out run's burst means against
the recorded poses, as the paper scores:

1. **What a residual field can represent at all** (:func:`oracle_errors`). The plant's own
   noise-free residual at each held-out configuration's recorded body pose,
   ``ΔB* = B_plant(recorded pose, recorded roll) − B_dipole(recorded pose)``, is subtracted from
   the readings, and the dipole LM solves what is left: the error of a correction that is
   exactly right at the truth. What stays is the noise, the tracker's error and the part of
   the residual that no field of the 5-DoF pose can hold.
2. **The learning curve**: PIRNet on the dipole fine-tuned on 5, 10, 20, 50 and 100 % of the
   training configurations (``spread`` subsets), two recipes (:data:`RECIPES`): the paper's
   (λ = 0.1, the network as pretrained) and ours (λ = 0, the per-sensor linear term).
3. **Effect by effect** (:func:`effect_rows`): benches with one of the default bench's
   effects at a time (and the floor); for each, the dipole LM's error, the oracle's and
   PIRNet's at 20 % (both recipes): which effects the network learns and which it fails on.
4. **The magnet registered**: the bench without the magnet's registration errors
   (``magnetization_tilt``, ``magnet_offset`` — what ``calib register from-diagnosis`` writes
   into the bench file), at 20 % and 50 %.

Writes ``<out>/paper-recipe.json`` (schema ``pirnet-paper-recipe/1``) and prints a table per
experiment. Numbers and the command are in docs/pirnet.md ("The paper's recipe on our bench").
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import PROCEDURES_DIR, ProcedureError
from calib.config.plan import DEFAULT_PLAN, load_plan
from calib.config.sim import EffectConfig
from calib.data.dataset import Dataset, read_dataset
from calib.data.files import sha256_file, write_json
from calib.data.subsets import Subset, select
from calib.learning.checkpoint import load_checkpoint
from calib.learning.evaluation import LOOP_OPTIONS_F32, localize_with
from calib.learning.tuning import FINETUNE_DEFAULTS, finetune, pirnet_model, prepare
from calib.sim.effects import FLOOR
from calib.sim.simulate import simulate_dataset
from pirnet import lm
from pirnet.dipole import dipole_field
from pirnet.forward import DipoleModel
from pirnet.metrics import orientation_error_deg, position_error
from pirnet.pose import quat_to_matrix

SCHEMA = "pirnet-paper-recipe/1"
TEST_PLAN = PROCEDURES_DIR / "plans" / "test-120.toml"
PRIOR = Path(__file__).resolve().parents[1] / "sim" / "priors" / "sim-plain.pt"
FRACTIONS = (0.05, 0.1, 0.2, 0.5, 1.0)
#: (name, λ of L_p-div, the per-sensor linear term): the paper's fine-tuning, and ours
RECIPES = (("paper", 0.1, False), ("ours", 0.0, True))
REGISTERED_OFF = ("magnetization_tilt", "magnet_offset")

Log = Callable[[str], None]


def oracle_errors(ds: Dataset, cfg) -> dict:
    """Position and orientation errors (per configuration) of the dipole LM on the readings
    less the plant's exact residual at each recorded body pose (experiment 1)."""
    from calib.bench.connect import make_plant

    plant = make_plant(cfg)
    prep = prepare(ds)
    R = quat_to_matrix(np.asarray(ds.extras["body_quat_wxyz"], float))
    clean = plant.readings_at(ds.pose, body_R=R) - plant.field_free_reading()
    resid = clean - dipole_field(ds.pose, ds.array.positions, prep.moment, ds.array.rotations)
    B = prep.Bm - resid
    res = lm.solve(DipoleModel(ds.array, prep.moment), B, valid=prep.valid_m,
                   noise_T=None if prep.noise_m is None else prep.noise_m)
    return {"pos_m": position_error(res.pose, prep.pose), "ori_deg": orientation_error_deg(res.pose, prep.pose),
            "residual_rms_T": float(np.sqrt(np.mean(resid ** 2)))}


def dipole_errors(ds: Dataset) -> dict:
    prep = prepare(ds)
    res, _ = localize_with(DipoleModel(ds.array, prep.moment), prep)
    return {"pos_m": position_error(res.pose, prep.pose), "ori_deg": orientation_error_deg(res.pose, prep.pose)}


def pirnet_errors(train: Dataset, test: Dataset, fraction: float, lambda_pdiv: float, *, seed: int = 0,
                  sensor_linear: bool = False) -> dict:
    """PIRNet on the dipole fine-tuned on ``fraction`` of ``train`` (from the shipped prior), in
    the loop on ``test`` (the network as trained: no judgement against the base)."""
    prep, tprep = prepare(train), prepare(test)
    tr, va = select(train.pose, fraction, "spread", 0)
    sub = Subset(tr, va, train.n_configs, "spread", fraction, 0)
    ck = load_checkpoint(PRIOR)
    ft = finetune(ck, prep, sub, replace(FINETUNE_DEFAULTS, lambda_pdiv=lambda_pdiv, seed=seed),
                  sensor_linear=sensor_linear)
    model = pirnet_model(ft.net, ft.checkpoint, tprep, torch.float32)
    res, _ = localize_with(DipoleModel(test.array, tprep.moment), tprep)
    res, _ = localize_with(model, tprep, warm=res.pose, options=LOOP_OPTIONS_F32)
    return {"pos_m": position_error(res.pose, tprep.pose), "ori_deg": orientation_error_deg(res.pose, tprep.pose),
            "best_epoch": ft.log.best_epoch, "shrink": ft.shrink, "seconds": ft.seconds}


def _summary(e: dict) -> dict:
    out = {"pos_err_mm": float(np.mean(e["pos_m"]) * 1e3), "pos_err_mm_std": float(np.std(e["pos_m"]) * 1e3),
           "ori_err_deg": float(np.mean(e["ori_deg"]))}
    out.update({k: v for k, v in e.items() if k not in ("pos_m", "ori_deg")})
    return out


def _simulate(cfg, work: Path, name: str) -> tuple[Dataset, Dataset]:
    tr, te = work / f"{name}-train.h5", work / f"{name}-test.h5"
    simulate_dataset(str(tr), cfg, load_plan(DEFAULT_PLAN), overwrite=True)
    simulate_dataset(str(te), cfg, load_plan(TEST_PLAN), overwrite=True)
    return read_dataset(str(tr)), read_dataset(str(te))


def _recipes(train: Dataset, test: Dataset, fraction: float) -> dict:
    return {name: _summary(pirnet_errors(train, test, fraction, lam, sensor_linear=lin)) for name, lam, lin in RECIPES}


def effect_rows(cfg, work: Path, *, fraction: float = 0.2, log: Log = print) -> list[dict]:
    """Experiment 3: one effect of the bench at a time (with the floor)."""
    rows = []
    for name in sorted(set(cfg.sim.effects.enabled) - FLOOR):
        eff = EffectConfig((set(cfg.sim.effects.enabled) & FLOOR) | {name}, cfg.sim.effects.params)
        one = replace(cfg, sim=replace(cfg.sim, effects=eff, registration_error={}))
        train, test = _simulate(one, work, f"only-{name}")
        row = {"effect": name, "dipole": _summary(dipole_errors(test)), "oracle": _summary(oracle_errors(test, one)),
               "pirnet": _recipes(train, test, fraction)}
        log(f"  {name}: dipole {row['dipole']['pos_err_mm']:.3f} mm, oracle {row['oracle']['pos_err_mm']:.3f} mm, "
            + ", ".join(f"PIRNet {fraction:.0%} ({k}) {v['pos_err_mm']:.3f} mm" for k, v in row["pirnet"].items()))
        rows.append(row)
    return rows


def registered_rows(cfg, work: Path, *, fractions=(0.2, 0.5), log: Log = print) -> dict:
    """Experiment 4: the bench with its magnet registered (no tilt, no offset)."""
    eff = EffectConfig(set(cfg.sim.effects.enabled) - set(REGISTERED_OFF), cfg.sim.effects.params)
    reg = replace(cfg, sim=replace(cfg.sim, effects=eff))
    train, test = _simulate(reg, work, "registered")
    out = {"without": list(REGISTERED_OFF), "dipole": _summary(dipole_errors(test)), "rows": []}
    for f in fractions:
        r = {"fraction": f, **_recipes(train, test, f)}
        out["rows"].append(r)
        log(f"  magnet registered, {f:.0%}: dipole {out['dipole']['pos_err_mm']:.3f} mm, "
            + ", ".join(f"{k} {r[k]['pos_err_mm']:.3f} mm" for k, _, _ in RECIPES))
    return out


def study_bench(bench: str | os.PathLike = DEFAULT_BENCH):
    """The bench the study simulates, checked (before its outputs are: ``calib study
    paper-recipe`` refuses a bench that is not a simulated one before any work)."""
    cfg = load_bench(bench)
    if cfg.sim is None:
        raise ProcedureError(f"{bench}: not a simulated bench (kind = \"{cfg.kind}\"): the study simulates its runs")
    return cfg


def run_study(out: str | os.PathLike, *, bench: str | os.PathLike = DEFAULT_BENCH, quick: bool = False,
              log: Log = print) -> dict:
    """The four experiments; ``quick``: the learning curve at 20 % and 100 % only."""
    t0 = time.perf_counter()
    cfg = study_bench(bench)
    out = Path(out)
    work = out / "runs"
    work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    train, test = _simulate(cfg, work, "bench")
    dip, orc = dipole_errors(test), oracle_errors(test, cfg)
    log(f"dipole LM {np.mean(dip['pos_m']) * 1e3:.3f} mm; with the exact residual at the truth "
        f"{np.mean(orc['pos_m']) * 1e3:.3f} mm")
    curve = []
    for f in ((0.2, 1.0) if quick else FRACTIONS):
        for name, lam, lin in RECIPES:
            e = _summary(pirnet_errors(train, test, f, lam, sensor_linear=lin))
            curve.append({"fraction": f, "recipe": name, "lambda_pdiv": lam, "sensor_linear": lin, **e})
            log(f"  PIRNet on the dipole, {f:.0%}, {name}: {e['pos_err_mm']:.3f} mm, {e['ori_err_deg']:.2f}°")
    registered = registered_rows(cfg, work, log=log)
    effects = effect_rows(cfg, work, log=log)
    doc = {"schema": SCHEMA, "bench_file": os.fspath(bench), "bench_sha256": sha256_file(bench),
           "train_plan": os.fspath(DEFAULT_PLAN), "test_plan": os.fspath(TEST_PLAN), "prior": os.fspath(PRIOR),
           "dipole": _summary(dip), "oracle": _summary(orc), "curve": curve, "registered": registered,
           "effects": effects,
           "seconds": time.perf_counter() - t0}
    write_json(out / "paper-recipe.json", doc, overwrite=True)
    return doc
