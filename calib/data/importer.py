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
from calib.data.dataset import DatasetError
from calib.data.files import check_output, sha256_file
from calib.data.interop.build import build_dataset
from calib.data.interop.mapping import Mapping, load_mapping
from calib.data.interop.runs import array_variable, raw_from_arrays, raw_from_table
from calib.data.interop.tables import DataTable, format_of, mat_table, read_csv, read_variables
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

    def lines(self) -> list[str]:
        bg = f", background {self.K} × {self.background_samples}" if self.K else ", no background"
        head = (f"{self.out}: {self.C} configurations × {self.S} readings × {self.N} sensors{bg} "
                f"(from {self.rows} rows, {self.frames} frames of {self.table})")
        return [head] + [f"note: {n}" for n in self.notes]


def _fmt_of(m: Mapping, path: str | os.PathLike, declared: str | None, key: str) -> str:
    fmt = format_of(path, declared)
    if fmt is None:
        raise m.fail(key, f"cannot tell the format of {os.fspath(path)} from its name; declare "
                          "format = \"csv\", \"tsv\" or \"mat\"")
    return fmt


def _open(m: Mapping, path: str | os.PathLike, fmt: str, *, main: bool) -> DataTable:
    t = m.table
    if fmt == "mat":
        return mat_table(path, read_variables(path), t.struct if main else None, m.file)
    return read_csv(path, delimiter=t.delimiter if main else None,
                    comment=t.comment, skip_rows=t.skip_rows if main else 0, mapping_file=m.file,
                    tsv=fmt == "tsv")


def _side_table(m: Mapping, table_path: Path, template: str | None, given: str | os.PathLike | None,
                key: str) -> DataTable | None:
    """A background or survey table: the path given, or the mapping's template (``{stem}`` = the
    table's name without extension) relative to the table's folder."""
    if given is None and template is None:
        return None
    path = Path(given) if given is not None else table_path.parent / template.format(stem=table_path.stem)
    if not path.exists():
        raise m.fail(key, f"{path}: no such file" + (f" (from {template!r})" if given is None else ""))
    return _open(m, path, _fmt_of(m, path, None, key), main=False)


def _sensor_hint(m: Mapping) -> int | None:
    """N as the mapping states it (count, inline positions, grid, per-sensor axes), checked."""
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
        for key, v in (("table.struct", m.table.struct),
                       ("sensors.positions_variable", m.sensors.positions_variable),
                       ("sensors.rotations_variable", m.sensors.rotations_variable)):
            if v is not None:
                raise m.fail(key, f"only for a MATLAB .mat table ({table_path} is {fmt})")
    N_hint = _sensor_hint(m)
    variables = read_variables(table_path) if fmt == "mat" else None
    if layout == "arrays":
        raw = raw_from_arrays(m, variables, str(table_path), N_hint)
    else:
        tab = (mat_table(table_path, variables, m.table.struct, m.file) if fmt == "mat"
               else _open(m, table_path, fmt, main=True))
        bg_tab = _side_table(m, table_path, m.background.table, background_path, "background.table")
        sv = m.sensors.survey
        survey_tab = None
        if sv is not None and (sv.table is not None or survey_path is not None):
            if sv.table is None:
                raise m.fail("sensors.survey.table", "a survey table was given, but the mapping "
                                                     "reads the survey from the main table")
            survey_tab = _side_table(m, table_path, sv.table, survey_path, "sensors.survey.table")
        raw = raw_from_table(m, tab, bg_tab=bg_tab, survey_tab=survey_tab, N_hint=N_hint)
        N = raw.B.shape[2]
        s = m.sensors
        if s.positions_variable is not None:
            raw.positions = scale_values(array_variable(m, variables, s.positions_variable,
                                              "sensors.positions_variable", str(table_path), (N, 3)),
                                         s.exp10)
        if s.rotations_variable is not None:
            raw.rotations = array_variable(m, variables, s.rotations_variable, "sensors.rotations_variable",
                                 str(table_path), (N, 3, 3)).astype(np.float64)
    attrs = dict(m.attrs)
    attrs.update(import_table=table_path.name, import_table_sha256=sha256_file(table_path),
                 import_mapping=Path(mapping_path).name)
    ds, notes = build_dataset(m, raw, attrs)
    write_dataset(out_path, ds, overwrite=overwrite)
    K = 0 if ds.background_B is None else int(ds.background_B.shape[0])
    Sb = 0 if ds.background_B is None else int(ds.background_B.shape[1])
    return ImportSummary(out=os.fspath(out_path), table=str(table_path), mapping=str(mapping_path),
                         C=ds.n_configs, S=ds.n_samples, N=ds.n_sensors, K=K, background_samples=Sb,
                         rows=raw.n_rows, frames=raw.n_frames, notes=raw.notes + notes)
