"""``calib export``: a ``pirnet-calib/1`` dataset out to CSV or MATLAB, with a mapping that reads
it back.

* CSV ``long``: a row per (configuration, reading, sensor), columns ``background, config,
  sample, t_s, valid, sensor, Bx_T, By_T, Bz_T, x_m, y_m, z_m, ux, uy, uz`` and, when the file
  has them, ``temperature_C``, ``pose_std_*``, ``tcp_*``. Background readings come first,
  flagged ``background = 1`` with ``config`` the capture index and no pose.
* CSV ``wide``: a row per reading (frame), the field of sensor i in ``B{i}_x, B{i}_y, B{i}_z``.
* MATLAB (``fmt = "mat"``, v5 through :func:`scipy.io.savemat`): the format's arrays with
  its shapes (``B`` C×S×N×3, ``t`` C×S, ``pose`` C×6, ``positions`` N×3, ``rotations``
  N×3×3, ``background_B`` K×S'×N×3, ...), the project's per-configuration datasets as
  ``extra_<name>``, and a ``meta`` struct holding the attributes, the magnet and the array.

Beside the export, ``<out>.mapping.toml`` is the import mapping that reads it back
(:func:`calib.data.importer.import_table`): sensor positions, magnet and attributes are
written into it. Numbers are written with ``repr`` (the shortest text that reads back as the
same double; float32 readings as their exact float64 value), so export → import gives the
dataset back bit for bit: B, t, valid, pose, pose_std, temperature, tcp, background, array
positions, rotations and attributes, magnet. Not exported: ``/stream``, and (CSV only) the
project's own per-configuration datasets; the summary's notes say so.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.data.dataset import Dataset, read_dataset
from calib.data.files import OutputError, atomic_path, check_output, write_text

FORMATS = ("csv", "mat")
LAYOUTS = ("long", "wide")
_MATLAB_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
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
# TOML text (tomllib reads; nothing in the standard library writes)
# --------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _toml_table(name: str, items: dict, comment: str = "") -> str:
    out = [f"# {comment}"] if comment else []
    out.append(f"[{name}]")
    for k, v in items.items():
        if v is None:
            continue
        if isinstance(v, np.ndarray) and v.ndim == 2:
            rows = ",\n".join("  " + _toml_value(r) for r in v.tolist())
            out.append(f"{_toml_key(k)} = [\n{rows},\n]")
        else:
            out.append(f"{_toml_key(k)} = {_toml_value(v)}")
    return "\n".join(out) + "\n"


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
    sensors = {"count": a.n, "grid_shape": None if a.grid_shape is None else list(a.grid_shape),
               "sensor_model": a.sensor_model, "full_scale_T": a.full_scale_T, "lsb_T": a.lsb_T}
    return attrs, magnet, sensors


def _mapping_text(ds: Dataset, out: Path, parts: list[tuple[str, dict, str]], notes: list[str]) -> str:
    attrs, magnet, _ = _common_tables(ds, notes)
    head = (f"# Import mapping for {out.name}, written by `calib export` together with it.\n"
            f"# calib import {out.name} --mapping {mapping_path_for(out).name} --out RUN.h5\n"
            "# reads it back into the dataset it was exported from (source = \"imported\").\n"
            "# Every value is SI (m, T, s); numbers are exact (repr).\n\n")
    body = [_toml_table(name, items, comment) for name, items, comment in parts]
    if attrs:
        body.append(_toml_table("attrs", attrs, "root attributes of the exported dataset"))
    extras = {k: v for k, v in (ds.magnet.extras or {}).items() if _exportable_attr(v) is not None
              and not isinstance(v, list)}
    body.append(_toml_table("magnet", magnet, "the magnet (m, T, A·m²)"))
    if extras:
        body.append(_toml_table("magnet.extras", extras))
    return head + "\n".join(body)


def _sensor_table(ds: Dataset, notes: list[str], **layout_keys: Any) -> dict:
    _, _, s = _common_tables(ds, notes)
    s.update(layout_keys)
    return s


# --------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------


def _txt(a: Any) -> list[str]:
    return [repr(x) for x in np.asarray(a, dtype=np.float64).reshape(-1).tolist()]


def _csv_columns(ds: Dataset, layout: str) -> tuple[list[str], bool, bool, bool]:
    has_T, has_std, has_tcp = ds.temperature is not None, ds.pose_std is not None, ds.tcp is not None
    head = ["background", "config", "sample", "t_s", "valid"]
    if layout == "long":
        head += ["sensor", "Bx_T", "By_T", "Bz_T"]
    head += list(POSE_COLUMNS)
    head += ["temperature_C"] if has_T else []
    head += list(STD_COLUMNS) if has_std else []
    head += list(TCP_COLUMNS) if has_tcp else []
    if layout == "wide":
        head += [f"B{i}_{a}" for i in range(ds.n_sensors) for a in "xyz"]
    return head, has_T, has_std, has_tcp


def _write_csv(ds: Dataset, path: str, layout: str) -> int:
    head, has_T, has_std, has_tcp = _csv_columns(ds, layout)
    N = ds.n_sensors
    valid = ds.valid_mask()
    n_rows = 0
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(head) + "\n")

        def block(flag: str, c: int, B: np.ndarray, t: np.ndarray, ok: np.ndarray | None,
                  pose: list[str], extra: list[str], temp: list[str] | None) -> int:
            S = B.shape[0]
            tt = _txt(t)
            Bt = _txt(B)  # S*N*3
            lines = []
            for s in range(S):
                front = [flag, str(c), str(s), tt[s], "1" if ok is None or ok[s] else "0"]
                tail = pose + ([temp[s]] if temp is not None else (["" ] if has_T else [])) + extra
                if layout == "long":
                    for n in range(N):
                        k = (s * N + n) * 3
                        lines.append(",".join(front + [str(n)] + Bt[k:k + 3] + tail))
                else:
                    lines.append(",".join(front + tail + Bt[s * N * 3:(s + 1) * N * 3]))
            fh.write("\n".join(lines) + "\n")
            return len(lines)

        none_pose = [""] * 6
        none_extra = [""] * (6 * has_std + 6 * has_tcp)
        if ds.background_B is not None:
            for k in range(ds.background_B.shape[0]):
                n_rows += block("1", k, ds.background_B[k], ds.background_t[k], None, none_pose,
                                none_extra, None)
        for c in range(ds.n_configs):
            extra = (_txt(ds.pose_std[c]) if has_std else []) + (_txt(ds.tcp[c]) if has_tcp else [])
            temp = _txt(ds.temperature[c]) if has_T else None
            n_rows += block("0", c, ds.B[c], ds.t[c], valid[c], _txt(ds.pose[c]), extra, temp)
    return n_rows


def _bg_dtype(ds: Dataset) -> str | None:
    """background.dtype when the background's float type differs from the readings'."""
    if ds.background_B is None or ds.background_B.dtype == ds.B.dtype:
        return None
    return "float32" if ds.background_B.dtype == np.float32 else "float64"


def _csv_mapping(ds: Dataset, out: Path, layout: str, notes: list[str]) -> str:
    _, has_T, has_std, has_tcp = _csv_columns(ds, layout)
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
    readings = {"time": "t_s", "time_unit": "s", "valid": "valid" if ds.valid is not None else None,
                "temperature": "temperature_C" if has_T else None}
    parts = [("table", {"layout": layout, "format": "csv", "delimiter": ","}, "the exported table"),
             ("field", field_t, "readings in each sensor's axes, tesla"),
             ("sensors", _sensor_table(ds, notes, **sensors), "sensor positions (array frame, m) "
                                                              "and rotations (row-major)"),
             ("pose", pose, "magnet pose: centre (m) and unit magnetization axis"),
             ("configs", configs, "a configuration per config id; sample orders its readings")]
    if ds.background_B is not None:
        parts.append(("background", {"column": "background", "values": [1],
                                     "dtype": _bg_dtype(ds)},
                      "background readings: background = 1, config = capture index"))
    parts.append(("readings", readings, "time (s), validity"))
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
                arr.dtype.kind not in "biuf":
            notes.append(f"/configs/{name} not exported (not a numeric per-configuration array "
                         "with a MATLAB-legal name)")
            continue
        v[var] = arr
        keys[name] = var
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
    parts = [("table", {"layout": "arrays", "format": "mat"}, "MATLAB arrays with the format's shapes"),
             ("field", {"variable": "B", "unit": "T",
                        "dtype": "float32" if ds.B.dtype == np.float32 else "float64"},
              "B: C × S × N × 3, tesla, sensor axes"),
             ("sensors", _sensor_table(ds, notes, **sensors), "positions: N × 3 (m), rotations: N × 3 × 3"),
             ("pose", pose, "pose: C × 6 = centre (m) and unit magnetization axis")]
    cfg = {"tcp": "tcp" if ds.tcp is not None else None}
    if any(v is not None for v in cfg.values()):
        parts.append(("configs", cfg, "robot TCP pose: C × 6"))
    if extras:
        parts.append(("configs.extras", extras, "the project's per-configuration datasets"))
    if ds.background_B is not None:
        parts.append(("background", {"variable": "background_B", "time_variable": "background_t",
                                     "dtype": _bg_dtype(ds)},
                      "background_B: K × S' × N × 3, background_t: K × S'"))
    parts.append(("readings", {"time": "t", "valid": "valid" if ds.valid is not None else None,
                               "temperature": "temperature" if ds.temperature is not None else None},
                  "t, valid, temperature: C × S"))
    return _mapping_text(ds, out, parts, notes)


# --------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------


def export_dataset(h5_path: str | os.PathLike, out_path: str | os.PathLike, *, fmt: str = "csv",
                   layout: str = "long", overwrite: bool = False,
                   mapping_path: str | os.PathLike | None = None) -> ExportSummary:
    """Export a dataset to ``out_path`` (``fmt`` csv or mat; ``layout`` long or wide for CSV)
    and its import mapping to ``mapping_path`` (default :func:`mapping_path_for`). Both are
    refused up front if they exist (unless ``overwrite``) and written atomically."""
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    out = Path(out_path)
    mp = Path(mapping_path) if mapping_path is not None else mapping_path_for(out)
    if out.resolve() == mp.resolve():
        raise OutputError(f"{mp}: the mapping would overwrite the export")
    check_output(out, overwrite=overwrite)
    check_output(mp, overwrite=overwrite)
    ds = read_dataset(h5_path)
    notes: list[str] = []
    if ds.stream is not None:
        notes.append("/stream not exported")
    if fmt == "csv":
        if ds.extras:
            notes.append(f"not exported to CSV: {', '.join('/configs/' + k for k in ds.extras)} "
                         "(use fmt = \"mat\" to keep them)")
        with atomic_path(out, overwrite=overwrite) as tmp:
            rows = _write_csv(ds, tmp, layout)
        text = _csv_mapping(ds, out, layout, notes)
    else:
        from scipy.io import savemat

        variables, extras = _mat_arrays(ds, notes)
        with atomic_path(out, overwrite=overwrite, suffix=".mat") as tmp:
            with open(tmp, "wb") as fh:
                savemat(fh, variables, format="5", do_compression=False, oned_as="column")
        rows = 0
        layout = "arrays"
        text = _mat_mapping(ds, out, extras, notes)
    write_text(mp, text, overwrite=overwrite)
    K = 0 if ds.background_B is None else int(ds.background_B.shape[0])
    return ExportSummary(out=str(out), mapping=str(mp), fmt=fmt, layout=layout, C=ds.n_configs,
                         S=ds.n_samples, N=ds.n_sensors, K=K, rows=rows, notes=notes)
