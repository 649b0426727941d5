"""``calib diagnose``: where the sim-to-real gap lies and which effect causes it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from calib.cli.common import (
    AllowIncomplete,
    _mm,
    _say_made_folder,
    _stages,
    _user_errors,
    _whole_runs,
    console,
    out,
    progress_bar,
)
from calib.result_tables import print_diagnosis, print_runs


@_user_errors
def diagnose(
    datasets: Annotated[list[Path] | None, typer.Argument(metavar="DATASET", help="Dataset(s) to diagnose (pirnet-calib/1); several runs of one bench are fitted jointly and validated by leaving one run out.")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Folder for diagnosis.json, physics.json, report.html (--self-test: self-test.json); default reports/<first DATASET's name>/diagnosis; made if missing; files there are replaced only with --overwrite.")] = None,
    folds: Annotated[int | None, typer.Option(min=2, max=1000, help="Cross-validation folds by configuration (default 3; each held out fold needs at least 2 configurations). Several runs: the folds are the runs, so not with several DATASETs.")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the split into folds.")] = 0,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select: diagnose only its configurations (training and validation), e.g. the few collected for a new magnet.")] = None,
    tracker_sigma_mm: Annotated[float | None, typer.Option("--tracker-sigma-mm", min=0.0, max=10.0, help="The tracker's position error per axis (mm) of a recorded pose, where the file has no /configs/pose_std (default: from --bench, else estimated from the data).")] = None,
    bench: Annotated[Path | None, typer.Option(help="Bench file whose tracker.sigma_m (its \\[tracker] table) is the tracker's position error, used where the file has no /configs/pose_std.")] = None,
    self_test: Annotated[bool, typer.Option("--self-test", help="Check the diagnosis on simulated data whose effect is withheld.")] = False,
    quick: Annotated[bool, typer.Option(help="With --self-test: fewer, smaller cases.")] = False,
    allow_incomplete: AllowIncomplete = False,
    overwrite: Annotated[bool, typer.Option(help="Replace the outputs that exist in --out.")] = False,
):
    """Where the sim-to-real gap lies, which unmodelled effect causes it, and how far it
    shrinks once that effect is modelled."""
    from calib.diagnosis.run import check_request, default_out_dir, diagnose_dataset

    check_request(datasets, self_test=self_test, folds=folds, subset=subset, quick=quick)
    _whole_runs(*(datasets or []), allow=allow_incomplete)
    if out_dir is None:
        out_dir = default_out_dir(datasets, self_test=self_test)
    if self_test:
        _self_test(out_dir, quick=quick, overwrite=overwrite)
        return
    if len(datasets) > 1:
        _diagnose_runs(datasets, out_dir, seed=seed, sigma_m=_mm(tracker_sigma_mm), bench=bench, overwrite=overwrite)
        return
    dataset = datasets[0]
    with _stages(f"diagnosing {dataset}…") as say:
        res, paths = diagnose_dataset(dataset, out_dir, folds=3 if folds is None else folds, seed=seed, subset=subset,
                                      tracker_sigma_m=_mm(tracker_sigma_mm), bench=bench, overwrite=overwrite,
                                      made_folder=_say_made_folder, log=lambda s: console.print(s, highlight=False),
                                      progress=lambda s: say(f"diagnosing: {s}"))
    print_diagnosis(out, res.report, f"diagnosis of {dataset}")
    _print_written(paths)


def _self_test(out_dir: Path, *, quick: bool, overwrite: bool) -> None:
    """``calib diagnose --self-test`` with its progress and its table; exit 1 when a case fails."""
    from calib.diagnosis.run import self_test
    from calib.diagnosis.selftest import print_table

    if console.is_terminal:
        with progress_bar() as bar:
            task = bar.add_task("self-test", total=None)
            rows, _ = self_test(out_dir, quick=quick, overwrite=overwrite, made_folder=_say_made_folder,
                                progress=lambda i, n, name: bar.update(
                                    task, total=n, completed=i, description=f"self-test: {name}"))
    else:
        rows, _ = self_test(out_dir, quick=quick, overwrite=overwrite, made_folder=_say_made_folder,
                            progress=lambda i, n, name: console.print(
                                f"self-test: {name}" if i == n else f"self-test: case {i + 1}/{n}: {name}",
                                highlight=False, soft_wrap=True))
    print_table(rows, out)
    if not all(r["passed"] for r in rows):
        raise typer.Exit(1)


def _diagnose_runs(datasets: list[Path], out_dir: Path, *, seed: int, sigma_m, bench, overwrite: bool) -> None:
    """Several runs of one bench diagnosed jointly, each withheld once."""
    from calib.diagnosis.run import diagnose_runs, tracker_error

    with _stages(f"diagnosing {len(datasets)} runs jointly…") as say:
        res, paths = diagnose_runs(datasets, out_dir, seed=seed, **tracker_error(sigma_m, bench),
                                   overwrite=overwrite, made_folder=_say_made_folder,
                                   progress=lambda s: say(f"diagnosing: {s}"))
    print_diagnosis(out, res.report, f"joint diagnosis of {len(datasets)} runs (leave one run out)")
    print_runs(out, res.report["runs"])
    _print_written(paths)


def _print_written(paths: dict) -> None:
    for p in paths.values():
        console.print(f"wrote {p}")
