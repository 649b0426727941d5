"""`calib study few-shot`: the paper's data-efficiency study (Fig. 6) and ablation (Table III)
on the simulated bench.

One physical bench: the training run (by default ``paper-288``) and the test run
(``test-120``, a grid that shares no position with the training plan) are simulated from the
same bench config and seed, i.e. the same hidden plant truth. Every model is scored on the
test run's burst means against the recorded (tracker) poses:

* the point-dipole LM (the baseline, "0 % / no model");
* PIRNet: pretrained on the simulation corpus (``plain``, the paper's, and ``randomized``),
  fine-tuned on the settings' fractions of the training configurations (``spread`` subsets,
  part of each held out to validate), and used in the loop: ``lm.solve(PIRNetModel, B)``;
  field residual RMS at the recorded poses before and after correction;
* the data-driven ResNet baseline trained from scratch on the same subsets (direct pose
  regression);
* the ablation variants (no physics branch, no gated fusion, no L_p-div), each pretrained
  and fine-tuned like the full model at one fraction;
* the diagnosed physics as the base: at each fraction, ``calib diagnose`` on the subset's
  configurations only, LM on that physics, and PIRNet fine-tuned on the same subset to
  learn what the diagnosis left unexplained — on the study's bench and on
  ``sim-unmodelled.toml`` (the same bench plus an effect outside the diagnosis' catalog).
  These rows are scored against the poses re-registered with the subset's diagnosed
  registration (magnet offset, magnetic axis), as ``calib localize --physics`` scores.

Writes ``<work>/few-shot.json`` (schema ``pirnet-few-shot/1``, docs/outputs.md: the bench
and plan files and their sha256, every number, the settings, the runs' sizes and sha256 and
the timings), the figure, and the Markdown section of ``docs/results.md`` between
``<!-- few-shot study -->`` and ``<!-- /few-shot study -->`` (the rest of the file is left as
it is). The figure's and the section's prose take every number from the run.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import PROCEDURES_DIR
from calib.config.plan import DEFAULT_PLAN, Plan, load_plan
from calib.data.dataset import read_dataset
from calib.data.files import TEXT_KINDS, atomic_path, prepare_outputs, require_kind, sha256_file, write_json, write_text
from calib.data.subsets import Subset, select
from calib.diagnosis.engine import diagnose
from calib.errors import UserError
from calib.learning.evaluation import evaluate_pirnet
from calib.learning.pretrain import pretrain, source_from_bench
from calib.learning.resnet_baseline import RESNET_DEFAULTS, evaluate_resnet, train_resnet
from calib.learning.tuning import FINETUNE_DEFAULTS, PAPER_LAMBDA_PDIV, Prepared, finetune, pirnet_model, prepare
from calib.sim.simulate import simulate_dataset
from pirnet.network import NetConfig

TEST_PLAN = PROCEDURES_DIR / "plans" / "test-120.toml"
UNMODELLED_BENCH = PROCEDURES_DIR / "bench" / "sim-unmodelled.toml"
SCHEMA = "pirnet-few-shot/1"  # <work>/few-shot.json
MARK_BEGIN = "<!-- few-shot study -->"
MARK_END = "<!-- /few-shot study -->"


@dataclass
class StudySettings:
    bench: str = str(DEFAULT_BENCH)
    train_plan: str = str(DEFAULT_PLAN)
    test_plan: str = str(TEST_PLAN)
    seed: int | None = None  # plant seed; None: the bench's
    fractions: tuple = (0.05, 0.1, 0.2, 0.5, 1.0)
    randomized_fractions: tuple = (0.05, 0.2)  # the randomized prior is fine-tuned at these
    ablation_fraction: float = 0.2
    ablations: tuple = ("no-physics", "no-gate", "no-pdiv", "no-kernel")
    ablation_seeds: tuple = (0, 1, 2)  # each variant: initialisation and minibatch order
    physics_fractions: tuple = (0.05, 0.1, 0.2, 0.5)  # diagnosed physics as the base
    unmodelled_bench: str | None = str(UNMODELLED_BENCH)
    unmodelled_fractions: tuple = (0.1, 0.2, 1.0)
    strategy: str = "spread"
    subset_seed: int = 0
    val_fraction: float = 0.2
    pretrain_epochs: int = 4
    corpus_size: int | None = None
    kernel_channels: bool = True
    # the paper's protocol, λ = 0.1 (the ablation's no-pdiv variant is the one without it)
    finetune: dict = field(default_factory=lambda: replace(FINETUNE_DEFAULTS, lambda_pdiv=PAPER_LAMBDA_PDIV).to_dict())
    resnet: dict = field(default_factory=lambda: RESNET_DEFAULTS.to_dict())
    loop_dtype: str = "float32"  # the network inside LM; B_sim and the sum stay float64
    threads: int = 1
    quick: bool = False

    @classmethod
    def quick_settings(cls, **kw) -> StudySettings:
        ft = replace(FINETUNE_DEFAULTS, lambda_pdiv=PAPER_LAMBDA_PDIV, epochs=300, max_time_s=20.0,
                     patience=60).to_dict()
        rn = replace(RESNET_DEFAULTS, epochs=60, max_time_s=25.0, patience=15).to_dict()
        base = dict(fractions=(0.05, 0.2, 1.0), randomized_fractions=(0.2,), pretrain_epochs=1,
                    corpus_size=12000, finetune=ft, resnet=rn, physics_fractions=(0.2,),
                    unmodelled_fractions=(0.2,), ablations=("no-physics",), ablation_seeds=(0,),
                    quick=True)
        base.update(kw)
        return cls(**base)


Log = Callable[[str], None]


def _tc(d: dict):
    from pirnet.training import TrainConfig

    return TrainConfig(**d)


def _row(ev: dict) -> dict:
    out = {k: ev[k] for k in ("field_rms_uT_before", "field_rms_uT_after") if k in ev}
    for k in ("pos_err_mm", "ori_err_deg"):
        if k in ev:
            out[k] = {"mean": ev[k]["mean"], "std": ev[k]["std"], "median": ev[k]["median"],
                      "p95": ev[k]["p95"]}
    for k in ("converged_fraction", "lm_seconds", "median_iterations"):
        if k in ev:
            out[k] = ev[k]
    return out


def few_shot_study(st: StudySettings, work: str | os.PathLike, figure: str | os.PathLike,
                   results_md: str | os.PathLike | None = None, command: str = "calib study few-shot", *,
                   log: Log = print, overwrite: bool = False) -> dict:
    """``calib study few-shot``: the study (:func:`run_study`) into ``work``, its figure, and
    (``results_md``) the Markdown section of that file, headed by ``command``. Every output
    is checked before the study starts (:func:`study_outputs`): an existing one is replaced
    only with ``overwrite`` (``--overwrite``)."""
    figure = Path(figure)
    load_bench(st.bench)  # the inputs before the outputs
    check_results_section(results_md, overwrite)
    prepare_outputs(study_outputs(st, work, figure), overwrite=overwrite)
    res = run_study(st, work, log=log)
    plot(res, figure)
    if results_md is not None:
        write_section(results_md, markdown(res, os.path.relpath(figure, Path(results_md).parent), command))
    return res


def study_outputs(st: StudySettings, work: str | os.PathLike, figure: str | os.PathLike) -> list[tuple[Path, str]]:
    """Every file the study writes, with the option it comes from: the figure, and in
    ``work`` the simulated runs and few-shot.json."""
    work = Path(work)
    runs = ["train.h5", "test.h5"]
    if st.unmodelled_bench and st.unmodelled_fractions:
        runs += ["train-unmodelled.h5", "test-unmodelled.h5"]
    return [(Path(figure), "--figure"), *((work / n, "--work") for n in (*runs, "few-shot.json"))]


def check_results_section(results_md: str | os.PathLike | None, overwrite: bool) -> None:
    """The Markdown file whose few-shot section the study writes: one that has the section
    already is rewritten only with ``overwrite``; a folder is refused."""
    if results_md is None:
        return
    p = Path(results_md)
    if p.is_dir():
        raise UserError(f"--results {results_md}: is a folder; give a Markdown file")
    if p.exists():
        require_kind(p, TEXT_KINDS, "a Markdown file", f"--results {results_md}", UserError)
    if not overwrite and p.is_file() and MARK_BEGIN in p.read_text(encoding="utf-8", errors="replace"):
        raise UserError(f"--results {results_md}: has a few-shot section already; pass --overwrite to replace it")


def study_inputs(st: StudySettings) -> dict:
    """The head of few-shot.json: its schema and the files the study reads — the bench, the
    training and test plans, the unmodelled bench (when its rows are run) — each as given
    (``<role>_file``) and by its sha256 (``<role>_sha256``)."""
    files = {"bench": st.bench, "train_plan": st.train_plan, "test_plan": st.test_plan}
    if st.unmodelled_bench and st.unmodelled_fractions:
        files["unmodelled_bench"] = st.unmodelled_bench
    out: dict = {"schema": SCHEMA}
    for role, path in files.items():
        out[f"{role}_file"], out[f"{role}_sha256"] = os.fspath(path), sha256_file(path)
    return out


def _run_size(plan: Plan, path: str | os.PathLike) -> dict:
    """A simulated run of the study: its plan and size, its file and that file's sha256."""
    return {"plan": plan.name, "n_configs": plan.n_configs, "samples_per_config": plan.samples_per_config,
            "dataset": os.fspath(path), "dataset_sha256": sha256_file(path)}


def run_study(st: StudySettings, work: str | os.PathLike, *, log: Log = print) -> dict:
    """Every model of the study, scored on the test run; the result is also written to
    ``<work>/few-shot.json``."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, st.threads))
    t_all = time.perf_counter()
    head = study_inputs(st)
    cfg = load_bench(st.bench)
    if cfg.kind != "sim":
        raise ValueError(f"{st.bench}: the study needs a simulated bench")
    seed = cfg.sim.seed if st.seed is None else st.seed
    train_path, test_path = work / "train.h5", work / "test.h5"
    train_plan, test_plan = load_plan(st.train_plan), load_plan(st.test_plan)
    log(f"simulating {st.train_plan} and {st.test_plan} (plant seed {seed})")
    simulate_dataset(str(train_path), cfg, train_plan, seed=seed, overwrite=True)
    simulate_dataset(str(test_path), cfg, test_plan, seed=seed, overwrite=True)
    tr_ds, te_ds = read_dataset(str(train_path)), read_dataset(str(test_path))
    tr: Prepared = prepare(tr_ds)
    te: Prepared = prepare(te_ds)
    dtype = torch.float64 if st.loop_dtype == "float64" else torch.float32
    effects = cfg.sim.effects
    res: dict = {**head, "settings": asdict(st), "seed": seed, "machine": _machine(), "timings_s": {},
                 "train_run": _run_size(train_plan, train_path), "test_run": _run_size(test_plan, test_path),
                 "magnetization_tilt_deg": (effects["magnetization_tilt"]["angle_deg"]
                                            if effects.on("magnetization_tilt") else None)}
    base = evaluate_pirnet(None, te)
    res["dipole"] = _row(base)
    log(f"dipole LM on the test run: {base['pos_err_mm']['mean']:.2f} ± {base['pos_err_mm']['std']:.2f} mm, "
        f"{base['ori_err_deg']['mean']:.2f} ± {base['ori_err_deg']['std']:.2f}°")
    src = source_from_bench(st.bench)
    subsets: dict[float, Subset] = {}
    for f in sorted(set(st.fractions) | set(st.randomized_fractions) | {st.ablation_fraction}
                    | set(st.physics_fractions) | set(st.unmodelled_fractions)):
        t, v = select(tr.pose, f, st.strategy, st.subset_seed, st.val_fraction)
        subsets[f] = Subset(t, v, tr.n_configs, st.strategy, f, st.subset_seed, st.val_fraction,
                            str(train_path))
    ft_cfg, rn_cfg = _tc(st.finetune), _tc(st.resnet)

    def pre(corpus: str, variant: str, seed: int = 0):
        from pirnet.pirnet_model import Checkpoint

        log(f"pretraining {variant} on the {corpus} corpus" + (f" (seed {seed})" if seed else ""))
        kernel = st.kernel_channels and variant != "no-kernel"
        p = pretrain(src, corpus=corpus, variant="full" if variant == "no-kernel" else variant,
                     epochs=st.pretrain_epochs, seed=seed, corpus_size=st.corpus_size,
                     net_config=NetConfig(grid_shape=tuple(cfg.array.grid_shape),
                                          variant="full" if variant == "no-kernel" else variant,
                                          kernel_channels=kernel))
        res["timings_s"][f"pretrain {variant} {corpus}" + (f" seed {seed}" if seed else "")] = p.seconds
        return Checkpoint("pirnet", p.net, p.net_config, p.scaling, src.array, src.magnet,
                          {"corpus": p.corpus_info}, None), p

    nets: dict = {}

    def tune_and_score(ck, f: float, label: str, seed: int = 0) -> dict:
        if f == 0.0:
            net, secs, best = ck.net, 0.0, 0
        else:
            ft = finetune(ck, tr, subsets[f], replace(ft_cfg, seed=seed) if seed else ft_cfg)
            net, secs, best = ft.net, ft.seconds, ft.log.best_epoch
        nets[label, f] = (net, ck)
        t0 = time.perf_counter()
        ev = evaluate_pirnet(pirnet_model(net, ck, te, dtype), te)
        row = _row(ev)
        row.update({"fraction": f, "n_train": len(subsets[f].train) if f else 0,
                    "n_val": len(subsets[f].val) if f else 0, "finetune_s": secs, "best_epoch": best,
                    "eval_s": time.perf_counter() - t0})
        log(f"{label} at {f * 100:g} %: field {row['field_rms_uT_before']:.2f} → {row['field_rms_uT_after']:.2f} µT, "
            f"{row['pos_err_mm']['mean']:.2f} ± {row['pos_err_mm']['std']:.2f} mm, "
            f"{row['ori_err_deg']['mean']:.2f} ± {row['ori_err_deg']['std']:.2f}° (fine-tune {secs:.0f} s)")
        return row

    curves: dict[str, list] = {}
    for corpus, fracs in (("plain", st.fractions), ("randomized", st.randomized_fractions)):
        ck, _ = pre(corpus, "full")
        curves[f"pirnet-{corpus}"] = [tune_and_score(ck, f, f"PIRNet ({corpus} prior)")
                                      for f in (0.0, *fracs)]
        if corpus == "plain":
            plain_ck = ck
    res["pirnet"] = curves
    # the study runs the network in float32 inside LM; check one model in float64
    key = next(((lab, f) for (lab, f) in nets if "plain" in lab and f == st.ablation_fraction), None)
    if key is not None and dtype != torch.float64:
        net, ck = nets[key]
        ev = _row(evaluate_pirnet(pirnet_model(net, ck, te, torch.float64), te))
        res["float64_check"] = {"fraction": key[1], "float64": ev,
                                "float32": next(r for r in curves["pirnet-plain"] if r["fraction"] == key[1])}
        log(f"float64 check at {key[1] * 100:g} %: {ev['pos_err_mm']['mean']:.3f} mm, {ev['ori_err_deg']['mean']:.3f}°")
    rn_rows = []
    for f in st.fractions:
        net, lg, secs = train_resnet(tr, subsets[f], plain_ck.scaling, rn_cfg)
        ev = evaluate_resnet(net, plain_ck.scaling, te)
        row = _row(ev)
        row.update({"fraction": f, "n_train": len(subsets[f].train), "n_val": len(subsets[f].val),
                    "train_s": secs, "best_epoch": lg.best_epoch, "stopped": lg.stopped})
        log(f"ResNet at {f * 100:g} %: {row['pos_err_mm']['mean']:.2f} ± {row['pos_err_mm']['std']:.2f} mm, "
            f"{row['ori_err_deg']['mean']:.2f} ± {row['ori_err_deg']['std']:.2f}° (train {secs:.0f} s)")
        rn_rows.append(row)
    res["resnet"] = rn_rows
    # the easier protocol: poses it has seen. Every configuration's first readings are
    # trained on; the validation configurations' last readings stop early, and the training
    # configurations' last readings (never trained on) are scored
    full = subsets[max(st.fractions)]
    n_s = tr.B.shape[1]
    cut = slice(0, max(1, int(round(0.8 * n_s)))), slice(max(1, int(round(0.8 * n_s))), n_s)
    seen = Subset(sorted(full.train + full.val), full.val, tr.n_configs, full.strategy, full.fraction,
                  full.seed, full.val_fraction)
    net, lg, secs = train_resnet(tr, seen, plain_ck.scaling, rn_cfg, readings=cut[0], val_readings=cut[1])
    ev = _row(evaluate_resnet(net, plain_ck.scaling, tr, full.train, readings=cut[1]))
    ev.update({"fraction": full.fraction, "train_readings": [cut[0].start, cut[0].stop],
               "scored_readings": [cut[1].start, cut[1].stop], "n_scored": len(full.train), "train_s": secs,
               "best_epoch": lg.best_epoch})
    res["resnet_seen_poses"] = ev
    log(f"ResNet scored on unseen readings of seen poses: {ev['pos_err_mm']['mean']:.2f} mm, "
        f"{ev['ori_err_deg']['mean']:.2f}°")
    # each variant with several seeds (initialisation and minibatch order): one run says
    # little when variants differ by less than a run-to-run spread
    abl: dict[str, list] = {}
    for v in ("full", *st.ablations):
        abl[v] = []
        for sd in st.ablation_seeds:
            if v == "full" and sd == 0:
                abl[v].append(next(r for r in curves["pirnet-plain"] if r["fraction"] == st.ablation_fraction))
                continue
            ck, _ = pre("plain", v, sd)
            abl[v].append({**tune_and_score(ck, st.ablation_fraction, f"PIRNet {v} seed {sd}", sd), "seed": sd})
    res["ablation"] = abl

    def physics_rows(train_ds, test_ds, fractions, label: str) -> list[dict]:
        rows = []
        for f in fractions:
            sub = subsets[f]
            t0 = time.perf_counter()
            dg = diagnose(train_ds.take(sub.configs))
            d_s = time.perf_counter() - t0
            rep = dg.report
            p_tr, p_te = prepare(train_ds, dg.physics), prepare(test_ds, dg.physics)
            alone = evaluate_pirnet(None, p_te)
            ft = finetune(plain_ck, p_tr, sub, ft_cfg)
            ev = evaluate_pirnet(pirnet_model(ft.net, plain_ck, p_te, dtype), p_te)
            row = {"fraction": f, "n_train": len(sub.train), "n_val": len(sub.val),
                   "selected": rep["selected"], "diagnose_s": d_s,
                   "unexplained_ratio_to_floor": rep["unexplained"]["ratio_to_floor"],
                   "notes": p_te.notes, "dipole": alone.get("dipole"), "physics": _row(alone),
                   "physics_pirnet": {**_row(ev), "finetune_s": ft.seconds, "best_epoch": ft.log.best_epoch}}
            pp = row["physics_pirnet"]
            log(f"{label} at {f * 100:g} %: diagnosed {', '.join(rep['selected']) or 'nothing'} ({d_s:.0f} s); "
                f"physics LM {row['physics']['pos_err_mm']['mean']:.3f} mm, {row['physics']['ori_err_deg']['mean']:.3f}°; "
                f"+ PIRNet {pp['pos_err_mm']['mean']:.3f} mm, {pp['ori_err_deg']['mean']:.3f}° "
                f"(field {pp['field_rms_uT_before']:.3f} → {pp['field_rms_uT_after']:.3f} µT)")
            rows.append(row)
        return rows

    res["physics_base"] = {"bench": st.bench, "dipole": res["dipole"],
                           "rows": physics_rows(tr_ds, te_ds, st.physics_fractions, "diagnosed physics")}
    if st.unmodelled_bench and st.unmodelled_fractions:
        ucfg = load_bench(st.unmodelled_bench)
        u_tr, u_te = work / "train-unmodelled.h5", work / "test-unmodelled.h5"
        log(f"simulating {Path(st.unmodelled_bench).name} (plant seed {seed})")
        simulate_dataset(str(u_tr), ucfg, train_plan, seed=seed, overwrite=True)
        simulate_dataset(str(u_te), ucfg, test_plan, seed=seed, overwrite=True)
        utr_ds, ute_ds = read_dataset(str(u_tr)), read_dataset(str(u_te))
        u_train, u_test = prepare(utr_ds), prepare(ute_ds)  # PIRNet on the dipole, recorded poses
        dip = _row(evaluate_pirnet(None, u_test))
        pir = []
        for f in st.unmodelled_fractions:
            ft = finetune(plain_ck, u_train, subsets[f], ft_cfg)
            ev = _row(evaluate_pirnet(pirnet_model(ft.net, plain_ck, u_test, dtype), u_test))
            ev.update({"fraction": f, "finetune_s": ft.seconds, "best_epoch": ft.log.best_epoch})
            pir.append(ev)
        res["physics_base_unmodelled"] = {
            "bench": st.unmodelled_bench, "train_run": _run_size(train_plan, u_tr),
            "test_run": _run_size(test_plan, u_te), "dipole": dip, "pirnet": pir,
            "rows": physics_rows(utr_ds, ute_ds, st.unmodelled_fractions, "unmodelled bench")}
    res["timings_s"]["total"] = time.perf_counter() - t_all
    write_json(work / "few-shot.json", res)
    return res


def _machine() -> dict:
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}


# --------------------------------------------------------------------------------------
# figure and Markdown


#: the paper's §IV-C and Table II (means): PIRNet at 0 and 20 %, its in-the-loop result (Table II)
#: as the 100 % point, and the ResNet at 100 %
PAPER_FIG6 = {"pirnet": {"pos_err_mm": [(0, 1.78), (20, 0.92), (100, 0.69)],
                         "ori_err_deg": [(0, 5.85), (20, 1.42), (100, 0.70)]},
              "resnet": {"pos_err_mm": (100, 1.45), "ori_err_deg": (100, 1.95)}}


def plot(res: dict, path: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def bars(rows, key):  # ±1 std, the lower bar clipped to stay on the log axis
        m = np.array([r[key]["mean"] for r in rows])
        sd = np.array([r[key]["std"] for r in rows])
        return m, np.vstack([np.minimum(sd, 0.9 * m), sd])

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), dpi=120)
    for ax, key, unit in ((axes[0], "pos_err_mm", "position error (mm)"),
                          (axes[1], "ori_err_deg", "orientation error (°)")):
        d = res["dipole"][key]
        ax.axhline(d["mean"], color="grey", ls="--", lw=1, label="dipole LM (no learning)")
        styles = {"pirnet-plain": ("tab:blue", "o", "PIRNet-in-the-Loop (plain prior)"),
                  "pirnet-randomized": ("tab:green", "s", "PIRNet-in-the-Loop (randomized prior)")}
        for name, rows in res["pirnet"].items():
            c, m, lab = styles.get(name, ("k", "x", name))
            x = [r["fraction"] * 100 for r in rows]
            mean, err = bars(rows, key)
            ax.errorbar(x, mean, yerr=err, color=c, marker=m, capsize=3, label=lab)
        pb = res.get("physics_base")
        if pb:
            rows = pb["rows"]
            mean, err = bars([r["physics_pirnet"] for r in rows], key)
            ax.errorbar([r["fraction"] * 100 for r in rows], mean, yerr=err, color="tab:purple", marker="D",
                        capsize=3, label="diagnosed physics + PIRNet (re-registered poses)")
        rows = res["resnet"]
        mean, err = bars(rows, key)
        ax.errorbar([r["fraction"] * 100 for r in rows], mean, yerr=err, color="tab:red", marker="^",
                    capsize=3, label="data-driven ResNet (no physics)")
        px, py = zip(*PAPER_FIG6["pirnet"][key])
        ax.plot(px, py, ls=":", marker="o", mfc="none", color="tab:blue", label="paper: PIRNet (real bench)")
        rx, ry = PAPER_FIG6["resnet"][key]
        ax.plot([rx], [ry], ls="none", marker="^", mfc="none", color="tab:red", label="paper: ResNet, 100 %")
        ax.set_xlabel(f"real configurations used (% of {res['train_run']['n_configs']})")
        ax.set_ylabel(unit)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False)
    fig.suptitle(f"few-shot study on the simulated bench{' (--quick)' if res['settings']['quick'] else ''}: "
                 f"mean ± 1 std over the {res['test_run']['n_configs']} test configurations", fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)


def _pm(s: dict) -> str:
    d = 3 if abs(s["mean"]) < 0.2 else 2  # sub-0.2 figures keep a third digit
    return f"{s['mean']:.{d}f} ± {s['std']:.{d}f}"


def _errors(row: dict) -> str:
    """A row's pose errors in prose: ``a ± b mm, c ± d°``."""
    return f"{_pm(row['pos_err_mm'])} mm, {_pm(row['ori_err_deg'])}°"


def _configs(row: dict) -> str:
    """A row's share of the training configurations: ``20 % (46 + 12)``."""
    return f"{row['fraction'] * 100:g} % ({row['n_train']} + {row['n_val']})"


def _run(res: dict, which: str, note: str = "") -> str:
    """A run in prose: its plan's name and size (configurations × readings each), e.g.
    paper-288 (288 × 50), with ``note`` added inside the brackets."""
    r, plan = res[f"{which}_run"], res["settings"][f"{which}_plan"]
    return f"`{Path(plan).stem}` ({r['n_configs']} × {r['samples_per_config']}{note})"


def markdown(res: dict, figure: str, command: str) -> str:
    st = res["settings"]
    d = res["dipole"]
    n_test = res["test_run"]["n_configs"]
    lines = [MARK_BEGIN, "## Few-shot study and ablation (issue: PIRNet)", "",
             "```bash", command, "```", "",
             f"Simulated bench `{Path(st['bench']).name}` (plant seed {res['seed']}); training run "
             f"{_run(res, 'train')}, test run "
             f"{_run(res, 'test', ', positions not in the training plan, the same hidden truth')}; burst means, errors against the recorded poses. Subsets: `" + st["strategy"] + "`, "
             f"{st['val_fraction'] * 100:g} % of each for early stopping. "
             f"{'**Reduced run (--quick).** ' if st['quick'] else ''}"
             f"Machine: {res['machine']['cpus']} CPUs, torch {res['machine']['torch']}, "
             f"{st['threads']} torch thread(s); total {res['timings_s']['total'] / 60:.1f} min.", "",
             f"![few-shot]({figure})", "",
             "| model | real configs (train + val) | field RMS at the recorded pose (µT) | position error (mm) "
             "| orientation error (°) | training time (s) |",
             "|---|---|---|---|---|---|",
             f"| dipole LM | 0 | {d['field_rms_uT_before']:.2f} | {_pm(d['pos_err_mm'])} | "
             f"{_pm(d['ori_err_deg'])} | — |"]
    names = {"pirnet-plain": "PIRNet-in-the-Loop, plain prior",
             "pirnet-randomized": "PIRNet-in-the-Loop, randomized prior"}
    for key, rows in res["pirnet"].items():
        pt = res["timings_s"].get(f"pretrain full {key.split('-', 1)[1]}", float("nan"))
        for r in rows:
            tt = f"{pt:.0f} pretrain" + (f" + {r['finetune_s']:.0f}" if r["fraction"] else "")
            lines.append(f"| {names.get(key, key)} | {_configs(r)} | "
                         f"{r['field_rms_uT_after']:.2f} | {_pm(r['pos_err_mm'])} | {_pm(r['ori_err_deg'])} | {tt} |")
    for r in res["resnet"]:
        lines.append(f"| data-driven ResNet | {_configs(r)} | — | "
                     f"{_pm(r['pos_err_mm'])} | {_pm(r['ori_err_deg'])} | {r['train_s']:.0f} |")
    rs = res.get("resnet_seen_poses")
    if rs:
        paper_mm = PAPER_FIG6["resnet"]["pos_err_mm"][1]
        lines += ["", f"The ResNet on poses it has seen (the split by reading the paper's {paper_mm:g} mm suggests): "
                      f"trained on readings {rs['train_readings'][0]}–{rs['train_readings'][1] - 1} of all "
                      f"{rs['fraction'] * 100:g} % of the configurations, scored on the burst means "
                      f"of readings {rs['scored_readings'][0]}–{rs['scored_readings'][1] - 1} of {rs['n_scored']} "
                      f"of them: {_errors(rs)} — against "
                      f"{_pm(res['resnet'][-1]['pos_err_mm'])} mm on the test run's new positions."]
    ab = res["ablation"]
    n_seeds = len(next(iter(ab.values())))
    lines += ["", f"Ablation (Table III analogue), every variant pretrained on the plain corpus and "
                  f"fine-tuned on {st['ablation_fraction'] * 100:g} % of the configurations, {n_seeds} seed(s) "
                  "each (initialisation and minibatch order): the mean over the seeds of each run's mean "
                  f"error over the {n_test} test configurations, and in brackets the lowest and highest run:", "",
              "| configuration | field RMS after (µT) | position error (mm) | orientation error (°) |",
              "|---|---|---|---|"]

    def over_seeds(runs, key):
        m = [r[key]["mean"] if isinstance(r[key], dict) else r[key] for r in runs]
        return f"{np.mean(m):.2f} ({min(m):.2f}–{max(m):.2f})" if len(m) > 1 else f"{m[0]:.2f}"

    label = {"full": "full PIRNet", "no-physics": "w/o physics branch", "no-gate": "w/o gated fusion (sum)",
             "no-gate-concat": "w/o gated fusion (concat + conv)", "no-pdiv": "w/o L_p-div",
             "no-kernel": "w/o kernel channels (B_sim only: the paper's input)"}
    for k, runs in ab.items():
        lines.append(f"| {label.get(k, k)} | {over_seeds(runs, 'field_rms_uT_after')} | "
                     f"{over_seeds(runs, 'pos_err_mm')} | {over_seeds(runs, 'ori_err_deg')} |")
    fc = res.get("float64_check")
    if fc:
        lines += ["", f"The network runs in float32 inside LM (B_sim and the sum in float64); the same "
                      f"{fc['fraction'] * 100:g} % model in float64: {_errors(fc['float64'])}."]
    lines += _physics_markdown(res)
    lines += ["", "One run and one seed per row outside the ablation; training times are wall-clock on a shared machine (other "
                  "jobs ran at the same time). What the rows mean, and how much they move between seeds: "
                  "[pirnet.md](pirnet.md#results).", ""]
    return "\n".join(lines)


def _physics_markdown(res: dict) -> list[str]:
    pb = res.get("physics_base")
    if not pb:
        return []
    short = {"magnetization_tilt": "tilt", "sensor_misalignment": "misalignment", "sensor_gain": "gain",
             "sensor_position": "sensor position", "magnet_offset": "magnet offset",
             "sensor_offset": "offset", "moment_scale": "moment", "array_pose": "array pose"}

    def table(rows, extra=None):
        head = ("| real configs (train + val) | diagnosed on the subset | dipole LM | diagnosed physics LM "
                "| physics + PIRNet | field RMS: physics → + PIRNet (µT) |")
        out = [head + (" PIRNet on the dipole (recorded poses) |" if extra else ""),
               "|---|---|---|---|---|---|" + ("---|" if extra else "")]
        for i, r in enumerate(rows):
            pp = r["physics_pirnet"]
            cells = [_configs(r), ", ".join(short.get(e, e) for e in r["selected"]) or "nothing significant",
                     _errors(r["dipole"]) if r["dipole"] else "—", _errors(r["physics"]), _errors(pp),
                     f"{pp['field_rms_uT_before']:.3f} → {pp['field_rms_uT_after']:.3f}"]
            if extra:
                cells.append(_errors(extra[i]))
            out.append("| " + " | ".join(cells) + " |")
        return out

    tilt = res.get("magnetization_tilt_deg")
    lines = ["", "### The diagnosed physics as PIRNet's base", "",
             "At each fraction `calib diagnose` runs on the subset's configurations only; LM on the diagnosed "
             "physics, and PIRNet (the plain prior) fine-tuned on the same subset to learn what the diagnosis "
             "left unexplained (`calib finetune --physics`). These rows are scored against the test poses "
             "re-registered with the subset's diagnosed registration (magnet offset, magnetic axis vs the "
             "tracked body), as `calib localize --physics` scores; the dipole LM column is scored against the "
             "same poses." + (f" The bench's {tilt:g}° magnetisation tilt is a registration error, not a "
                              "field-model error: with the roll unknown no forward model can localize the geometric "
                              "axis better than the tilt, and the PIRNet rows above learn it only through the plan's "
                              "fixed roll convention." if tilt else ""), ""]
    lines += table(pb["rows"])
    pu = res.get("physics_base_unmodelled")
    if pu:
        lines += ["", f"The same on `{Path(pu['bench']).name}`, the bench plus a per-sensor cross-axis "
                      "nonlinearity that the diagnosis has no model for (dipole LM against the recorded poses: "
                      f"{_errors(pu['dipole'])}; the last column is PIRNet on the "
                      "dipole, fine-tuned and scored against the recorded poses as in the tables above):", ""]
        lines += table(pu["rows"], pu["pirnet"])
    return lines


def write_section(results_md: str | os.PathLike, text: str) -> None:
    """Replace (or append) the delimited few-shot section of ``results_md``; nothing else."""
    p = Path(results_md)
    old = p.read_text() if p.exists() else "# Results\n"
    body = text.rstrip("\n")
    if not body.endswith(MARK_END):
        body = body + "\n" + MARK_END
    i, j = old.find(MARK_BEGIN), old.find(MARK_END)
    if i >= 0 and j > i:
        new = old[:i] + body + old[j + len(MARK_END):]
    else:
        new = old.rstrip("\n") + "\n\n" + body + "\n"
    write_text(p, new)
