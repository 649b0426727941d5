"""The data's commands: validate a dataset, import and export other labs' tables, select a subset."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from calib.cli.common import (
    AllowIncomplete,
    _positive_fraction,
    _prepare_outputs,
    _stages,
    _user_errors,
    _whole_runs,
    console,
)
from calib.errors import UserError


@_user_errors
def validate(dataset: Annotated[Path, typer.Argument(help="Dataset file to check.")]):
    """Check a dataset against the pirnet-calib/1 rules and list every problem."""
    from calib.data.dataset import summary_lines, validate_file

    problems = validate_file(str(dataset))
    for p in problems:
        console.print(f"[red]✗[/] {p}", highlight=False, soft_wrap=True)
    if problems:
        raise typer.Exit(2)
    from calib.data.completeness import run_completeness

    c = run_completeness(dataset)
    if c is not None and not c.complete:
        how = f" ({c.resume} continues it)" if c.resume else " (a recording stopped before its end)"
        console.print(f"[green]✓[/] {dataset}: valid pirnet-calib/1, [yellow]incomplete: {c.text()}[/]{how}",
                      highlight=False, soft_wrap=True)
    else:
        console.print(f"[green]✓[/] {dataset}: valid pirnet-calib/1")
    for line in summary_lines(dataset):
        console.print(line, highlight=False, soft_wrap=True)


class ExportFormat(StrEnum):
    csv = "csv"
    mat = "mat"


class ExportLayout(StrEnum):
    long = "long"
    wide = "wide"


@_user_errors
def import_cmd(
    table: Annotated[Path, typer.Argument(help="Another lab's recording: CSV/TSV or MATLAB .mat (v5 or v7.3).")],
    mapping: Annotated[Path, typer.Option(help="What the table's columns mean (TOML; examples in procedures/import/).")],
    out_path: Annotated[Path, typer.Option("--out", help="Dataset to write (HDF5, pirnet-calib/1).")],
    background: Annotated[Path | None, typer.Option(help="A separate table of background readings (overrides the mapping's).")] = None,
    survey: Annotated[Path | None, typer.Option(help="A separate sensor-survey table for this run (overrides the mapping's).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing file.")] = False,
):
    """Convert another lab's table into a validated pirnet-calib/1 dataset (source "imported")."""
    from calib.data.importer import import_table

    if table.is_file() and mapping.is_file():  # else the importer says which input is missing
        _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    with _stages(f"importing {table}"):
        summary = import_table(table, mapping, out_path, overwrite=overwrite,
                               background_path=background, survey_path=survey)
    for line in summary.lines():
        console.print(line, highlight=False, soft_wrap=True)


@_user_errors
def export_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset to export (HDF5, pirnet-calib/1).")],
    out_path: Annotated[Path, typer.Option("--out", help="Table to write: .csv or .mat; its import mapping goes beside it (OUT.mapping.toml).")],
    fmt: Annotated[ExportFormat | None, typer.Option("--format", help="csv (one row per reading or per frame) or mat (MATLAB v5 arrays); default: from the --out name (.csv, .mat).")] = None,
    layout: Annotated[ExportLayout | None, typer.Option(help="CSV only: long (a row per sensor reading, the default) or wide (a row per frame).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace existing files.")] = False,
):
    """Write a dataset as a CSV or MATLAB table, with the mapping that imports it back unchanged."""
    from calib.data.exporter import export_dataset

    is_mat = fmt is ExportFormat.mat or (fmt is None and out_path.suffix.lower() == ".mat")
    if layout is not None and is_mat:
        raise UserError("--layout: applies to CSV exports only (a .mat export keeps the arrays' shapes)")
    if dataset.is_file():  # else the exporter says what is wrong with it
        _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    with _stages(f"exporting {dataset}"):
        summary = export_dataset(dataset, out_path, fmt=None if fmt is None else fmt.value,
                                 layout=(layout or ExportLayout.long).value, overwrite=overwrite)
    for line in summary.lines():
        console.print(line, highlight=False, soft_wrap=True)


@_user_errors
def select_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset whose configurations to choose from.")],
    fraction: Annotated[float, typer.Option(min=0.0, max=1.0, help="Share of the configurations to use, train + validation (0 < F ≤ 1).")],
    out_path: Annotated[Path, typer.Option("--out", help="Subset file to write (JSON; - is standard output).")],
    strategy: Annotated[str, typer.Option(help="'spread' (even cover of positions and axes) or 'random'.")] = "spread",
    seed: Annotated[int, typer.Option(min=0, help="Seed of the draw (random) or of the first configuration (spread).")] = 0,
    val_fraction: Annotated[float, typer.Option(min=0.0, max=0.9, help="Share of the chosen configurations held out for early stopping.")] = 0.2,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing subset file.")] = False,
    allow_incomplete: AllowIncomplete = False,
):
    """Choose a few-shot subset by configuration (a configuration's readings never split between
    training and validation) and write it as JSON with the dataset's sha256."""
    _positive_fraction(fraction)
    from calib.data.subsets import select_dataset, write_subset

    _whole_runs(dataset, allow=allow_incomplete)
    sub = select_dataset(dataset, fraction, strategy, seed, val_fraction)
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    where = write_subset(out_path, sub, overwrite=overwrite)
    console.print(f"wrote {where}: {len(sub.train)} training + {len(sub.val)} validation of "
                  f"{sub.n_configs} configurations ({strategy}, seed {seed})", highlight=False)
