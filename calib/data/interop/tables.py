"""Reading other labs' tables: CSV/TSV and MATLAB ``.mat`` (v5 through scipy, v7.3 through h5py;
a file holding MATLAB objects -- tables, timetables, strings, ... -- through mat-io).

A *table* is a set of named columns of equal length (:class:`DataTable`): the header of a
CSV/TSV file, the variables of a MATLAB ``table`` (a timetable's row times too), or the vector
variables of a ``.mat`` file (or the fields of one struct in it). A MATLAB matrix ``pos`` of
R × k (a variable, or a variable of a table) gives the columns ``pos(:,1)`` ... ``pos(:,k)``.
:func:`read_variables` gives a ``.mat`` file's variables whole, with MATLAB's shapes (the
``arrays`` layout): MATLAB v7.3 stores arrays column-major, so an R × k array lies in the
HDF5 file as k × R and is transposed back here. mat-io's raw MATLAB objects are converted
here from the properties MATLAB stores (:func:`_from_object`): strings and categoricals to
text, durations and datetimes to seconds (exactly, from MATLAB's milliseconds).

CSV cells are kept as text, so numbers are converted once, exactly, with their unit
(:mod:`calib.data.interop.units`). Problems raise :class:`~calib.data.dataset.DatasetError`
with one line naming the file (and the line or row).
"""

from __future__ import annotations

import contextlib
import csv
import difflib
import gc
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from calib.config.loader import ProcedureError
from calib.data.dataset import DatasetError
from calib.data.files import not_what_expected
from calib.data.interop.units import scale_text, scale_values

FORMATS = ("csv", "tsv", "mat")
SNIFF_DELIMITERS = ",;\t|"
_EXTENSIONS = {".csv": "csv", ".txt": "csv", ".tsv": "tsv", ".tab": "tsv", ".mat": "mat"}


def format_of(path: str | os.PathLike, declared: str | None) -> str | None:
    """The declared format, or the one the file name says (None when it says none)."""
    return declared or _EXTENSIONS.get(Path(path).suffix.lower())


class Column:
    """One named column: CSV text cells, or values read from a ``.mat`` file."""

    def __init__(self, name: str, *, text: list[str] | None = None, values: Any = None) -> None:
        self.name = name
        self.text = text
        self.values = None if values is None else np.asarray(values)
        self.n = len(text) if text is not None else int(self.values.shape[0])

    @property
    def numeric(self) -> bool:
        if self.values is not None and self.values.dtype.kind in "biuf":
            return True
        if not hasattr(self, "_numeric"):
            try:
                self.numbers()
                self._numeric = True
            except ValueError:
                self._numeric = False
        return self._numeric

    def numbers(self, exp10: int = 0, offset: Decimal | None = None) -> np.ndarray:
        """float64 values × 10**exp10 (+ offset); ``ValueError(i, text)`` for a non-number."""
        if self.text is not None:
            return scale_text(self.text, exp10, offset)
        if self.values.dtype.kind not in "biuf":
            return scale_text([str(v) for v in self.values.tolist()], exp10, offset)
        return scale_values(self.values.astype(np.float64), exp10, offset)

    def labels(self) -> list:
        """Hashable values for grouping and flags: numbers where the column is numeric
        (``1`` and ``1.0`` are the same configuration), stripped text otherwise."""
        if self.numeric:  # an empty cell (NaN) is the label "" (NaN never equals itself)
            return [float(x) if x == x else "" for x in self.numbers()]
        if self.text is not None:
            return [c.strip() for c in self.text]
        return [str(v).strip() for v in self.values.tolist()]


class DataTable:
    """Named columns of one table file; ``row_label(i)`` says where row ``i`` is."""

    def __init__(self, path: str, columns: dict[str, Column], lines: list[int] | None = None, *,
                 unreadable: dict[str, str] | None = None) -> None:
        self.path = path
        self.columns = columns
        self.lines = lines  # file line of each data row (CSV), None for a .mat file
        self.n_rows: int | None = len(lines) if lines is not None else None
        self.unreadable = unreadable or {}  # a MATLAB table's variables that are not columns

    def row_label(self, i: int) -> str:
        if self.lines is not None:
            return f"line {self.lines[i]}"
        return f"row {i + 1}"

    def close_matches(self, name: str) -> str:
        near = difflib.get_close_matches(name, list(self.columns), n=3, cutoff=0.5)
        if near:
            return "close matches: " + ", ".join(repr(n) for n in near)
        some = list(self.columns)[:8]
        return "columns: " + ", ".join(repr(n) for n in some) + (" ..." if len(self.columns) > 8 else "")

    def get(self, name: str, mapping_file: str, key: str) -> Column:
        """The column ``name`` that mapping key ``key`` names; a missing column is a mapping
        problem (:class:`ProcedureError` listing the close matches)."""
        col = self.columns.get(name)
        if name in self.unreadable:
            raise DatasetError(f"{self.path}: {name}: a MATLAB {self.unreadable[name]}, not numbers "
                               f"or text ({key}); convert it in MATLAB to numbers, text or a duration")
        if col is None:
            raise ProcedureError(f"{mapping_file}: {key}: no column {name!r} in "
                                 f"{self.path} ({self.close_matches(name)})")
        if self.n_rows is None:
            self.n_rows = col.n
        elif col.n != self.n_rows:
            raise DatasetError(f"{self.path}: {name}: {col.n} rows, but the other columns used "
                               f"have {self.n_rows} ({key})")
        return col


# --------------------------------------------------------------------------------------
# CSV / TSV
# --------------------------------------------------------------------------------------


def read_csv(path: str | os.PathLike, *, delimiter: str | None = None, comment: str = "",
             skip_rows: int = 0, mapping_file: str = "", tsv: bool = False) -> DataTable:
    """A delimited text table with a header row. The delimiter is sniffed among
    ``, ; TAB |`` unless declared (TSV: tab). Lines before ``skip_rows``, blank lines and lines
    starting with ``comment`` are skipped; an empty cell is a missing value."""
    name = os.fspath(path)
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            raw = fh.read().splitlines()
    except (FileNotFoundError, IsADirectoryError):
        raise DatasetError(not_what_expected(path, "a CSV/TSV table", name)) from None
    except UnicodeDecodeError as e:
        raise DatasetError(f"{name}: not a UTF-8 text table (byte {e.start} is {e.object[e.start]:#04x}); "
                           "a CSV/TSV file is text (a spreadsheet must be saved as CSV first)") from None
    except OSError as e:
        raise DatasetError(f"{name}: cannot read the table ({type(e).__name__}: {e})") from None
    kept = [(i + 1, s) for i, s in enumerate(raw)
            if i >= skip_rows and s.strip() and not (comment and s.lstrip().startswith(comment))]
    if not kept:
        raise DatasetError(f"{name}: no header line (the table is empty)")
    if delimiter is None and tsv:
        delimiter = "\t"
    if delimiter is None:
        sample = "\n".join(s for _, s in kept[:20])
        try:
            delimiter = csv.Sniffer().sniff(sample, delimiters=SNIFF_DELIMITERS).delimiter
        except csv.Error:
            if len(kept) == 1 or not any(d in kept[0][1] for d in SNIFF_DELIMITERS):
                delimiter = ","
            else:
                where = f"{mapping_file}: table.delimiter" if mapping_file else name
                raise ProcedureError(f"{where}: cannot tell the delimiter of {name}; "
                                     "declare it (e.g. delimiter = \",\")") from None
    with _gc_paused():
        rows = list(csv.reader([s for _, s in kept], delimiter=delimiter))
    lines = [n for n, _ in kept]
    header = [h.strip() for h in rows[0]]
    seen: dict[str, int] = {}
    for j, h in enumerate(header):
        if not h:
            raise DatasetError(f"{name}: line {lines[0]}: column {j + 1} has no name")
        if h in seen:
            raise DatasetError(f"{name}: line {lines[0]}: duplicate column name {h!r} "
                               f"(columns {seen[h] + 1} and {j + 1})")
        seen[h] = j
    body, body_lines = rows[1:], lines[1:]
    width = len(header)
    for r, n in zip(body, body_lines):
        if len(r) != width:
            raise DatasetError(f"{name}: line {n}: {len(r)} cells, the header has {width} "
                               f"(delimiter {delimiter!r})")
    with _gc_paused():
        cols = list(zip(*body)) if body else [() for _ in header]
        columns = {h: Column(h, text=list(c)) for h, c in zip(header, cols)}
    return DataTable(name, columns, body_lines)


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Millions of cells are millions of small objects, none of them cyclic: the cycle
    collector's passes over them would double the time a bench-size table takes to read."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


# --------------------------------------------------------------------------------------
# MATLAB
# --------------------------------------------------------------------------------------

# The classes scipy (v5) and h5py (v7.3) read. A file holding any other -- MATLAB objects:
# table, timetable, string, categorical, datetime, duration, a class of the lab's own -- is
# read through mat-io (``matio``, both versions), whose raw objects are converted here.
PLAIN_CLASSES = frozenset({"double", "single", "int8", "int16", "int32", "int64", "uint8", "uint16",
                           "uint32", "uint64", "logical", "char", "struct", "cell", "sparse"})
_ADVICE = ("copy it again or re-save it from MATLAB (save(file, names..., '-v7.3')); as a last "
           "resort export each table with writetable(T, 'T.csv')")


@dataclass
class MatTable:
    """A MATLAB ``table`` or ``timetable``: its variables as columns, (R,) or (R, k) arrays
    (numbers, text, durations and datetimes in seconds); a timetable's row times are the
    column named by its first dimension name (``Time``). ``unreadable`` names the variables
    that are neither numbers nor text, with their MATLAB class."""

    kind: str
    columns: dict[str, np.ndarray]
    unreadable: dict[str, str]


@dataclass(frozen=True)
class MatObject:
    """A MATLAB object that is neither a table nor a column (its class, for messages)."""

    classname: str


def matlab_class(v: Any) -> str:
    """The MATLAB class of a value :func:`read_variables` returned, for messages."""
    if isinstance(v, MatTable):
        return v.kind
    if isinstance(v, MatObject):
        return v.classname
    if isinstance(v, dict):
        return "struct"
    a = np.asarray(v)
    kinds = {"b": "logical", "U": "char", "O": "cell"}
    return kinds.get(a.dtype.kind, "double" if a.dtype == np.float64 else
                     "single" if a.dtype == np.float32 else a.dtype.name)


def _matio() -> Any:
    """mat-io, imported quietly (at import it sets a pandas option that pandas 3 deprecates)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import matio
    return matio


def _from_loadmat(v: Any, byte_order: str = "<") -> Any:
    """A value scipy.io.loadmat or matio (raw) read to ndarray (MATLAB shape), dict (struct),
    object array (cell), :class:`MatTable` or :class:`MatObject`."""
    if not isinstance(v, np.ndarray):
        return _from_object(v.classname, v.properties, byte_order) if _is_object(v) else v
    if v.dtype.names:
        if v.size != 1:
            raise ValueError("struct arrays (more than one element) are not supported")
        return {k: _from_loadmat(v[k].reshape(-1)[0], byte_order) for k in v.dtype.names}
    if v.dtype.kind == "O":
        out = np.empty(v.shape, dtype=object)
        for idx, x in np.ndenumerate(v):
            out[idx] = _from_loadmat(x, byte_order)
        return out
    return v


def _is_object(v: Any) -> bool:
    """Whether ``v`` is a MATLAB object as mat-io reads it raw (its class and properties)."""
    _matio()
    from matio.utils.matclass import MatlabOpaque

    return isinstance(v, MatlabOpaque)


def _cellstr(a: Any) -> list[str]:
    """A MATLAB cell array of char vectors (names) as a list of str."""
    return [str(np.asarray(x).reshape(-1)[0]) if np.size(x) else "" for x in np.asarray(a).reshape(-1)]


def _seconds(ms: np.ndarray) -> np.ndarray:
    """MATLAB's milliseconds (a duration's; a datetime's since 1970-01-01) as seconds, the
    decimal point moved exactly. A datetime's sub-millisecond part (stored as the imaginary
    part) is below a double's resolution of seconds since 1970 and is dropped."""
    return scale_values(np.asarray(ms).real, -3)


def _from_object(cls: str, props: Any, byte_order: str) -> Any:
    """A MATLAB object (matio's raw properties) as a table, an array of values or MatObject."""
    if cls in ("table", "timetable"):
        return _mat_table(cls, props, byte_order)
    if cls == "string":
        _matio()
        from matio.utils.converters.matstring import mat_to_string

        strings = mat_to_string(props, byte_order)
        return np.array(["" if x != x else str(x) for x in strings.reshape(-1).tolist()]).reshape(strings.shape)
    if cls == "categorical":  # codes 1..K name the categories, 0 is <undefined>
        names = np.array([""] + _cellstr(props["categoryNames"]))
        return names[np.asarray(props["codes"]).astype(np.int64)]
    if cls == "duration":
        return _seconds(props["millis"])
    if cls == "datetime":
        return _seconds(props["data"])
    return MatObject(cls)


def _flagged(struct: Any, choices: tuple[tuple[str, str], ...], plain: Any) -> list[str]:
    """Names a table keeps in several fields by MATLAB version: the first field whose flag
    is set (long names, original names), else ``plain``."""
    have = struct.dtype.names
    for flag, key in choices:
        if flag in have and np.size(struct[flag]) and bool(np.asarray(struct[flag]).reshape(-1)[0]):
            return _cellstr(struct[key])
    return _cellstr(plain)


def _row_times(rt: Any, n: int, byte_order: str) -> np.ndarray | str:
    """A timetable's row times in seconds: explicit, or regular (origin and step or rate);
    the MATLAB class when they are neither (a calendarDuration step)."""
    if not (isinstance(rt, np.ndarray) and rt.dtype.names):
        t = _from_loadmat(rt, byte_order)
        return t if isinstance(t, np.ndarray) and t.dtype.kind == "f" else matlab_class(t)
    r = rt.reshape(-1)[0]
    origin = _from_loadmat(r["origin"], byte_order)
    if bool(np.asarray(r["specifiedAsRate"]).reshape(-1)[0]):
        return origin.reshape(-1)[0] + np.arange(n) / float(np.asarray(r["sampleRate"]).reshape(-1)[0])
    step = _from_loadmat(r["stepSize"], byte_order)
    if not isinstance(step, np.ndarray) or step.dtype.kind != "f":
        return matlab_class(step)
    return origin.reshape(-1)[0] + np.arange(n) * step.reshape(-1)[0]


def _mat_table(cls: str, props: dict, byte_order: str) -> MatTable:
    """A MATLAB table or timetable from the properties MATLAB stores (as matio reads them)."""
    columns: dict[str, np.ndarray] = {}
    unreadable: dict[str, str] = {}
    if cls == "table":
        p = props["props"].reshape(-1)[0]
        data = props["data"]
        names = _flagged(p, (("useVariableNames2048", "VariableNames2048"),
                             ("useVariableNamesOriginal", "VariableNamesOriginal")), props["varnames"])
    else:
        p = props["any"].reshape(-1)[0]
        data = p["data"]
        names = _flagged(p, (("useVarNames2048", "varNames2048"), ("useVarNamesOrig", "varNamesOrig")),
                         p["varNames"])
        dim = _flagged(p, (("useDimNames2048", "dimNames2048"), ("useDimNamesOrig", "dimNamesOrig")),
                       p["dimNames"])[0]
        t = _row_times(p["rowTimes"], int(np.asarray(p["numRows"]).reshape(-1)[0]), byte_order)
        if isinstance(t, np.ndarray):
            columns[dim] = t.reshape(-1)
        else:
            unreadable[dim] = t
    for name, v in zip(names, np.asarray(data).reshape(-1)):
        v = _from_loadmat(v, byte_order)
        col = _as_column(v)
        if col is not None:
            columns[name] = col
        elif isinstance(v, np.ndarray) and v.ndim == 2 and v.dtype.kind in "biuf":
            columns[name] = v
        else:
            unreadable[name] = matlab_class(v)
    return MatTable(cls, columns, unreadable)


def _h5_string(d: np.ndarray) -> np.ndarray:
    """A MATLAB char array (uint16, stored transposed) to an array of row strings."""
    a = np.asarray(d).T
    if a.ndim == 1:
        a = a[None, :]
    return np.array(["".join(map(chr, row)).rstrip("\x00") for row in a.reshape(a.shape[0], -1)])


def _from_h5(f: h5py.File, obj: Any) -> Any:
    cls = obj.attrs.get("MATLAB_class", b"")
    cls = cls.decode() if isinstance(cls, bytes) else str(cls)
    if isinstance(obj, h5py.Group):
        return {k: _from_h5(f, obj[k]) for k in obj if not k.startswith("#")}
    if obj.attrs.get("MATLAB_empty", 0):
        dims = tuple(int(x) for x in np.asarray(obj[()]).reshape(-1)[::-1]) or (0, 0)
        return np.zeros(dims)
    data = obj[()]
    if cls == "char":
        return _h5_string(data)
    if cls == "cell" or (isinstance(data, np.ndarray) and data.dtype == h5py.ref_dtype):
        a = np.asarray(data).T
        out = np.empty(a.shape, dtype=object)
        for idx, ref in np.ndenumerate(a):
            out[idx] = _from_h5(f, f[ref])
        return out
    if isinstance(data, np.ndarray) and data.dtype.names and set(data.dtype.names) >= {"real", "imag"}:
        raise ValueError("complex arrays are not supported")
    a = np.asarray(data).T  # column-major on disk: MATLAB's R × k lies as k × R
    if cls == "logical":
        a = a.astype(bool)
    return a


def _whos(path: str | os.PathLike) -> dict[str, tuple[tuple[int, ...], str]]:
    """Each variable's MATLAB shape and class (mat-io's whosmat), {} when it cannot tell."""
    try:
        return dict(_matio().whosmat(path))
    except Exception:  # not a MAT-file (or a damaged one): the reader below says what
        return {}


def holds(whos: dict[str, tuple[tuple[int, ...], str]]) -> str:
    """What a MAT-file holds, ``whos``-style: ``T (table), bg (double 3×16)``."""
    def one(name: str, shape: tuple[int, ...], cls: str) -> str:
        size = "" if cls not in PLAIN_CLASSES else " " + "×".join(map(str, shape))
        return f"{name} ({cls}{size})"
    items = [one(k, tuple(s), c) for k, (s, c) in whos.items()]
    return ", ".join(items[:8]) + (f" and {len(items) - 8} more" if len(items) > 8 else "")


def _read_objects(path: str | os.PathLike) -> dict[str, Any]:
    """Every variable of a MAT-file holding MATLAB objects, through mat-io."""
    matio = _matio()
    from matio.utils.matheaders import read_mat_header

    byte_order = read_mat_header(path)[2] or "<"
    with warnings.catch_warnings():  # what matio cannot read comes back raw, and is named
        warnings.simplefilter("ignore")
        raw = matio.load_from_mat(path, raw_data=True)
    return {k: _from_loadmat(v, byte_order) for k, v in raw.items() if not k.startswith("__")}


def read_variables(path: str | os.PathLike) -> dict[str, Any]:
    """The variables of a ``.mat`` file, with MATLAB's shapes: structs become dicts, MATLAB
    tables and timetables :class:`MatTable`, strings, categoricals, durations and datetimes
    arrays (text, seconds), other objects :class:`MatObject`."""
    name = os.fspath(path)
    if not os.path.exists(path):
        raise DatasetError(f"{name}: no such file")
    whos = _whos(path)
    try:
        if any(cls and cls not in PLAIN_CLASSES for _, cls in whos.values()):  # no class: HDF5 data
            return _read_objects(path)
        if h5py.is_hdf5(path):  # MATLAB v7.3
            with h5py.File(path, "r") as f:
                return {k: _from_h5(f, f[k]) for k in f if not k.startswith("#")}
        from scipy.io import loadmat, whosmat

        raw = loadmat(path, squeeze_me=False, struct_as_record=True, chars_as_strings=True)
        out = {k: _from_loadmat(v) for k, v in raw.items() if not k.startswith("__")}
        for var, _, cls in whosmat(path):  # loadmat reads MATLAB logical as uint8
            if cls == "logical" and isinstance(out.get(var), np.ndarray):
                out[var] = out[var].astype(bool)
        return out
    except DatasetError:
        raise
    except Exception as e:  # scipy, h5py and matio raise many kinds on a damaged or foreign file
        what = (f"; it holds {holds(whos)}: {_ADVICE}" if whos else
                "; not even its list of variables reads: a damaged, cut-short or non-MATLAB file; "
                "copy it again from the original or re-save it from MATLAB")
        raise DatasetError(f"{name}: cannot read the MATLAB file ({type(e).__name__}: {e}){what}") from None


def _as_column(v: Any) -> np.ndarray | None:
    """A vector variable as a 1-D array (numbers or strings), or None."""
    if isinstance(v, np.ndarray) and v.dtype.kind == "O":
        flat = v.reshape(-1)
        if all(isinstance(x, np.ndarray) and x.dtype.kind == "U" and x.size <= 1 for x in flat):
            return np.array([str(x.reshape(-1)[0]) if x.size else "" for x in flat])
        return None
    if not isinstance(v, np.ndarray) or v.dtype.kind not in "biufU":
        return None
    if v.dtype.kind == "U":
        return v.reshape(-1) if v.ndim <= 1 or min(v.shape) == 1 else None
    if v.ndim <= 1:
        return v.reshape(-1)
    if v.ndim == 2 and min(v.shape) == 1:
        return v.reshape(-1)
    return None


def _matrix_columns(columns: dict[str, Column], key: str, v: np.ndarray) -> None:
    for j in range(v.shape[1]):
        columns[f"{key}(:,{j + 1})"] = Column(f"{key}(:,{j + 1})", values=v[:, j])


def mat_tables(variables: dict[str, Any], taken: tuple[str | None, ...] = ()) -> list[str]:
    """The MATLAB tables (and timetables) among a file's variables, but those ``taken``."""
    return [k for k, v in variables.items() if isinstance(v, MatTable) and k not in taken]


def pick_table(path: str | os.PathLike, variables: dict[str, Any], name: str | None, key: str,
               mapping_file: str, taken: tuple[str | None, ...] = ()) -> tuple[str | None, str | None]:
    """The MATLAB table to read and a note: ``name`` (mapping key ``key``) when given; else
    the file's only table (not ``taken`` by another key), noted; else None (the file's
    variables are the columns). Several tables and no name: refused, naming them."""
    where = os.fspath(path)
    tables = mat_tables(variables, taken)
    if name is not None:
        v = variables.get(name)
        if isinstance(v, MatTable):
            return name, None
        if v is not None:
            raise ProcedureError(f"{mapping_file}: {key}: {name!r} in {where} is a MATLAB "
                                 f"{matlab_class(v)}, not a table")
        near = difflib.get_close_matches(name, list(variables), n=3, cutoff=0.5)
        raise ProcedureError(f"{mapping_file}: {key}: no variable {name!r} in {where} (" + (
            f"close matches: {', '.join(map(repr, near))}" if near else
            f"tables: {', '.join(map(repr, tables)) or 'none'}") + ")")
    if len(tables) > 1:
        raise ProcedureError(f"{mapping_file}: {key}: missing: {where} holds {len(tables)} MATLAB "
                             f"tables ({', '.join(map(repr, tables))}); name the one to read")
    if tables:
        return tables[0], f"read the MATLAB {variables[tables[0]].kind} {tables[0]!r}, the only one in {where} ({key})"
    return None, None


def mat_table(path: str | os.PathLike, variables: dict[str, Any], struct: str | None = None,
              mapping_file: str = "", table: str | None = None) -> DataTable:
    """The columns of a ``.mat`` file: the variables of the MATLAB table ``table``; else its
    vector variables (and a struct's fields, which win over a variable of the same name).
    ``name(:,j)`` is column j (1-based) of a 2-D numeric matrix ``name``."""
    name = os.fspath(path)
    columns: dict[str, Column] = {}
    if table is not None:
        t = variables[table]
        for key, v in t.columns.items():
            if v.ndim == 1:
                columns[key] = Column(key, values=v)
            else:
                _matrix_columns(columns, key, v)
        return DataTable(name, columns, unreadable=t.unreadable)
    if struct is not None:
        v = variables.get(struct)
        if not isinstance(v, dict):
            what = "not in the file" if v is None else "not a struct"
            near = difflib.get_close_matches(struct, list(variables), n=3, cutoff=0.5)
            raise ProcedureError(f"{mapping_file}: table.struct: {struct!r} is {what} {name}"
                                 + (f" (close matches: {', '.join(map(repr, near))})" if near else ""))
        variables = {**{k: x for k, x in variables.items() if k != struct}, **v}  # fields win
    objects = {k: v.classname for k, v in variables.items() if isinstance(v, MatObject)}
    for key, v in variables.items():
        col = _as_column(v)
        if col is not None:
            columns[key] = Column(key, values=col)
        elif isinstance(v, np.ndarray) and v.ndim == 2 and v.dtype.kind in "biuf":
            _matrix_columns(columns, key, v)
    return DataTable(name, columns, unreadable=objects)

