"""``calib diagnose``: where the sim-to-real gap lies and which effect causes it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from calib.cli.common import (
    _say_made_folder,
    _stages,
    _user_errors,
    console,
    out,
    progress_bar,
)
from calib.errors import UserError
from calib.result_tables import print_diagnosis, print_runs


@_user_errors
def diagnose(
    datasets: Annotated[list[Path] | None, typer.Argument(metavar="DATASET", help="Dataset(s) to diagnose (pirnet-calib/1); several runs of one bench are fitted jointly and validated by leaving one run out.")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Folder for diagnosis.json, physics.json, report.html (--self-test: self-test.json); default reports/<first DATASET's name>/diagnosis; made if missing; files there are replaced only with --overwrite.")] = None,
    folds: Annotated[int | None, typer.Option(min=2, max=1000, help="Cross-validation folds by configuration (default 3; each held out fold needs at least 2 configurations). Several runs: the folds are the runs, so not with several DATASETs.")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the split into folds.")] = 0,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select: diagnose only its configurations (training and validation), e.g. the few collected for a new magnet.")] = None,
    tracker_sigma_mm: Annotated[float | None, typer.Option("--tracker-sigma-mm", min=0.0, max=10.0, help="The tracker's position error per axis (mm) of a recorded pose, where the file has no /configs/pose_std (default: from --bench, else estimated from the data).")] = None,
    bench: Annotated[Path | None, typer.Option(help="Bench file whose [tracker] sigma_m is the tracker's position error (where the file has no pose_std).")] = None,
    self_test: Annotated[bool, typer.Option("--self-test", help="Check the diagnosis on simulated data whose effect is withheld.")] = False,
    quick: Annotated[bool, typer.Option(help="With --self-test: fewer, smaller cases.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace the outputs that exist in --out.")] = False,
):
    """Where the sim-to-real gap lies, which unmodelled effect causes it, and how far it
    shrinks once that effect is modelled."""
    from calib.diagnosis.run import DiagnoseError, diagnose_dataset
    from calib.diagnosis.run import self_test as run_self_test

    made_folder = _say_made_folder
    stages = _stages
    if out_dir is None:  # the workflow's folder for this run's reports
        out_dir = Path("reports") / ("self-test" if self_test or not datasets else Path(datasets[0]).stem) / "diagnosis"
    if self_test:
        from calib.diagnosis.selftest import print_table

        if datasets:
            raise UserError("--self-test diagnoses simulated data of its own; give no DATASET with it")
        if folds is not None:
            raise UserError("--folds is not an option of --self-test (each case uses the diagnosis' 3 folds)")
        if console.is_terminal:
            with progress_bar() as bar:
                task = bar.add_task("self-test", total=None)
                rows, _ = run_self_test(out_dir, quick=quick, overwrite=overwrite, made_folder=made_folder,
                                        progress=lambda i, n, name: bar.update(
                                            task, total=n, completed=i, description=f"self-test: {name}"))
        else:
            rows, _ = run_self_test(out_dir, quick=quick, overwrite=overwrite, made_folder=made_folder,
                                    progress=lambda i, n, name: console.print(
                                        f"self-test: {name}" if i == n else f"self-test: case {i + 1}/{n}: {name}",
                                        highlight=False, soft_wrap=True))
        print_table(rows, out)
        if not all(r["passed"] for r in rows):
            raise typer.Exit(1)
        return
    if not datasets:
        raise UserError("give a DATASET to diagnose (or --self-test)")
    sigma_m = None if tracker_sigma_mm is None else tracker_sigma_mm * 1e-3
    if len(datasets) > 1:
        from calib.diagnosis.run import diagnose_runs, tracker_error

        if subset is not None:
            raise UserError("--subset names the configurations of one run; give one DATASET with it")
        if folds is not None:
            raise UserError(f"--folds {folds}: with {len(datasets)} DATASETs the folds are the runs (each run "
                            "withheld once); drop --folds, or give one DATASET")
        with stages(f"diagnosing {len(datasets)} runs jointly…") as say:
            res, paths = diagnose_runs(datasets, out_dir, seed=seed, **tracker_error(sigma_m, bench),
                                       overwrite=overwrite, made_folder=made_folder,
                                       progress=lambda s: say(f"diagnosing: {s}"))
        print_diagnosis(out, res.report, f"joint diagnosis of {len(datasets)} runs (leave one run out)")
        print_runs(out, res.report["runs"])
        for p in paths.values():
            console.print(f"wrote {p}")
        return
    dataset = datasets[0]
    try:
        with stages(f"diagnosing {dataset}…") as say:
            res, paths = diagnose_dataset(dataset, out_dir, folds=3 if folds is None else folds, seed=seed,
                                          subset=subset, tracker_sigma_m=sigma_m, bench=bench,
                                          overwrite=overwrite, made_folder=made_folder,
                                          log=lambda s: console.print(s, highlight=False),
                                          progress=lambda s: say(f"diagnosing: {s}"))
    except DiagnoseError as e:
        raise UserError(str(e)) from None
    print_diagnosis(out, res.report, f"diagnosis of {dataset}")
    for p in paths.values():
        console.print(f"wrote {p}")
