"""``calib study``: the studies that train and compare models on the simulated bench."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from calib.cli.common import (
    _prepare_outputs,
    _user_errors,
    console,
)
from calib.config.bench import DEFAULT_BENCH

study_app = typer.Typer(help="Studies that train and compare models on the simulated bench.",
                        no_args_is_help=True)


@study_app.command("few-shot")
@_user_errors
def study_few_shot(
    bench: Annotated[Path, typer.Option(help="Simulated bench config (TOML).")] = DEFAULT_BENCH,
    work: Annotated[Path, typer.Option(help="Folder for the simulated runs and few-shot.json.")] = Path("out/few-shot"),
    figure: Annotated[Path, typer.Option(help="Figure to write (PNG).")] = Path("docs/figures/few-shot.png"),
    results: Annotated[Path | None, typer.Option(help="Markdown file whose few-shot section to write (default docs/results.md; skipped with --quick unless given).")] = None,
    quick: Annotated[bool, typer.Option(help="A reduced run (small corpus, short training, fewer fractions): minutes, for checks.")] = False,
    seed: Annotated[int | None, typer.Option(min=0, help="Plant seed (default: the bench's).")] = None,
    kernel_channels: Annotated[bool, typer.Option(help="PIRNet with the unit-axis dipole fields as extra input channels (--no-kernel-channels: B_sim only, the paper's input).")] = True,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace the figure, the runs and few-shot.json in --work, and the few-shot section of --results, when they exist.")] = False,
):
    """The paper's few-shot study (its figure 6) and ablation (its table III) on the simulated bench: PIRNet
    (plain and randomized priors) and the ResNet baseline at 0/5/10/20/50/100 % of 288
    configurations, the ablation over three seeds, and PIRNet on the physics diagnosed from the
    same few configurations (also on sim-unmodelled.toml), scored on a held-out simulated run of
    the same bench. About 20 minutes on 2 cores."""
    from calib.studies.few_shot import StudySettings, few_shot_study

    kw = {"bench": str(bench), "seed": seed, "kernel_channels": kernel_channels, "threads": threads}
    st = StudySettings.quick_settings(**kw) if quick else StudySettings(**kw)
    target = results if results is not None else (None if quick else Path("docs/results.md"))
    cmd = "calib study few-shot" + (" --quick" if quick else "") + ("" if kernel_channels else " --no-kernel-channels")
    few_shot_study(st, work, figure, target, cmd, log=lambda s: console.print(s, highlight=False), overwrite=overwrite)
    console.print(f"wrote {figure} and {work / 'few-shot.json'}", highlight=False)
    if target is not None:
        console.print(f"wrote the few-shot section of {target}", highlight=False)


@study_app.command("paper-recipe")
@_user_errors
def study_paper_recipe(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the simulated runs and paper-recipe.json.")] = Path("out/paper-recipe"),
    bench: Annotated[Path, typer.Option(help="Simulated bench config (TOML).")] = DEFAULT_BENCH,
    quick: Annotated[bool, typer.Option(help="20 % and 100 % only (the effects still one by one).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing paper-recipe.json.")] = False,
):
    """Why PIRNet on the point dipole (the paper's recipe) does not beat the dipole LM here: what a
    residual field can represent at all (the exact residual at the truth), the learning curve at
    5–100 % (the paper's fine-tuning and ours), the magnet registered, and each of the bench's
    effects alone. About 16 minutes on 2 cores."""
    from calib.studies.paper_recipe import run_study, study_bench

    study_bench(bench)  # the inputs before the outputs
    _prepare_outputs((out_dir / "paper-recipe.json", "--out"), overwrite=overwrite)
    run_study(out_dir, bench=bench, quick=quick, log=lambda s: console.print(s, highlight=False))
    console.print(f"wrote {out_dir / 'paper-recipe.json'}", highlight=False)
