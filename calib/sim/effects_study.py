"""How much each simulated effect contributes to the point-dipole LM error.

For a bench config and a plan, the plant is run with (a) every configured effect, (b) only
sensor noise and the ADC, (c) each effect alone on top of (b), and (d) every effect but one.
Each scenario is :func:`calib.sim.simulate.plant_run` — background captures with the magnet off
before and after, bursts of the plan's size at a bench-like cadence, read straight from the
plant — localized with the dipole LM after background subtraction and scored against the
body's nominal pose (what a perfect tracker reports).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from calib.config.bench import BenchConfig
from calib.config.plan import Plan
from calib.config.sim import EffectConfig
from calib.data.files import sha256_file
from calib.sim.effects import FLOOR
from calib.sim.simulate import plant_run
from pirnet import lm
from pirnet.forward import DipoleModel
from pirnet.metrics import orientation_error_deg, position_error, summarize

BASE = FLOOR  # noise + ADC: on in every scenario
SCHEMA = "pirnet-effects/1"  # ``calib bench effects --json``


def run_scenario(cfg: BenchConfig, plan: Plan, effects: EffectConfig) -> dict:
    run = plant_run(cfg, plan, effects)
    B = run.B.mean(axis=1) - run.background_B.reshape(-1, cfg.array.n, 3).mean(axis=0)
    valid = ~run.overflow.any(axis=1)
    res = lm.solve(DipoleModel.for_magnet(cfg.array, cfg.magnet), B, valid=valid)
    gt = run.pose_nominal
    return {"pos_err_mm": summarize(position_error(res.pose, gt) * 1e3),
            "ori_err_deg": summarize(orientation_error_deg(res.pose, gt)),
            "residual_rms_uT": float(np.sqrt(np.mean(res.rms_T**2)) * 1e6)}


def n_scenarios(cfg: BenchConfig) -> int:
    """How many scenarios :func:`effect_contributions` runs on ``cfg``: every effect, noise + ADC
    only, and each other effect alone and left out."""
    return 2 + 2 * len(cfg.sim.effects.enabled - BASE)


def effect_contributions(cfg: BenchConfig, plan: Plan,
                         progress: Callable[[str], None] | None = None) -> list[dict]:
    """Rows: scenario name, effects on, and the dipole-LM error summaries."""
    if cfg.sim is None:
        raise ValueError("effect contributions need a simulated bench")
    full = cfg.sim.effects
    params = full.params
    rows = []

    def go(name: str, enabled: set[str]) -> None:
        if progress:
            progress(name)
        r = run_scenario(cfg, plan, replace(full, enabled=set(enabled), params=params))
        rows.append({"scenario": name, "effects": sorted(enabled), **r})

    go("all effects", full.enabled)
    go("noise + ADC only", full.enabled & BASE)
    others = sorted(full.enabled - BASE)
    for e in others:
        go(f"only {e}", (full.enabled & BASE) | {e})
    for e in others:
        go(f"all but {e}", full.enabled - {e})
    return rows


def effects_document(cfg: BenchConfig, plan: Plan, rows: list[dict], bench_path: str | os.PathLike,
                     plan_path: str | os.PathLike) -> dict:
    """The ``calib bench effects --json`` document (``pirnet-effects/1``, docs/outputs.md):
    the bench and plan by name, as given and by the sha256 of their files, and the rows of
    :func:`effect_contributions`."""
    return {"schema": SCHEMA, "bench": cfg.name, "bench_file": os.fspath(bench_path),
            "bench_sha256": sha256_file(bench_path), "plan": plan.name, "plan_file": os.fspath(plan_path),
            "plan_sha256": sha256_file(plan_path), "rows": rows}


def markdown_table(rows: list[dict]) -> str:
    lines = ["| scenario | position error (mm) | orientation error (°) | residual RMS (µT) |",
             "|---|---|---|---|"]
    for r in rows:
        p, o = r["pos_err_mm"], r["ori_err_deg"]
        lines.append(f"| {r['scenario']} | {p['mean']:.2f} ± {p['std']:.2f} | "
                     f"{o['mean']:.2f} ± {o['std']:.2f} | {r['residual_rms_uT']:.2f} |")
    return "\n".join(lines)
