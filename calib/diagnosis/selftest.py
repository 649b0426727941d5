"""`calib diagnose --self-test`: the diagnosis, run blind on data whose effect is withheld.

For every catalog effect and several pairs, a dataset is simulated with that effect at a
random realistic size (and position, where it has one) and nothing else unusual — sensor
noise, the ADC, the geomagnetic field removed by background captures. The plant's effects
carry the catalog's names, and the effects table (:mod:`calib.sim.effects`) says which
catalog effects a case's plant effects are. The diagnosis must select those (or a declared
confound of them) and shrink the held-out residual to within 1.5× the floor. Negative
cases: noise only must select nothing; an effect outside the catalog (a cross-axis
non-linearity of the sensors) must be reported as significant and unexplained. Sizes are
drawn from the case's seed, so no case is tuned to one value.

Cases of the other kind of bench (``kind = "patch"``: procedures/bench/sim-patch16.toml and
plans/patch-63.toml — a 4 × 4 patch, a solid cylinder 25–60 mm away, one reading per
configuration, a tracker error of 0.21 mm per axis that the file does not declare) must
also estimate the tracker's error within 30 %, leave a held-out residual within 1.3× of what
the plant's true physics leaves (:func:`truth_residual_rms`), and report no unexplained
remainder: what is left is the tracker's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from calib.config.bench import BenchConfig, load_bench
from calib.config.loader import PROCEDURES_DIR
from calib.config.plan import Plan, grid_plan_poses, load_plan
from calib.config.sim import EffectConfig
from calib.diagnosis.engine import diagnose
from calib.sim.effects import FLOOR, catalog_effects, outside_catalog
from calib.sim.simulate import simulate_dataset
from pirnet.geometry import MagnetSpec

BASE = FLOOR | {"background"}  # the geomagnetic field, removed by background captures
PASS_FLOOR_RATIO = 1.5
PASS_TRUTH_RATIO = 1.3  # patch cases: held-out residual / the true physics' residual
PASS_TRACKER = 0.3  # patch cases: |σ_t estimated / σ_t true − 1|
PATCH_BENCH = PROCEDURES_DIR / "bench" / "sim-patch16.toml"
PATCH_PLAN = PROCEDURES_DIR / "plans" / "patch-63.toml"


@dataclass
class Case:
    """A simulated dataset with the plant effects ``plant`` on top of :data:`BASE`; what the
    diagnosis must find follows from the effects table (:mod:`calib.sim.effects`)."""

    name: str
    plant: dict[str, dict]  # plant effect -> parameters
    background: bool = True
    magnet: MagnetSpec | None = None
    z_range: tuple[float, float] = (0.06, 0.14)
    kind: str = "bench"  # "bench": ours (bursts, pose_std recorded); "patch": the other kind

    @property
    def expect(self) -> tuple[str, ...]:
        """The catalog effects that must be found ((): nothing)."""
        return catalog_effects(self.plant)

    @property
    def unexplained(self) -> bool:
        """The case's effect is outside the catalog: it must be reported as unexplained."""
        return bool(outside_catalog(self.plant))


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def cases(seed: int = 0, run_hours: float = 0.25) -> list[Case]:
    """The cases, sizes drawn from ``seed``; ``run_hours`` is the simulated run's length (the
    temperature ramp is drawn as a total change of 8–16 K over it: a run through part of the
    clinically relevant 20–40 °C range; smaller drifts stay within the floor)."""
    rng = np.random.default_rng(seed)
    ramp = lambda: {"rate_C_per_h": _u(rng, 8.0, 16.0) / run_hours, "offset_tempco_T_per_K": 0.0}  # noqa: E731
    sign = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
    # a steel part beside or under the array, where a bracket or a table screw would be
    ang = _u(rng, 0.0, 2.0 * np.pi)
    rad = _u(rng, 0.12, 0.16)
    around = [rad * float(np.cos(ang)), rad * float(np.sin(ang)), _u(rng, -0.03, -0.01)]
    d = _u(rng, 0.004, 0.006)
    cyl = MagnetSpec("cylinder", d, 0.0, _u(rng, 2.8, 3.5) * d, grade="N45")
    out = [
        Case("noise only", {}),
        Case("background", {"background": {"field_T": (rng.normal(size=3) * 3e-5).tolist()}},
             background=False),
        Case("sensor_offset", {"sensor_offset": {"sigma_T": _u(rng, 2e-6, 8e-6)}}, background=False),
        Case("sensor_gain", {"sensor_gain": {"sigma": _u(rng, 0.015, 0.05)}}),
        Case("sensor_misalignment", {"sensor_misalignment": {"sigma_deg": _u(rng, 0.5, 2.0)}}),
        Case("sensor_position", {"sensor_position": {"sigma_m": _u(rng, 2e-4, 6e-4)}}),
        Case("array_pose", {"array_pose": {"sigma_m": _u(rng, 3e-4, 1e-3), "sigma_deg": _u(rng, 0.2, 0.6)}}),
        Case("moment_scale", {"moment_scale": {"sigma": 0.0, "value": sign() * _u(rng, 0.015, 0.05)}}),
        Case("magnet_offset", {"magnet_offset": {"sigma_m": _u(rng, 3e-4, 1e-3)}}),
        Case("magnetization_tilt", {"magnetization_tilt": {"angle_deg": _u(rng, 1.0, 6.0)}}),
        Case("finite_size", {"finite_size": {}}, magnet=cyl, z_range=(0.04, 0.10)),
        Case("ferromagnetic", {"ferromagnetic": {"position_m": around, "volume_m3": _u(rng, 2e-6, 8e-6)}}),
        Case("saturation", {"saturation": {"knee": _u(rng, 0.05, 0.2)}}),
        Case("temperature_drift", {"temperature_drift": ramp()}),
        Case("sensor_gain + magnetization_tilt",
             {"sensor_gain": {"sigma": _u(rng, 0.015, 0.05)},
              "magnetization_tilt": {"angle_deg": _u(rng, 1.0, 6.0)}}),
        Case("moment_scale + ferromagnetic",
             {"moment_scale": {"sigma": 0.0, "value": sign() * _u(rng, 0.015, 0.05)},
              "ferromagnetic": {"position_m": around, "volume_m3": _u(rng, 2e-6, 8e-6)}}),
        Case("array_pose + temperature_drift",
             {"array_pose": {"sigma_m": _u(rng, 3e-4, 1e-3), "sigma_deg": _u(rng, 0.2, 0.6)},
              "temperature_drift": ramp()}),
        Case("outside the catalog: cross-axis non-linearity",
             {"cross_axis_nonlinearity": {"coefficient": _u(rng, 0.05, 0.15)}}),
        # the other kind of bench: single readings, near field, undeclared tracker error
        Case("patch: noise only", {}, kind="patch"),
        Case("patch: sensor_gain", {"sensor_gain": {"sigma": _u(rng, 0.015, 0.03)}}, kind="patch"),
        Case("patch: moment_scale", {"moment_scale": {"sigma": 0.0, "value": sign() * _u(rng, 0.02, 0.04)}},
             kind="patch"),
    ]
    return out


def _plan(case: Case, quick: bool) -> Plan:
    if case.kind == "patch":
        plan = load_plan(PATCH_PLAN)
        if quick:  # 45 configurations: 3 × 3 positions at 5 heights
            plan = replace(plan, poses=grid_plan_poses((-0.02, 0.02, 3), (-0.02, 0.02, 3), (0.025, 0.06, 5), 1,
                                                       (30.0, 150.0), seed=63))
        return plan
    n_xy = 5 if quick else 6
    poses = grid_plan_poses((-0.08, 0.08, n_xy), (-0.08, 0.08, n_xy), (*case.z_range, 4), 1 if quick else 2,
                            (30.0, 150.0), seed=11)
    return Plan("self-test", poses, samples_per_config=10 if quick else 25, settle_s=0.1,
                background=("before", "after") if case.background else (), background_samples=20)


def _bench(case: Case, base: BenchConfig, seed: int) -> BenchConfig:
    enabled = set(BASE) | set(case.plant)
    effects = EffectConfig(enabled, case.plant)
    sim = replace(base.sim, seed=seed, effects=effects)
    return replace(base, sim=sim, magnet=case.magnet or base.magnet)


def run_case(case: Case, tmp_dir, *, seed: int, quick: bool = False) -> dict:
    import os

    cfg = _bench(case, load_bench(PATCH_BENCH) if case.kind == "patch" else load_bench(), seed)
    plan = _plan(case, quick)
    path = os.path.join(tmp_dir, f"case-{seed}.h5")
    simulate_dataset(path, cfg, plan, seed=seed, overwrite=True)
    from calib.data.dataset import read_dataset

    res = diagnose(read_dataset(path), seed=seed)
    r = res.report
    sel = r["selected"]
    from calib.diagnosis.selection import SEPARATE

    conf = {e["name"]: set(e["confounded_with"]) for e in r["effects"]}
    for pair in SEPARATE:  # the declared confounds count as well
        a, b = tuple(pair)
        conf.setdefault(a, set()).add(b)
        conf.setdefault(b, set()).add(a)
    found = all(any(s == x or s in conf.get(x, ()) for s in sel) for x in case.expect)
    allowed = set(case.expect) | set().union(*[conf.get(x, set()) for x in case.expect])
    spurious = [s for s in sel if s not in allowed]
    ratio = r["unexplained"]["ratio_to_floor"]
    truth = truth_residual_rms(cfg, seed, res.data)
    to_truth = r["final"]["heldout_rms_after_T"] / truth
    trk_true = tracker_sigma_true(cfg)
    trk = r["tracker_sigma_m"]["value"]
    trk_err = abs(trk / trk_true - 1.0) if trk is not None and trk_true > 0 else None
    if case.unexplained:
        passed = bool(r["unexplained"]["significant"])
        verdict = "reported unexplained" if passed else "missed: not reported as unexplained"
    elif not case.expect:
        passed = not sel and not r["unexplained"]["significant"]
        verdict = "nothing selected" if passed else f"selected {sel}"
    else:
        passed = found and not spurious and ratio <= PASS_FLOOR_RATIO
        verdict = ("ok" if passed else
                   "; ".join(x for x in [None if found else f"did not find {list(case.expect)}",
                                         f"spurious {spurious}" if spurious else None,
                                         f"residual {ratio:.2f}× floor" if ratio > PASS_FLOOR_RATIO else None] if x))
    if case.kind == "patch":
        extra = [f"tracker σ off by {trk_err * 100:.0f} %" if trk_err is None or trk_err > PASS_TRACKER else None,
                 f"residual {to_truth:.2f}× the true physics'" if to_truth > PASS_TRUTH_RATIO else None,
                 "remainder reported unexplained" if r["unexplained"]["significant"] else None]
        extra = [x for x in extra if x]
        if extra:
            passed = False
            verdict = "; ".join(([] if verdict in ("ok", "nothing selected") else [verdict]) + extra)
    return {"case": case.name, "expect": list(case.expect), "selected": sel, "passed": bool(passed),
            "ratio_to_floor": ratio, "unexplained_significant": r["unexplained"]["significant"],
            "ratio_to_truth": to_truth, "kind": case.kind,
            "tracker_sigma_m": trk, "tracker_sigma_true_m": trk_true, "tracker_source": r["tracker_sigma_m"]["source"],
            "pose_error_before_mm": r["final"]["pose_error_before_mm"]["mean"],
            "pose_error_after_mm": r["final"]["pose_error_after_mm"]["mean"],
            "sizes": case.plant, "verdict": verdict, "seed": seed}


def tracker_sigma_true(cfg: BenchConfig) -> float:
    """The simulated tracker's position error per axis of a recorded pose (m): its noise per
    sample over √(the samples averaged), as :func:`calib.sim.simulate.simulate_dataset`
    records it."""
    return cfg.sim.tracker_noise_m / np.sqrt(2 * cfg.collect.tracker_window)


def truth_residual_rms(cfg: BenchConfig, seed: int, d) -> float:
    """RMS of what a perfect model leaves on the diagnosis data ``d`` of a dataset simulated
    from ``cfg`` with ``seed``: the plant's true physics through the effects table
    (:func:`calib.sim.effects.catalog_physics`) at the recorded poses, minus the burst
    means — the sensor noise and the tracker's error. The background and the sensor offsets
    are left out: the background capture removes them."""
    from calib.bench.connect import make_plant
    from calib.sim.effects import catalog_physics

    plant = make_plant(replace(cfg, sim=replace(cfg.sim, seed=seed)))
    truth = catalog_physics(plant)
    truth = truth.with_params({k: v for k, v in truth.params.items() if k not in ("background", "sensor_offset")})
    r = truth.predict(d.pose, d.ctx) - d.B
    return float(np.sqrt(np.mean(r[d.w > 0] ** 2)))


def run_self_test(*, seed: int = 0, quick: bool = False, only: list[str] | None = None,
                  progress=None) -> list[dict]:
    import tempfile

    from calib.sim.simulate import CADENCE_S

    n_cfg = _plan(Case("", {}), quick).n_configs
    # each case's seed is its place in the full list, so a case alone reproduces itself
    todo = [(i, c) for i, c in enumerate(cases(seed, n_cfg * CADENCE_S / 3600.0))
            if only is None or c.name in only]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (i, case) in enumerate(todo):
            if progress:
                progress(k, len(todo), case.name)
            rows.append(run_case(case, tmp, seed=seed * 1000 + i + 1, quick=quick))
    if progress:
        progress(len(todo), len(todo), "done")
    return rows


def print_table(rows: list[dict], console) -> None:
    from rich.table import Table

    t = Table(title="diagnosis self-test")
    for col in ("case", "selected", "left / floor", "pose error (mm)", "result"):
        t.add_column(col)
    for r in rows:
        t.add_row(r["case"], ", ".join(r["selected"]) or "—", f"{r['ratio_to_floor']:.2f}",
                  f"{r['pose_error_before_mm']:.3f} → {r['pose_error_after_mm']:.3f}",
                  ("[green]pass[/] " if r["passed"] else "[red]FAIL[/] ") + r["verdict"])
    console.print(t)
    n = sum(r["passed"] for r in rows)
    console.print(f"{n} passed, {len(rows) - n} failed")
