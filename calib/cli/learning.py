"""The learning's commands: pretrain and fine-tune PIRNet, train the ResNet baseline, build a lookup table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from calib.cli.common import (
    AllowIncomplete,
    MaxSurveyMoveMm,
    _mm,
    _positive_fraction,
    _prepare_outputs,
    _the_dataset,
    _user_errors,
    _whole_runs,
    console,
    out,
    progress_bar,
)
from calib.errors import UserError


@_user_errors
def lut_cmd(
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint (calib finetune); its base is the physics it was fine-tuned on, else the point dipole.")] = None,
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose: alone, the table of the diagnosed physics itself; with --model, it must be the physics the model was fine-tuned on.")] = None,
    grid: Annotated[Path, typer.Option(help="Grid file (procedures/lut/*.toml), or auto[:STEP_MM[,STEP_DEG]]: the model's workspace at 10 mm and 10° (or the steps given; docs/lut.md).")] = Path("procedures/lut/paper.toml"),
    out_path: Annotated[Path | None, typer.Option("--out", help="Table to write (HDF5, pirnet-lut/1); default luts/<model or physics file name>.h5. An unfinished build stays as <out>.partial.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue <out>.partial: compute only the shards it lacks.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing table (or start a partial one again).")] = False,
    ray: Annotated[str | None, typer.Option(help="Run the shards as Ray tasks: 'auto' (attach to or start a local Ray) or a cluster ADDRESS (needs Ray: pip install -e '.\\[cluster]').")] = None,
    batch: Annotated[int | None, typer.Option(min=1, help="Poses per network call (default 256; a resume must use the same).")] = None,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads in this process (default 1: more help only on an idle machine and slow a build many-fold on a busy one, docs/lut.md; --ray auto uses every core, one thread per task).")] = 1,
    workers: Annotated[str, typer.Option(help="Worker processes of this machine for the shards, one thread each: a number (1: in this process), or 'auto' (one per core for a table of at least 200 000 entries left, else 1). The table is the same bit for bit.")] = "auto",
):
    """Build a magnet's PIRNet-LUT (paper §II-C): for every grid pose, the corrected model's field
    solved by the uncorrected dipole LM; the table stores Δp and the orientation quaternion
    (docs/lut.md). Sharded, resumable (--resume), optionally on Ray."""
    import torch

    from calib.lut.build import default_table_path, parse_workers

    torch.set_num_threads(threads)
    if out_path is None:
        out_path = default_table_path(model if model is not None else physics)
    _build_lut(model, physics, grid, out_path, resume=resume, overwrite=overwrite, ray=ray, batch=batch,
               workers=parse_workers(workers))


def _build_lut(model, physics, grid, out_path: Path, *, resume=False, overwrite=False, ray=None, batch=None,
               workers: int | str = "auto"):
    """``calib lut``'s build with its progress bar (also run by ``calib finetune --lut-grid``)."""
    from calib.lut.build import build_lut

    bar, task = progress_bar(), []
    new_folder = not out_path.parent.is_dir()

    def step(done: int, total: int) -> None:  # the bar starts once the inputs are checked
        if not task:  # resumed shards count as done, not as speed (the ETA is this run's)
            if new_folder:  # build_lut made it once the inputs were checked
                console.print(f"note: made the folder {out_path.parent}", highlight=False)
            bar.start()
            task.append(bar.add_task(f"building {out_path.name}", total=total, completed=done))
        else:
            bar.update(task[0], completed=done)

    try:
        b = build_lut(model, physics, grid, out_path, resume=resume, overwrite=overwrite, ray=ray,
                      progress=step, batch=batch, make_folder=True, workers=workers)
    except KeyboardInterrupt:
        bar.stop()  # the bar's last line before the one that says what was kept
        console.print(f"interrupted (Ctrl-C): {out_path}.partial keeps the shards done; run again with --resume",
                      highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    finally:
        bar.stop()
    for note in b.notes:
        console.print(f"note: {note}", highlight=False)
    console.print(f"wrote {b.out}: {b.describe()}", highlight=False)
    return b


def _training_bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("epochs"), TimeRemainingColumn(), console=console, transient=False)


def _train_progress(bar: Progress, task, what: str):
    def update(epoch: int, total: int, info: dict) -> None:
        bar.update(task, completed=epoch, total=total,
                   description=f"{what}: loss {info['train']:.4g}, val {info['val']:.4g}")

    return update


@_user_errors
def pretrain(
    out_path: Annotated[Path, typer.Option("--out", help="Checkpoint to write (.pt).")] = Path("models/pretrained.pt"),
    bench: Annotated[Path | None, typer.Option(help="Bench config whose array, magnet and noise the corpus is for (default: the simulated bench).")] = None,
    like: Annotated[list[Path] | None, typer.Option(help="Take the array, the magnet, the measured noise and the workspace (the poses' range with a margin) from this dataset instead; repeat it for several runs of one bench.")] = None,
    workspace: Annotated[Path | None, typer.Option(help="Workspace file (procedures/workspaces/*.toml): the box of magnet positions the corpus covers and the network is scaled for (default: --like's data, else the paper's box).")] = None,
    corpus: Annotated[str, typer.Option(help="'plain' (dipole + noise of one reading, the paper's), 'randomized' (random plant truths), 'inventory' (random plant truths × random magnets with their finite-size fields: one shared prior for every magnet of the array, docs/pirnet.md) or 'inventory-plain' (those magnets, noise only).")] = "plain",
    magnets: Annotated[int, typer.Option(min=1, max=100000, help="With an inventory corpus: how many magnets to draw from the range.")] = 72,
    max_time: Annotated[float | None, typer.Option(min=1.0, help="Wall-clock budget in seconds (default: none, the epochs decide).")] = None,
    variant: Annotated[str, typer.Option(help="Network: full, no-physics, no-gate, no-gate-concat, no-pdiv.")] = "full",
    epochs: Annotated[int | None, typer.Option(min=1, max=100000, help="Passes over the corpus (default 6).")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the corpus noise, the split and the weights.")] = 0,
    kernel_channels: Annotated[bool, typer.Option(help="Also feed the unit-axis dipole fields to the CNN branch (docs/pirnet.md); --no-kernel-channels is the paper's input, B_sim only.")] = True,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads (1 is fastest on a busy 2-core machine).")] = 1,
    corpus_size: Annotated[int | None, typer.Option(hidden=True, help="Train on a random subset of the corpus (tests).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing checkpoint.")] = False,
):
    """Pretrain PIRNet on the simulated corpus: 58 320 dipole samples over x, y ∈ [−80, 80] mm,
    z ∈ [60, 140] mm (9 × 9 × 5 positions × 144 axes), with the noise of one reading."""
    import torch

    from calib.learning.pretrain import PRETRAIN_DEFAULTS, check_request, corpus_source, save_pretrained
    from calib.learning.pretrain import pretrain as run

    check_request(bench=bench, like=like, corpus=corpus, variant=variant, epochs=epochs)
    from calib.config.workspace import load_workspace

    ws = load_workspace(workspace) if workspace is not None else None
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    torch.set_num_threads(max(1, threads))
    src = corpus_source(bench, like, ws)
    n_ep = epochs if epochs is not None else PRETRAIN_DEFAULTS.epochs
    noise = f"σ {src.noise_T * 1e6:.3f} µT per reading" + (
        " (assumed: nothing measured or declared it)" if src.noise_assumed else "")
    console.print(f"pretraining PIRNet ({variant}) on the {corpus} corpus for {src.name}: {noise}, "
                  f"{n_ep} epoch(s); workspace {src.workspace.describe()} (from {src.workspace.source})",
                  highlight=False, soft_wrap=True)
    with _training_bar() as bar:
        task = bar.add_task("building the corpus", total=n_ep)
        pre = run(src, corpus=corpus, variant=variant, epochs=n_ep, seed=seed, corpus_size=corpus_size,
                  kernel_channels=kernel_channels, n_magnets=magnets, max_time_s=max_time, progress=_train_progress(bar, task, "pretraining"),
                  status=lambda s: bar.update(task, description=s))
    save_pretrained(out_path, src, pre)
    console.print(f"wrote {out_path}: {pre.corpus_info['n_samples']} samples, best epoch "
                  f"{pre.log.best_epoch} (validation loss {pre.log.best_val:.4g}), {pre.seconds:.0f} s",
                  highlight=False)
    if pre.log.best_epoch == 0:
        console.print("no epoch beat the initial weights (a zero correction) on the held-out samples, so "
                      "they are kept: expected on the plain corpus, whose residual is pure noise "
                      "(docs/pirnet.md)", highlight=False)


@_user_errors
def finetune(
    datasets: Annotated[list[Path] | None, typer.Argument(metavar="DATASET...", help="Dataset(s) of the bench to adapt to (pirnet-calib/1): one run, or several runs of one bench (each on its own survey; judged by leaving whole runs out).")] = None,
    pretrained: Annotated[Path, typer.Option(help="Pretrained checkpoint (calib pretrain; its default --out).")] = Path("models/pretrained.pt"),
    data: Annotated[Path | None, typer.Option("--data", hidden=True, help="The dataset's old spelling (give it as DATASET).")] = None,
    fraction: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="Use this share (0 < F ≤ 1) of the configurations (a 'spread' subset, seed 0); of each run when several (default there: all of them).")] = None,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select (one run).")] = None,
    out_path: Annotated[Path | None, typer.Option("--out", help="Checkpoint to write (default models/<magnet id>.pt); the log (.log.json) and loss curve (.png) go beside it.")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, max=1000000, help="Maximum epochs (default 800; early stopping usually ends sooner).")] = None,
    max_time: Annotated[float | None, typer.Option(min=1.0, help="Wall-clock budget in seconds (default 110).")] = None,
    lambda_pdiv: Annotated[float | None, typer.Option(min=0.0, max=1000.0, help="Weight λ of the pseudo-divergence penalty (default 0: the smoothness prior works against the per-sensor residual benches leave, docs/pirnet.md; 0.1 is the paper's).")] = None,
    evaluate: Annotated[bool, typer.Option(help="Judge the result against its base on the configurations training never saw (and score it on the validation ones); --no-evaluate writes the network unjudged.")] = True,
    keep_if_no_gain: Annotated[bool, typer.Option(help="Write the fine-tuned network even when it shows no gain over its base (default: the base is written, ΔB ≡ 0).")] = False,
    sensor_linear: Annotated[bool, typer.Option(help="Add the per-sensor linear term (each chip's 3 × 3 response error in its own axes, docs/pirnet.md) to a prior without it; --no-sensor-linear fine-tunes the prior's network as it is.")] = True,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the minibatch order.")] = 0,
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose (best on the same subset): PIRNet corrects that physics instead of the point dipole, and its registration effects correct the recorded poses.")] = None,
    lut_grid: Annotated[Path | None, typer.Option(help="Then regenerate the magnet's lookup table on this grid (procedures/lut/*.toml, or auto[:STEP_MM[,STEP_DEG]] over the model's workspace) from the new checkpoint, as calib lut does.")] = None,
    lut_out: Annotated[Path | None, typer.Option(help="Where that table goes (default luts/<checkpoint name>.h5).")] = None,
    max_survey_move_mm: MaxSurveyMoveMm = None,
    allow_incomplete: AllowIncomplete = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing checkpoint (its log and plot with it) and --lut-out table.")] = False,
):
    """Fine-tune a pretrained PIRNet on a few configurations of a dataset (every reading of a
    training configuration is a sample; early stopping on the validation configurations)."""
    _positive_fraction(fraction)
    import torch

    from calib.learning.finetune import finetune_config, finetune_job, run_finetune, validation_scores
    from calib.lut.build import table_to_build

    runs = _finetune_runs(datasets, data, fraction=fraction, subset=subset)
    _whole_runs(*runs, allow=allow_incomplete)
    torch.set_num_threads(max(1, threads))
    cfg = finetune_config(seed=seed, epochs=epochs, max_time_s=max_time, lambda_pdiv=lambda_pdiv)
    job = finetune_job(pretrained, runs, fraction=fraction, subset=subset, out=out_path, physics=physics,
                       overwrite=overwrite, max_survey_move_m=_mm(max_survey_move_mm), sensor_linear=sensor_linear)
    if job.made_folder:
        console.print(f"note: made the folder {job.out.parent}", highlight=False)
    if lut_out is not None and lut_grid is None:
        raise UserError("--lut-out needs --lut-grid")
    if lut_grid is not None:  # the table's inputs and output are checked before the training
        lut_out = table_to_build(lut_grid, lut_out, job.out, overwrite=overwrite)
    _print_finetuning(job, pretrained, runs[0], evaluate)
    with _training_bar() as bar:
        task = bar.add_task("fine-tuning", total=cfg.epochs)
        ft = run_finetune(job, cfg, evaluate=evaluate, progress=_train_progress(bar, task, "fine-tuning"),
                          status=lambda s: bar.update(task, description=s), keep_if_no_gain=keep_if_no_gain)
        last = ft.log.epochs[-1] if ft.log.epochs else 0
        bar.update(task, total=last or cfg.epochs, completed=last)
    _print_finetuned(job, ft, evaluate)
    _print_validation(job, validation_scores(ft, runs[0]), physics)
    if lut_grid is not None:
        _build_lut(job.out, None, lut_grid, lut_out, overwrite=overwrite)


def _finetune_runs(datasets: list[Path] | None, data: Path | None, *, fraction, subset) -> list[Path]:
    """The runs to fine-tune on: several DATASETs, or one (as DATASET or its old --data) with
    exactly one of --fraction or --subset (finetune_job refuses --subset with several)."""
    if datasets and len(datasets) > 1:
        if data is not None:
            raise UserError("give the datasets as DATASET..., without --data")
        return list(datasets)
    runs = [_the_dataset(datasets[0] if datasets else None, data, "finetune")]
    if (fraction is None) == (subset is None):
        raise UserError("give exactly one of --fraction or --subset")
    return runs


def _print_finetuning(job, pretrained: Path, data: Path, evaluate: bool) -> None:
    """What is about to be fine-tuned, on what, and how it will be judged."""
    for note in [n for r in job.runs for n in r.prep.notes]:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    prior = job.checkpoint.meta.get("shared_prior")
    if prior:
        console.print(f"note: {pretrained} is a shared prior ({prior.get('covers', 'a range of magnets')}); the "
                      f"fine-tuned checkpoint belongs to {data}'s magnet only", highlight=False)
    n_tr, n_va = sum(len(r.subset.train) for r in job.runs), sum(len(r.subset.val) for r in job.runs)
    of = f"{data}" if len(job.runs) == 1 else f"{len(job.runs)} runs ({', '.join(str(r.data) for r in job.runs)})"
    console.print(f"fine-tuning {pretrained} on {n_tr} configurations of {of} ({n_va} for validation)"
                  + (f"; judged by leaving each run out ({len(job.runs)} more fine-tunings first)"
                     if len(job.runs) > 1 and evaluate else ""), highlight=False, soft_wrap=True)


def _print_finetuned(job, ft, evaluate: bool) -> None:
    """What was written, how the training ended, and the gain over the base."""
    console.print(f"wrote {job.out} ({ft.seconds:.0f} s, best epoch {ft.log.best_epoch}, {ft.log.stopped})",
                  highlight=False)
    if ft.log.best_epoch == 0:
        console.print("no epoch beat the pretrained weights on the validation configurations: the model "
                      "written is the pretrained one", highlight=False)
    if ft.shrink < 1.0:
        console.print(f"the correction is scaled by {ft.shrink:.2f}, the factor that fits the validation "
                      "configurations best", highlight=False)
    _print_gain(ft.gain_over_base, evaluate)


def _print_validation(job, scores: list[dict], physics: Path | None) -> None:
    """The base and PIRNet-in-the-Loop on each run's validation configurations."""
    for sc in scores:
        ev, d = sc["validation"], sc["base_validation"]
        t = Table(title=f"validation configurations ({ev['n']})" + (f" of {sc['data']}" if len(scores) > 1 else ""))
        for col in ("", "field RMS at the recorded pose (µT)", "position error (mm)", "orientation error (°)"):
            t.add_column(col, justify="left" if not col else "right")
        for name, r, f in ((job.base_label, d, d["field_rms_uT_before"]),
                           ("PIRNet-in-the-Loop", ev, ev["field_rms_uT_after"])):
            t.add_row(name, f"{f:.2f}", f"{r['pos_err_mm']['mean']:.2f} ± {r['pos_err_mm']['std']:.2f}",
                      f"{r['ori_err_deg']['mean']:.2f} ± {r['ori_err_deg']['std']:.2f}")
        out.print(t)
    if scores and job.physics_saw_validation:
        out.print(f"note: {physics} was fitted on configurations that include these validation ones, so "
                  "its rows are not held-out scores (calib localize --physics on another run gives those)",
                  highlight=False)


def _print_gain(gain: dict | None, evaluated: bool) -> None:
    """The fine-tuning's one line against its base (calib.learning.gain)."""
    from calib.learning.gain import verdict_line

    if not evaluated:
        console.print("note: --no-evaluate: the network was not compared with its base", highlight=False)
    elif gain is None:
        console.print("note: no configuration outside training to compare the network with its base on",
                      highlight=False)
    else:
        for r in gain.get("per_run") or []:
            pos = r["position"]
            if pos.get("gain") is not None:
                console.print(f"  withheld {r['data']}: {pos['base_mean'] * 1e3:.3g} → {pos['model_mean'] * 1e3:.3g} mm "
                              f"({pos['gain'] * 100:+.0f} %, p {pos['p']:.2g}, {r['n_configs']} configurations)",
                              highlight=False, soft_wrap=True)
        style = "bold green" if gain["improves"] else "bold yellow"
        line = verdict_line(gain) + ("" if gain["improves"] else f"; written: {gain['written']}")
        console.print(f"[{style}]{escape(line)}[/]", highlight=False, soft_wrap=True)


@_user_errors
def train_resnet_cmd(
    out_path: Annotated[Path, typer.Option("--out", help="ResNet checkpoint to write; its log (.log.json) goes beside it.")],
    dataset: Annotated[Path | None, typer.Argument(metavar="DATASET", help="Dataset to train on (pirnet-calib/1).")] = None,
    fraction: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="Use this share (0 < F ≤ 1) of the configurations (a 'spread' subset, seed 0).")] = None,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select.")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, max=100000, help="Maximum epochs (default 50).")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the weights and the minibatch order.")] = 0,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing checkpoint.")] = False,
    data: Annotated[Path | None, typer.Option("--data", hidden=True, help="The dataset's old spelling (give it as DATASET).")] = None,
):
    """Train the data-driven ResNet baseline (readings → pose, no physics) on a few
    configurations, for calib localize --method resnet and calib benchmark paradigms."""
    _positive_fraction(fraction)
    import torch

    from calib.learning.resnet import resnet_job, run_resnet

    data = _the_dataset(dataset, data, "train-resnet")
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    try:
        job = resnet_job(data, fraction=fraction, subset=subset, out=out_path, overwrite=overwrite)
    except ValueError as e:
        raise UserError(str(e)) from None
    torch.set_num_threads(threads)
    with _training_bar() as bar:
        task = bar.add_task("training the ResNet", total=epochs or 50)
        log = run_resnet(job, epochs=epochs, seed=seed, progress=_train_progress(bar, task, "training the ResNet"))
    ev = log["evaluation"]["validation"]
    msg = f"wrote {out_path} ({log['seconds']:.0f} s)"
    if ev:
        msg += (f"; validation configurations ({ev['n']}): {ev['pos_err_mm']['mean']:.2f} ± "
                f"{ev['pos_err_mm']['std']:.2f} mm, {ev['ori_err_deg']['mean']:.2f} ± {ev['ori_err_deg']['std']:.2f}°")
    console.print(msg, highlight=False)
