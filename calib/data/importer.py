"""``calib import``: another lab's recording (CSV/TSV or MATLAB ``.mat``) into ``pirnet-calib/1``.

:func:`import_table` reads the table as the mapping (``procedures/import/*.toml``, see
``docs/import-export.md``) says, converts units and conventions, builds the array frame,
validates the result and writes it with the project's dataset writer
(:func:`calib.data.writer.write_dataset`: a temporary file beside the target, validated, then
published atomically, so a refused or interrupted import never leaves a file behind).

Every refusal is one line: :class:`~calib.config.loader.ProcedureError` for the mapping (a
missing or unknown key, a column the table does not have, an ambiguous pair of keys),
:class:`~calib.data.dataset.DatasetError` for the data (a non-unit quaternion, frames of one
configuration that disagree, a duplicate sensor row), :class:`~calib.data.files.OutputError`
for the output path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.config.loader import ProcedureError
from calib.data.dataset import DatasetError, survey_line
from calib.data.files import check_output, not_what_expected, sha256_file
from calib.data.interop.build import build_dataset
from calib.data.interop.grouping import Raw
from calib.data.interop.mapping import Mapping, load_mapping
from calib.data.interop.runs import array_variable, mat_variable, raw_from_arrays, raw_from_table
from calib.data.interop.tables import (
    DataTable,
    MatTable,
    format_of,
    mat_table,
    matlab_class,
    pick_table,
    read_csv,
    read_variables,
)
from calib.data.interop.units import scale_values
from calib.data.writer import write_dataset


@dataclass
class ImportSummary:
    """What an import wrote: the sizes of the dataset and notes worth printing."""

    out: str
    table: str
    mapping: str
    C: int  # configurations
    S: int  # readings per configuration
    N: int  # sensors
    K: int  # background captures
    background_samples: int
    rows: int
    frames: int
    notes: list[str] = field(default_factory=list)
    survey: str | None = None  # the sensor survey's scatter, as calib validate prints it

    def lines(self) -> list[str]:
        bg = f", background {self.K} × {self.background_samples}" if self.K else ", no background"
        head = (f"{self.out}: {self.C} configurations × {self.S} readings × {self.N} sensors{bg} "
                f"(from {self.rows} rows, {self.frames} frames of {self.table})")
        return [head] + ([self.survey] if self.survey else []) + [f"note: {n}" for n in self.notes]


def _fmt_of(m: Mapping, path: str | os.PathLike, declared: str | None, key: str) -> str:
    fmt = format_of(path, declared)
    if fmt is None:
        raise m.fail(key, f"cannot tell the format of {os.fspath(path)} from its name; declare "
                          "format = \"csv\", \"tsv\" or \"mat\"")
    return fmt


def _mat_table(m: Mapping, path: str | os.PathLike, variables: dict, name: str | None, key: str,
               notes: list[str], *, taken: tuple = (), struct: str | None = None) -> DataTable:
    """The table of a .mat file: the MATLAB table ``name`` (mapping key ``key``) or the file's
    only one (noted), else its variables (and ``struct``'s fields)."""
    chosen, note = (None, None) if struct is not None else pick_table(path, variables, name, key,
                                                                       m.file, taken)
    notes.extend([note] if note else [])
    return mat_table(path, variables, struct, m.file, table=chosen)


def _side(m: Mapping, table_path: Path, fmt: str, variables: dict | None, template: str | None,
          given: str | os.PathLike | None, variable: str | None, key: str, notes: list[str]
          ) -> DataTable | tuple[str, object] | None:
    """A background or survey source: the file given, or the mapping's template (``{stem}`` =
    the table's name without extension) relative to the table's folder, or the main .mat file
    when only ``variable`` names it. A .mat source is the MATLAB table ``variable`` (or its
    only table); a variable that is not a table comes back as (where, value)."""
    if given is None and template is None:
        if variable is None:
            return None
        path, found = table_path, variables
    else:
        path = Path(given) if given is not None else table_path.parent / template.format(stem=table_path.stem)
        if not path.is_file():  # missing, or a folder: said as what it is
            raise m.fail(f"{key}.table", not_what_expected(path, "a table (CSV, TSV or .mat)")
                         + (f" (from {template!r})" if given is None else ""))
        fmt = _fmt_of(m, path, None, f"{key}.table")
        found = read_variables(path) if fmt == "mat" else None
    if fmt != "mat":
        if variable is not None:
            raise m.fail(f"{key}.variable", f"only for a MATLAB .mat file ({path} is {fmt})")
        return read_csv(path, comment=m.table.comment, mapping_file=m.file, tsv=fmt == "tsv")
    if variable is not None and not isinstance(mat_variable(m, found, variable, f"{key}.variable", path),
                                               MatTable):
        return f"{path}: {variable}", found[variable]
    return _mat_table(m, path, found, variable, f"{key}.variable", notes)


def _sensor_hint(m: Mapping) -> int | None:
    """N as the mapping states it (count, inline positions, grid, per-sensor axes, names, an
    inline survey scatter), checked."""
    s = m.sensors
    said: list[tuple[str, int]] = []
    if s.count is not None:
        said.append(("sensors.count", s.count))
    if s.positions is not None:
        said.append(("sensors.positions", s.positions.shape[0]))
    if s.grid_shape is not None:
        said.append(("sensors.grid_shape", s.grid_shape[0] * s.grid_shape[1]))
    if s.rotations is not None and s.rotations.ndim == 3:
        said.append(("sensors.rotations/axes", s.rotations.shape[0]))
    if s.names is not None:
        said.append(("sensors.names", len(s.names)))
    if s.survey_rms_m is not None:
        said.append(("sensors.survey_rms_m", s.survey_rms_m.size))
    for key, n in said[1:]:
        if n != said[0][1]:
            raise ProcedureError(f"{m.file}: {key}: {n} sensors, but {said[0][0]} says "
                                 f"{said[0][1]} (sensor count mismatch)")
    return said[0][1] if said else None


def import_table(table_path: str | os.PathLike, mapping_path: str | os.PathLike,
                 out_path: str | os.PathLike, *, overwrite: bool = False,
                 background_path: str | os.PathLike | None = None,
                 survey_path: str | os.PathLike | None = None) -> ImportSummary:
    """Import ``table_path`` as ``mapping_path`` says into ``out_path`` (``pirnet-calib/1``,
    ``source = "imported"``). ``background_path`` / ``survey_path`` override the mapping's
    ``background.table`` / ``sensors.survey.table`` (a per-run file)."""
    check_output(out_path, overwrite=overwrite)
    m = load_mapping(mapping_path)
    table_path = Path(table_path)
    if not table_path.exists():
        raise DatasetError(f"{table_path}: no such file")
    fmt = _fmt_of(m, table_path, m.table.format, "table.format")
    layout = m.table.layout
    if layout == "arrays" and fmt != "mat":
        raise m.fail("table.layout", f"\"arrays\" needs a MATLAB .mat file, {table_path} is {fmt}")
    if fmt != "mat":
        for key, v in (("table.struct", m.table.struct), ("table.variable", m.table.variable),
                       ("sensors.positions_variable", m.sensors.positions_variable),
                       ("sensors.rotations_variable", m.sensors.rotations_variable)):
            if v is not None:
                raise m.fail(key, f"only for a MATLAB .mat table ({table_path} is {fmt})")
    N_hint = _sensor_hint(m)
    variables = read_variables(table_path) if fmt == "mat" else None
    notes: list[str] = []
    if layout == "arrays":
        raw = raw_from_arrays(m, variables, str(table_path), N_hint)
    else:
        raw = _raw_from_tables(m, table_path, fmt, variables, N_hint, background_path, survey_path,
                               notes)
    attrs = dict(m.attrs)
    attrs.update(import_table=table_path.name, import_table_sha256=sha256_file(table_path),
                 import_mapping=Path(mapping_path).name)
    ds, more = build_dataset(m, raw, attrs)
    write_dataset(out_path, ds, overwrite=overwrite)
    K = 0 if ds.background_B is None else int(ds.background_B.shape[0])
    Sb = 0 if ds.background_B is None else int(ds.background_B.shape[1])
    return ImportSummary(out=os.fspath(out_path), table=str(table_path), mapping=str(mapping_path),
                         C=ds.n_configs, S=ds.n_samples, N=ds.n_sensors, K=K, background_samples=Sb,
                         rows=raw.n_rows, frames=raw.n_frames, notes=notes + raw.notes + more,
                         survey=survey_line(ds))


def _raw_from_tables(m: Mapping, table_path: Path, fmt: str, variables: dict | None,
                     N_hint: int | None, background_path: str | os.PathLike | None,
                     survey_path: str | os.PathLike | None, notes: list[str]) -> Raw:
    """A long or wide run: the main table, its background and survey sources, the variables
    the mapping names in a .mat file."""
    b, sv = m.background, m.sensors.survey
    own_survey = sv is not None and (sv.table is not None or sv.variable is not None)
    if fmt == "mat":
        taken = (None if sv is None or sv.table is not None else sv.variable,
                 None if b.table is not None else b.variable)
        tab = _mat_table(m, table_path, variables, m.table.variable, "table.variable", notes,
                         taken=taken, struct=m.table.struct)
    else:
        tab = read_csv(table_path, delimiter=m.table.delimiter, comment=m.table.comment,
                       skip_rows=m.table.skip_rows, mapping_file=m.file, tsv=fmt == "tsv")
    bg = _side(m, table_path, fmt, variables, b.table, background_path, b.variable, "background", notes)
    if survey_path is not None and not own_survey:
        raise m.fail("sensors.survey.table", f"--survey {survey_path} was given, but the mapping reads the "
                                             "survey from the main table")
    survey_tab = None
    if own_survey:
        survey_tab = _side(m, table_path, fmt, variables, sv.table, survey_path, sv.variable,
                           "sensors.survey", notes)
        if isinstance(survey_tab, tuple):
            raise DatasetError(f"{survey_tab[0]}: a MATLAB {matlab_class(survey_tab[1])}, not a table "
                               "(sensors.survey.variable)")
    raw = raw_from_table(m, tab, bg_tab=bg if isinstance(bg, DataTable) else None,
                         bg_matrix=bg if isinstance(bg, tuple) else None, survey_tab=survey_tab,
                         N_hint=N_hint)
    N = raw.B.shape[2]
    s = m.sensors
    if s.positions_variable is not None:
        raw.positions = scale_values(array_variable(m, variables, s.positions_variable,
                                                    "sensors.positions_variable", str(table_path), (N, 3)),
                                     s.exp10)
    if s.rotations_variable is not None:
        raw.rotations = array_variable(m, variables, s.rotations_variable, "sensors.rotations_variable",
                                       str(table_path), (N, 3, 3)).astype(np.float64)
    return raw
