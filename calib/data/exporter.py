"""``calib export``: a ``pirnet-calib/1`` dataset out to CSV or MATLAB, with a mapping that reads
it back.

* CSV ``long``: a row per (configuration, reading, sensor), columns ``background, config,
  sample, t_s, valid, sensor, Bx_T, By_T, Bz_T, x_m, y_m, z_m, ux, uy, uz`` and, when the file
  has them, ``temperature_C``, ``pose_std_*``, ``tcp_*`` and the project's own datasets
  (``/configs/<name>``, below). Background readings come first, flagged ``background = 1``
  with ``config`` the capture index and no pose.
* CSV ``wide``: a row per reading (frame), the field of sensor i in ``B{i}_x, B{i}_y, B{i}_z``.
* MATLAB (``fmt = "mat"``, v5 through :func:`scipy.io.savemat`): the format's arrays with
  its shapes (``B`` C×S×N×3, ``t`` C×S, ``pose`` C×6, ``positions`` N×3, ``rotations``
  N×3×3, ``background_B`` K×S'×N×3, ...), the project's per-configuration datasets as
  ``extra_<name>``, and a ``meta`` struct holding the attributes, the magnet and the array.

The project's own per-configuration datasets go into a CSV as columns: one whose shape starts
with (C, S, N) is per reading and sensor (a column per row in the long layout, one per sensor
``<name>{i}`` in the wide layout), one starting with (C, S) per reading (on every row of the
reading), any other (C, ...) per configuration (its values repeated on every row of the
configuration). Further axes are flattened row-major into ``<name>_<j>`` columns.
``[configs.extras]`` of the mapping says which columns hold which dataset, its dtype and shape.

Beside the export, ``<out>.mapping.toml`` is the import mapping that reads it back
(:func:`calib.data.importer.import_table`): sensor positions, magnet and attributes are
written into it, through :mod:`tomlkit` with a comment on what each table holds. Numbers are
written with ``repr`` (the shortest text that reads back as the same double; float32 values as
their exact float64 value), so export → import gives the dataset back bit for bit: B, t,
valid, pose, pose_std, temperature, tcp, background, array positions, rotations, labels
(``sensors.names``), survey scatter (``sensors.survey_rms_m``, ``survey_count``) and
attributes, magnet and the project's per-configuration datasets. Not exported: ``/stream``
and datasets in ``/configs`` that are not per configuration; the summary's notes say so.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit

from calib.data.dataset import Dataset, read_dataset
from calib.data.files import OutputError, atomic_path, check_output, write_text
from calib.data.interop.specs import EXTRA_DTYPES

FORMATS = ("csv", "mat")
LAYOUTS = ("long", "wide")
_SUFFIX_FORMATS = {".csv": "csv", ".txt": "csv", ".mat": "mat"}
_MATLAB_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")
POSE_COLUMNS = ("x_m", "y_m", "z_m", "ux", "uy", "uz")
STD_COLUMNS = tuple("pose_std_" + c for c in POSE_COLUMNS)
TCP_COLUMNS = ("tcp_x_m", "tcp_y_m", "tcp_z_m", "tcp_rx_rad", "tcp_ry_rad", "tcp_rz_rad")


@dataclass
class ExportSummary:
    out: str
    mapping: str
    fmt: str
    layout: str
    C: int
    S: int
    N: int
    K: int
    rows: int
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        what = f"{self.rows} rows ({self.layout})" if self.fmt == "csv" else "MATLAB v5 arrays"
        head = (f"{self.out}: {self.C} configurations × {self.S} readings × {self.N} sensors, "
                f"{self.K} background captures, {what}; read back with --mapping {self.mapping}")
        return [head] + [f"note: {n}" for n in self.notes]


def mapping_path_for(out_path: str | os.PathLike) -> Path:
    """Where the mapping of an export goes: ``run.csv`` → ``run.csv.mapping.toml``."""
    p = Path(out_path)
    return p.with_name(p.name + ".mapping.toml")


# --------------------------------------------------------------------------------------
# the mapping, through tomlkit
# --------------------------------------------------------------------------------------


def _plain(v: Any) -> Any:
    """numpy values → the Python values tomlkit writes (floats as repr, exactly)."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _toml_table(items: dict, notes: dict | None = None) -> Any:
    """A tomlkit table of ``items`` (None values left out; 2-D arrays one row a line),
    ``notes`` a comment after a key."""
    t = tomlkit.table()
    for k, v in items.items():
        if v is None:
            continue
        if isinstance(v, dict):
            t.add(k, v)
            continue
        if isinstance(v, np.ndarray) and v.ndim == 2:
            value = tomlkit.array()
            value.extend(_plain(v))
            value.multiline(True)
        else:
            value = tomlkit.item(_plain(v))
        if notes and k in notes:
            value.comment(notes[k])
        t.add(k, value)
    return t


def _exportable_attr(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist() if v.dtype.kind in "biuf" and v.ndim == 1 else None
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, (str, int, float, bool)):
        return v
    if isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        return v
    return None


def _common_tables(ds: Dataset, notes: list[str]) -> tuple[dict, dict, dict]:
    """[attrs], [magnet] and the array part of [sensors] of the mapping."""
    attrs = {}
    for k, v in ds.attrs.items():
        if k in ("schema", "n_complete"):
            continue
        if k == "source":
            if v != "imported":
                attrs["original_source"] = v
            continue
        x = _exportable_attr(v)
        if x is None:
            notes.append(f"attribute {k!r} not exported (not a string, number or list of numbers)")
        else:
            attrs[k] = x
    mg = ds.magnet
    magnet = {"shape": mg.shape}
    if mg.shape != "dipole":
        magnet.update(unit="m", outer_diameter=float(mg.outer_diameter_m),
                      inner_diameter=float(mg.inner_diameter_m), length=float(mg.length_m))
    magnet.update(count=int(mg.count), grade=mg.grade, remanence_T=mg.remanence_T,
                  moment_Am2=float(mg.nominal_moment_Am2))
    a = ds.array
    sensors = {"count": a.n, "names": None if a.labels is None else list(a.labels),
               "grid_shape": None if a.grid_shape is None else list(a.grid_shape),
               "sensor_model": a.sensor_model, "full_scale_T": a.full_scale_T, "lsb_T": a.lsb_T,
               "survey_rms_m": ds.survey_rms_m, "survey_count": ds.survey_count}
    return attrs, magnet, sensors


Part = tuple[str, dict, str, dict]  # table name, its keys, a comment on it, comments on keys
SENSOR_NOTES = {"names": "the sensors' labels (/array/labels)",
                "survey_count": "the survey the positions were reduced from: RMS scatter (m), count"}


def _mapping_text(ds: Dataset, out: Path, parts: list[Part], notes: list[str]) -> str:
    attrs, magnet, _ = _common_tables(ds, notes)
    doc = tomlkit.document()
    for line in (f"Import mapping for {out.name}, written by `calib export` together with it.",
                 f"calib import {out.name} --mapping {mapping_path_for(out).name} --out RUN.h5",
                 "reads it back into the dataset it was exported from (source = \"imported\").",
                 "Every value is SI (m, T, s); numbers are exact (repr)."):
        doc.add(tomlkit.comment(line))
    extras = {k: v for k, v in (ds.magnet.extras or {}).items() if _exportable_attr(v) is not None
              and not isinstance(v, list)}
    if attrs:
        parts = parts + [("attrs", attrs, "root attributes of the exported dataset", {})]
    magnet_t = dict(magnet, extras=_toml_table(extras)) if extras else magnet
    parts = parts + [("magnet", magnet_t, "the magnet (m, T, A·m²)" +
                      ("; [magnet.extras]: further /magnet attributes" if extras else ""), {})]
    for name, items, comment, key_notes in parts:
        doc.add(tomlkit.nl())
        for line in comment.splitlines():
            doc.add(tomlkit.comment(line))
        doc.add(name, _toml_table(items, key_notes))
    return tomlkit.dumps(doc)


def _sensor_table(ds: Dataset, notes: list[str], **layout_keys: Any) -> dict:
    _, _, s = _common_tables(ds, notes)
    s.update(layout_keys)
    return s


def _dtype_name(a: np.ndarray) -> str:
    return "bool" if a.dtype == bool else a.dtype.name


# --------------------------------------------------------------------------------------
# the project's own per-configuration datasets as CSV columns
# --------------------------------------------------------------------------------------


@dataclass
class _Extra:
    name: str
    per: str  # configuration, reading, sensor
    shape: tuple[int, ...]  # after (C[, S[, N]])
    dtype: str
    columns: list[str]  # header names (wide, per sensor: every sensor's, sensor-major)
    text: list[str]  # the flattened values as CSV cells
    pattern: str | None = None

    @property
    def k(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1


def _cells(a: np.ndarray) -> list[str]:
    """Exact CSV text of an array, flattened: integers and booleans as written, floats repr."""
    if a.dtype == bool:
        return np.where(a.reshape(-1), "1", "0").tolist()
    if a.dtype.kind in "iu":
        return [str(x) for x in a.reshape(-1).tolist()]
    return [repr(x) for x in np.asarray(a, dtype=np.float64).reshape(-1).tolist()]


def _csv_extras(ds: Dataset, layout: str, taken: set[str], notes: list[str]) -> list[_Extra]:
    C, S, N = ds.n_configs, ds.n_samples, ds.n_sensors
    out = []
    for name, value in (ds.extras or {}).items():
        a = np.asarray(value)
        if a.ndim < 1 or a.shape[0] != C or _dtype_name(a) not in EXTRA_DTYPES:
            notes.append(f"/configs/{name} not exported (not a numeric per-configuration array)")
            continue
        if a.shape[1:3] == (S, N):
            per, shape = "sensor", a.shape[3:]
        elif a.shape[1:2] == (S,):
            per, shape = "reading", a.shape[2:]
        else:
            per, shape = "configuration", a.shape[1:]
        k = int(np.prod(shape)) if shape else 1
        stem = name if name not in taken else f"extra_{name}"
        pattern = None
        if per == "sensor" and layout == "wide":
            pattern = stem + "{i}" + ("_{j}" if k > 1 else "")
            cols = [pattern.format(i=i, j=j) for i in range(N) for j in range(k)]
        else:
            cols = [stem] if not shape else [f"{stem}_{j}" for j in range(k)]
        if taken & set(cols):
            notes.append(f"/configs/{name} not exported (its columns would clash with others)")
            continue
        taken.update(cols)
        out.append(_Extra(name, per, tuple(shape), _dtype_name(a), cols, _cells(a), pattern))
    return out


def _extras_mapping(extras: list[_Extra]) -> dict:
    t = {}
    for e in extras:
        keys: dict[str, Any] = {"per": e.per}
        if e.pattern is not None:
            keys["pattern"] = e.pattern
        else:
            keys["columns"] = e.columns
        keys.update(dtype=e.dtype, shape=list(e.shape))
        t[e.name] = _toml_table(keys)
    return t


# --------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------


def _txt(a: Any) -> list[str]:
    return [repr(x) for x in np.asarray(a, dtype=np.float64).reshape(-1).tolist()]


def _csv_columns(ds: Dataset, layout: str, notes: list[str]) -> tuple[list[str], list[_Extra]]:
    head = ["background", "config", "sample", "t_s", "valid"]
    if layout == "long":
        head += ["sensor", "Bx_T", "By_T", "Bz_T"]
    head += list(POSE_COLUMNS)
    head += list(STD_COLUMNS) if ds.pose_std is not None else []
    head += list(TCP_COLUMNS) if ds.tcp is not None else []
    field_cols = [f"B{i}_{a}" for i in range(ds.n_sensors) for a in "xyz"] if layout == "wide" else []
    temp = ["temperature_C"] if ds.temperature is not None else []
    extras = _csv_extras(ds, layout, set(head) | set(field_cols) | set(temp), notes)
    order = {"configuration": 0, "reading": 1, "sensor": 2}
    extras.sort(key=lambda e: order[e.per])
    # a row: the reading, the configuration's values, the reading's, then the sensors'
    head += [c for e in extras if e.per == "configuration" for c in e.columns] + temp
    head += [c for e in extras if e.per == "reading" for c in e.columns]
    if layout == "long":
        head += [c for e in extras if e.per == "sensor" for c in e.columns]
    head += field_cols
    if layout == "wide":
        head += [c for e in extras if e.per == "sensor" for c in e.columns]
    return head, extras


def _write_csv(ds: Dataset, path: str, layout: str, head: list[str], extras: list[_Extra]) -> int:
    has_T, has_std, has_tcp = ds.temperature is not None, ds.pose_std is not None, ds.tcp is not None
    C, S, N = ds.n_configs, ds.n_samples, ds.n_sensors
    valid = ds.valid_mask()
    conf = [e for e in extras if e.per == "configuration"]
    read = [e for e in extras if e.per == "reading"]
    sens = [e for e in extras if e.per == "sensor"]
    blank_conf = [""] * (6 + 6 * has_std + 6 * has_tcp + sum(e.k for e in conf))
    blank_read = [""] * (has_T + sum(e.k for e in read))
    blank_sens = [""] * sum(e.k for e in sens) * (N if layout == "wide" else 1)
    n_rows = 0
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(head) + "\n")

        def block(flag: str, c: int, B: np.ndarray, t: np.ndarray, ok: np.ndarray | None,
                  conf_cells: list[str], temp: list[str] | None, extra_c: int | None) -> int:
            tt = _txt(t)
            Bt = _txt(B)  # S*N*3
            lines = []
            for s in range(B.shape[0]):
                front = [flag, str(c), str(s), tt[s], "1" if ok is None or ok[s] else "0"]
                if extra_c is None:
                    per_read, per_sens = blank_read, None
                else:
                    i = extra_c * S + s
                    per_read = ([temp[s]] if has_T else []) + [x for e in read
                                                                 for x in e.text[i * e.k:(i + 1) * e.k]]
                    per_sens = i
                if layout == "long":
                    for n in range(N):
                        k = (s * N + n) * 3
                        if per_sens is None:
                            tail = blank_sens
                        else:
                            j = per_sens * N + n
                            tail = [x for e in sens for x in e.text[j * e.k:(j + 1) * e.k]]
                        lines.append(",".join(front + [str(n)] + Bt[k:k + 3] + conf_cells +
                                              per_read + tail))
                else:
                    if per_sens is None:
                        tail = blank_sens
                    else:
                        j = per_sens * N
                        tail = [x for e in sens for x in e.text[j * e.k:(j + N) * e.k]]
                    lines.append(",".join(front + conf_cells + per_read +
                                          Bt[s * N * 3:(s + 1) * N * 3] + tail))
            fh.write("\n".join(lines) + "\n")
            return len(lines)

        if ds.background_B is not None:
            for k in range(ds.background_B.shape[0]):
                n_rows += block("1", k, ds.background_B[k], ds.background_t[k], None, blank_conf,
                                None, None)
        for c in range(C):
            cells = _txt(ds.pose[c]) + (_txt(ds.pose_std[c]) if has_std else []) + \
                (_txt(ds.tcp[c]) if has_tcp else []) + \
                [x for e in conf for x in e.text[c * e.k:(c + 1) * e.k]]
            temp = _txt(ds.temperature[c]) if has_T else None
            n_rows += block("0", c, ds.B[c], ds.t[c], valid[c], cells, temp, c)
    return n_rows


def _bg_dtype(ds: Dataset) -> str | None:
    """background.dtype when the background's float type differs from the readings'."""
    if ds.background_B is None or ds.background_B.dtype == ds.B.dtype:
        return None
    return "float32" if ds.background_B.dtype == np.float32 else "float64"


def _csv_mapping(ds: Dataset, out: Path, layout: str, extras: list[_Extra], notes: list[str]) -> str:
    has_T, has_std, has_tcp = ds.temperature is not None, ds.pose_std is not None, ds.tcp is not None
    a = ds.array
    sensors = {"positions": a.positions, "unit": "m"}
    if a.rotations is not None:
        sensors["rotations"] = a.rotations.reshape(-1, 9)
    if layout == "long":
        sensors = dict(index="sensor", index_base=0, **sensors)
        field_t = {"columns": ["Bx_T", "By_T", "Bz_T"]}
    else:
        sensors = dict(index_base=0, **sensors)
        field_t = {"pattern": "B{i}_{axis}", "axes": ["x", "y", "z"]}
    field_t.update(unit="T", dtype="float32" if ds.B.dtype == np.float32 else "float64")
    pose = {"position": list(POSE_COLUMNS[:3]), "unit": "m", "orientation": "axis",
            "columns": list(POSE_COLUMNS[3:]), "std": list(STD_COLUMNS) if has_std else None}
    configs = {"by": "column", "column": "config", "sample": "sample",
               "tcp": list(TCP_COLUMNS) if has_tcp else None}
    if extras:
        configs["extras"] = _extras_mapping(extras)
    readings = {"time": "t_s", "time_unit": "s", "valid": "valid" if ds.valid is not None else None,
                "temperature": "temperature_C" if has_T else None}
    parts: list[Part] = [
        ("table", {"layout": layout, "format": "csv", "delimiter": ","}, "the exported table", {}),
        ("field", field_t, "readings in each sensor's axes, tesla",
         {"dtype": "the readings' float type in the dataset"}),
        ("sensors", _sensor_table(ds, notes, **sensors),
         "sensor positions (array frame, m) and rotations (row-major)",
         dict(SENSOR_NOTES, index_base="sensors are numbered from 0")),
        ("pose", pose, "magnet pose: centre (m) and unit magnetization axis", {}),
        ("configs", configs, "a configuration per config id; sample orders its readings" +
         ("\n[configs.extras.*]: the project's own datasets (per configuration, reading or "
          "sensor):\ntheir columns, dtype and shape after the configuration axes" if extras else ""),
         {})]
    if ds.background_B is not None:
        parts.append(("background", {"column": "background", "values": [1], "dtype": _bg_dtype(ds)},
                      "background readings: background = 1, config = capture index", {}))
    parts.append(("readings", readings, "time (s), validity", {}))
    return _mapping_text(ds, out, parts, notes)


# --------------------------------------------------------------------------------------
# MATLAB
# --------------------------------------------------------------------------------------


def _matlab_struct(d: dict, notes: list[str], what: str) -> dict:
    out = {}
    for k, v in d.items():
        name = re.sub(r"[^A-Za-z0-9_]", "_", str(k))
        if not name or not name[0].isalpha():
            name = "x_" + name
        name = name[:63]
        x = _exportable_attr(v)
        if x is None and isinstance(v, list) and all(isinstance(e, str) for e in v):
            x = np.array(v, dtype=object)  # a cell array of names
        if x is None or name in out:
            notes.append(f"{what} {k!r} left out of meta (not a MATLAB field)")
            continue
        out[name] = np.asarray(x, dtype=np.float64) if isinstance(x, list) else x
    return out


def _mat_arrays(ds: Dataset, notes: list[str]) -> tuple[dict, dict]:
    v: dict[str, Any] = {"B": np.asarray(ds.B), "t": np.asarray(ds.t, dtype=np.float64),
                         "pose": np.asarray(ds.pose, dtype=np.float64),
                         "positions": np.asarray(ds.array.positions)}
    keys: dict[str, Any] = {}
    if ds.valid is not None:
        v["valid"] = np.asarray(ds.valid, dtype=bool)
    for name in ("temperature", "pose_std", "tcp"):
        if getattr(ds, name) is not None:
            v[name] = np.asarray(getattr(ds, name), dtype=np.float64)
    if ds.array.rotations is not None:
        v["rotations"] = np.asarray(ds.array.rotations)
    if ds.background_B is not None:
        v["background_B"] = np.asarray(ds.background_B)
        v["background_t"] = np.asarray(ds.background_t, dtype=np.float64)
    for name, value in (ds.extras or {}).items():
        arr = np.asarray(value)
        var = f"extra_{name}"
        if not _MATLAB_NAME.match(var) or arr.ndim < 1 or arr.shape[0] != ds.n_configs or \
                _dtype_name(arr) not in EXTRA_DTYPES:
            notes.append(f"/configs/{name} not exported (not a numeric per-configuration array "
                         "with a MATLAB-legal name)")
            continue
        v[var] = arr
        keys[name] = _toml_table({"variable": var, "dtype": _dtype_name(arr),
                                  "shape": list(arr.shape[1:])})
    attrs, magnet, sensors = _common_tables(ds, [])
    v["meta"] = {
        "schema": "pirnet-calib/1", "units": "SI: m, T, s, degC; pose = [x y z ux uy uz]",
        "attrs": _matlab_struct(dict(ds.attrs), notes, "attribute"),
        "magnet": _matlab_struct({k: x for k, x in magnet.items() if x is not None}, notes, "magnet"),
        "array": _matlab_struct({k: x for k, x in sensors.items() if x is not None}, notes, "array"),
    }
    return v, keys


def _mat_mapping(ds: Dataset, out: Path, extras: dict, notes: list[str]) -> str:
    sensors = {"unit": "m", "positions_variable": "positions",
               "rotations_variable": "rotations" if ds.array.rotations is not None else None}
    pose = {"variable": "pose", "unit": "m", "orientation": "axis",
            "std": "pose_std" if ds.pose_std is not None else None}
    parts: list[Part] = [
        ("table", {"layout": "arrays", "format": "mat"}, "MATLAB arrays with the format's shapes", {}),
        ("field", {"variable": "B", "unit": "T",
                   "dtype": "float32" if ds.B.dtype == np.float32 else "float64"},
         "B: C × S × N × 3, tesla, sensor axes", {"dtype": "the readings' float type in the dataset"}),
        ("sensors", _sensor_table(ds, notes, **sensors), "positions: N × 3 (m), rotations: N × 3 × 3",
         SENSOR_NOTES),
        ("pose", pose, "pose: C × 6 = centre (m) and unit magnetization axis", {})]
    cfg: dict[str, Any] = {"tcp": "tcp" if ds.tcp is not None else None}
    if extras:
        cfg["extras"] = extras
    if any(v is not None for v in cfg.values()):
        parts.append(("configs", cfg, "; ".join(
            (["tcp: the robot TCP pose, C × 6"] if ds.tcp is not None else []) +
            (["[configs.extras.*]: the project's own datasets, C × shape"] if extras else [])), {}))
    if ds.background_B is not None:
        parts.append(("background", {"variable": "background_B", "time_variable": "background_t",
                                     "dtype": _bg_dtype(ds)},
                      "background_B: K × S' × N × 3, background_t: K × S'", {}))
    parts.append(("readings", {"time": "t", "valid": "valid" if ds.valid is not None else None,
                               "temperature": "temperature" if ds.temperature is not None else None},
                  "t, valid, temperature: C × S", {}))
    return _mapping_text(ds, out, parts, notes)


# --------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------


def export_format(out_path: str | os.PathLike, fmt: str | None) -> str:
    """The format of an export: ``fmt``, or the one the file name says (``.csv``/``.txt``: csv,
    ``.mat``: mat); :class:`OutputError` when neither says, or when they disagree."""
    out = Path(out_path)
    said = _SUFFIX_FORMATS.get(out.suffix.lower())
    if fmt is None:
        if said is None:
            raise OutputError(f"{out}: cannot tell the format from the name; end it in .csv or "
                              ".mat, or pass --format csv|mat")
        return said
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if said is not None and said != fmt:
        raise OutputError(f"{out}: a {fmt} export would be named .{fmt}, not {out.suffix}; "
                          f"rename it or pass --format {said}")
    return fmt


def export_dataset(h5_path: str | os.PathLike, out_path: str | os.PathLike, *,
                   fmt: str | None = None, layout: str = "long", overwrite: bool = False,
                   mapping_path: str | os.PathLike | None = None) -> ExportSummary:
    """Export a dataset to ``out_path`` (``fmt`` csv or mat, None: from the file name, see
    :func:`export_format`; ``layout`` long or wide for CSV) and its import mapping to
    ``mapping_path`` (default :func:`mapping_path_for`). Both are refused up front if they
    exist (unless ``overwrite``) and written atomically, the mapping before the table is
    published, so a refused or failed export leaves neither behind."""
    fmt = export_format(out_path, fmt)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    out = Path(out_path)
    mp = Path(mapping_path) if mapping_path is not None else mapping_path_for(out)
    if out.resolve() == mp.resolve():
        raise OutputError(f"{mp}: the mapping would overwrite the export")
    check_output(out, overwrite=overwrite)
    check_output(mp, overwrite=overwrite)
    ds = read_dataset(h5_path)
    if ds.n_configs == 0 and ds.stream is not None:
        raise OutputError(f"{os.fspath(h5_path)}: a stream recording (/stream) with no configuration: calib export "
                          "writes a run's configurations and cannot export a stream; nothing written")
    notes: list[str] = []
    if ds.stream is not None:
        notes.append("/stream not exported")
    if fmt == "csv":
        head, extras = _csv_columns(ds, layout, notes)
        text = _csv_mapping(ds, out, layout, extras, notes)
        with atomic_path(out, overwrite=overwrite) as tmp:
            rows = _write_csv(ds, tmp, layout, head, extras)
            write_text(mp, text, overwrite=overwrite)
    else:
        from scipy.io import savemat

        variables, extras = _mat_arrays(ds, notes)
        text = _mat_mapping(ds, out, extras, notes)
        with atomic_path(out, overwrite=overwrite, suffix=".mat") as tmp:
            with open(tmp, "wb") as fh:
                savemat(fh, variables, format="5", do_compression=False, oned_as="column")
            write_text(mp, text, overwrite=overwrite)
        rows = 0
        layout = "arrays"
    K = 0 if ds.background_B is None else int(ds.background_B.shape[0])
    return ExportSummary(out=str(out), mapping=str(mp), fmt=fmt, layout=layout, C=ds.n_configs,
                         S=ds.n_samples, N=ds.n_sensors, K=K, rows=rows, notes=notes)
