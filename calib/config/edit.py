"""Editing a bench file in place of the user's hand: new values, the user's comments and layout kept.

``calib register …`` changes a few registration values of a bench file (and records how it
measured them under ``[registrations.<name>]``). :class:`BenchFileEdit` reads the file's own
text with :mod:`tomlkit`, which keeps every comment, blank line and key order, and its
*effective* data (the ``extends`` chain merged, as :func:`calib.config.loader.load_toml_extending`
gives it). Only the lines of the changed keys change; every other byte of the file is kept.

* :meth:`BenchFileEdit.set` replaces a key the file has (its line's trailing comment kept),
  or adds a key the file does not have (one only its ``extends`` parent has, or none) to the
  file's own table, creating the table (``[a.b]``, after the parent table's last sub-table,
  or at the end of the file) when the file has none.
* Numbers are written short and exactly: a float is rounded to 10 significant digits
  (:data:`SIGNIFICANT_DIGITS`: at most half a unit of the 10th digit, i.e. under 5e-11 on a
  value below 1 — 0.05 nm on a coordinate under 1 m, 5e-11 rad on an angle under 1 rad,
  5e-10 rad on one under 10 rad; far below any bench's measurement) and written as the
  shortest text that reads back as exactly that double (``repr``). Vectors are one line; a
  matrix (a list of lists) is one row per line.
* :meth:`BenchFileEdit.text` is the new file as it reads from a destination: an
  ``extends = "…"`` path is rewritten relative to the destination's folder so it names the
  same parent file.
* :meth:`BenchFileEdit.write` (a new file) and :meth:`BenchFileEdit.write_in_place` (the
  same file, after a backup beside it) first write the text to a temporary file in the
  destination's folder and load it as a bench (:func:`calib.config.bench.load_bench`, or
  the ``validate`` given); a file that would not load is refused (:class:`ProcedureError`
  naming the key) and nothing is published. Publication is atomic (:mod:`calib.data.files`).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tomllib
from collections.abc import Callable, Mapping
from datetime import UTC, date, datetime, time, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit
from tomlkit.container import OutOfOrderTableProxy
from tomlkit.exceptions import ParseError, TOMLKitError
from tomlkit.items import AoT, Comment, InlineTable, Item, Null, Table, Whitespace

from calib.config.loader import ProcedureError, load_toml_extending, merge_tables
from calib.data.files import OutputError, atomic_path, check_output

#: Significant digits a float keeps when written (see the module docstring).
SIGNIFICANT_DIGITS = 10
#: The comment line written above a ``[registrations.<name>]`` table made by :meth:`set_record`.
RECORD_COMMENT = "# written by calib register (replaced by the next registration of this name)"
#: Backups made by :meth:`BenchFileEdit.write_in_place`: ``<file name>.bak-<UTC stamp>``.
BACKUP_STAMP = "%Y%m%dT%H%M%SZ"

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_INDENT = "    "


# --------------------------------------------------------------------------------------
# values: normalised Python values and their TOML text
# --------------------------------------------------------------------------------------


def short_float(x: float) -> float:
    """``x`` rounded to :data:`SIGNIFICANT_DIGITS` significant digits (the value written)."""
    return float(f"{float(x):.{SIGNIFICANT_DIGITS}g}")


def float_text(x: float) -> str:
    """The TOML text of a finite float: :func:`short_float`, then the shortest text reading back
    as that double (``repr``), with a plain exponent (``1e-5``, not ``1e-05``)."""
    s = repr(short_float(x))
    if "e" in s:
        mant, exp = s.split("e")
        s = f"{mant}e{int(exp)}"
    return s


def _normalise(value: Any, where: str) -> Any:
    """A plain Python value for a TOML file: numpy to Python, tuples to lists, floats rounded
    (:func:`short_float`); a non-finite float is refused naming ``where``."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ProcedureError(f"{where}: not a finite number ({value!r}); nothing written")
        return short_float(value)
    if isinstance(value, (str, datetime, date, time)):
        return value
    if isinstance(value, (list, tuple)):
        return [_normalise(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        return {str(k): _normalise(v, f"{where}.{k}") for k, v in value.items()}
    raise TypeError(f"{where}: cannot write a {type(value).__name__} to a TOML file")


def _key_text(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else tomlkit.item(k).as_string()


def _datetime_text(v: date | time) -> str:
    if isinstance(v, datetime) and v.utcoffset() == timedelta(0):
        return v.replace(tzinfo=None).isoformat() + "Z"
    return v.isoformat()


def _value_text(v: Any, indent: str = "") -> str:
    """TOML text of a normalised value: a list of lists or of tables one element per line
    (indented by 4 spaces past ``indent``), any other list on one line, a table inline."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return float_text(v)
    if isinstance(v, str):
        return tomlkit.item(v).as_string()
    if isinstance(v, (datetime, date, time)):
        return _datetime_text(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key_text(k)} = {_value_text(x)}" for k, x in v.items()) + "}"
    if v and all(isinstance(x, (list, dict)) for x in v):
        inner = indent + _INDENT
        return "[\n" + "".join(f"{inner}{_value_text(x, inner)},\n" for x in v) + indent + "]"
    return "[" + ", ".join(_value_text(x) for x in v) + "]"


def _value_item(v: Any) -> Item:
    """A tomlkit item whose text is :func:`_value_text` (parsed back, so it is valid TOML)."""
    return tomlkit.value(_value_text(v))


def _same(a: Any, b: Any) -> bool:
    """Equal as file values (an int and a float of the same value are the same; a bool is
    only a bool)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def _missing_keys(old: Mapping, new: Mapping, prefix: str) -> str | None:
    """The first dotted key of ``old`` (recursively) that ``new`` lacks."""
    for k, v in old.items():
        if k not in new:
            return f"{prefix}.{k}"
        if isinstance(v, Mapping) and isinstance(new[k], Mapping):
            found = _missing_keys(v, new[k], f"{prefix}.{k}")
            if found:
                return found
    return None


# --------------------------------------------------------------------------------------
# tomlkit structure helpers
# --------------------------------------------------------------------------------------


def _is_table(v: Any) -> bool:
    return isinstance(v, (Table, InlineTable, OutOfOrderTableProxy))


def _tail_container(tbl: Table):
    """The container a table's text ends in: its last sub-table's (recursively), or its own."""
    c = tbl.value
    while True:
        items = [v for k, v in c.body if not isinstance(v, (Whitespace, Comment, Null))]
        if items and isinstance(items[-1], Table):
            c = items[-1].value
        else:
            return c


def _pop_trailing_trivia(container) -> list[Item]:
    """Remove and return the comments and blank lines that end a container (the text between
    a table's last key and the next header: comments there belong to what follows)."""
    out: list[Item] = []
    body = container.body
    while body and body[-1][0] is None and isinstance(body[-1][1], (Whitespace, Comment)):
        out.append(body.pop()[1])
    return out[::-1]


def _ends_blank(tbl: Table) -> bool:
    body = _tail_container(tbl).body
    return bool(body) and isinstance(body[-1][1], Whitespace)


# --------------------------------------------------------------------------------------
# the editor
# --------------------------------------------------------------------------------------


class BenchFileEdit:
    """A bench file being edited (see the module docstring).

    Tables are named dotted (``"tracker.tracker_to_array"``); keys are one name. ``extends``
    is not set through :meth:`set`: :meth:`text` keeps it naming the same parent file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._bytes = self.path.read_bytes()
        except FileNotFoundError:
            raise ProcedureError(f"{self.path}: no such file") from None
        except OSError as e:
            raise ProcedureError(f"{self.path}: cannot be read ({e.strerror or e})") from None
        try:
            self._source = self._bytes.decode("utf-8")
        except UnicodeDecodeError as e:
            line = self._bytes[: e.start].count(b"\n") + 1
            raise ProcedureError(f"{self.path}: line {line}: not UTF-8 text") from None
        try:
            self._doc = tomlkit.parse(self._source)
        except ParseError as e:
            raise ProcedureError(f"{self.path}: line {e.line}: not valid TOML ({e})") from None
        except TOMLKitError as e:  # e.g. a key defined twice
            raise ProcedureError(f"{self.path}: not valid TOML ({e})") from None
        try:
            own = tomllib.loads(self._source)
        except tomllib.TOMLDecodeError as e:
            raise ProcedureError(f"{self.path}: not valid TOML: {e}") from None
        extends = own.get("extends")
        if extends is not None and not isinstance(extends, str):
            raise ProcedureError(f"{self.path}: extends: expected the path of a TOML file, "
                                 f"got {type(extends).__name__}")
        self._extends = extends
        self._parent_file: Path | None = None
        self._parent: dict = {}
        if extends is not None:
            self._parent_file = (self.path.parent / extends).resolve()
            self._parent = load_toml_extending(self.path.parent / extends, (self.path.resolve(),)).data
        self._changed: list[str] = []
        self._made: set[str] = set()  # tables this edit made (dotted)

    # ------------------------------------------------------------------ reading

    def effective(self) -> dict:
        """The merged data of the file as edited so far, as :func:`load_toml_extending` gives
        it (``extends`` removed, the parent chain's tables merged key by key)."""
        own = self._doc.unwrap()
        own.pop("extends", None)
        return merge_tables(self._parent, own)

    def has(self, table: str, key: str) -> bool:
        """Whether ``key`` is in the effective table ``table`` (from this file or a parent)."""
        d: Any = self.effective()
        for part in self._parts(table):
            if not isinstance(d, dict) or part not in d:
                return False
            d = d[part]
        return isinstance(d, dict) and key in d

    @property
    def changed(self) -> list[str]:
        """The dotted keys set or recorded so far (in order)."""
        return list(self._changed)

    # ------------------------------------------------------------------ editing

    def set(self, table: str, key: str, value: Any) -> None:
        """Set ``table.key`` to ``value`` (a float, int, bool, str, datetime, or a list of them,
        or a list of lists: numpy arrays are fine) in this file.

        A key the file has keeps its line, its trailing comment and its place; an unchanged
        value (equal once rounded, :func:`short_float`) keeps its text too. A key the file
        does not have is added to the file's own table, which is created when missing."""
        where = f"{table}.{key}"
        if not table and key == "extends":
            raise ProcedureError("extends: not set by an edit (the written file keeps naming the same parent)")
        v = _normalise(value, where)
        if isinstance(v, dict):
            raise TypeError(f"{where}: set one key at a time (a table is set_record's)")
        container = self._table(table, create=True)
        if key in container:
            old = container[key]
            if _is_table(old) or isinstance(old, AoT):
                raise ProcedureError(f"{self.path}: {where}: is a table in the file, not a value")
            if _same(_plain(old), v):
                return
        made = table in self._made and isinstance(container, Table)
        if made:
            _pop_trailing_trivia(container.value)
        container[key] = _value_item(v)
        if made and not _ends_blank(container):
            _tail_container(container).append(None, tomlkit.nl())  # a blank line before the next header
        self._changed.append(where)

    def set_record(self, name: str, record: Mapping[str, Any]) -> None:
        """Write (or replace) the table ``[registrations.<name>]`` with ``record``: values as
        :meth:`set` writes them, nested mappings as sub-tables ``[registrations.<name>.<key>]``,
        a list of mappings as an array of inline tables (one per line), a list of lists as an
        array (one row per line). A new record goes at the end of ``[registrations]`` (made at
        the end of the file) under the comment line :data:`RECORD_COMMENT`; a record the file
        has is replaced where it is (comments around it kept). A parent file's record of the
        same name with a key the new one lacks is refused: the merge would keep the stale key."""
        if not _BARE_KEY.fullmatch(name):
            raise ValueError(f"registrations.{name}: a record name is letters, digits, _ and -")
        rec = _normalise(dict(record), f"registrations.{name}")
        parent_rec = self._parent.get("registrations", {})
        parent_rec = parent_rec.get(name) if isinstance(parent_rec, dict) else None
        if isinstance(parent_rec, dict):
            stale = _missing_keys(parent_rec, rec, f"registrations.{name}")
            if stale:
                raise ProcedureError(f"{self.path}: {stale}: set in the parent file {self._extends} and "
                                     f"not in the new record; the merged record would keep it")
        if "registrations" not in self._doc:
            self._doc.append("registrations", tomlkit.table(is_super_table=True))
        regs = self._table("registrations", create=False)
        new = _record_table(rec)
        if name in regs and isinstance(regs[name], Table):
            # the comments and blank lines after the old record's last key lead to what follows
            # it (the next record's comment line): they stay, after the new record's last key
            tail = _pop_trailing_trivia(_tail_container(regs[name]))
            regs[name] = new  # keeps the old header's place and trivia
            if tail:
                _pop_trailing_trivia(_tail_container(new))
                dest = _tail_container(new)
                for item in tail:
                    dest.append(None, item)
        else:
            if name in regs:
                del regs[name]
            before = self._doc.as_string()
            new.trivia.indent = ("" if before.endswith("\n\n") or not before else "\n") + RECORD_COMMENT + "\n"
            regs.append(name, new)
        self._changed.append(f"registrations.{name}")

    # ------------------------------------------------------------------ text and files

    def text(self, dest: str | Path | None = None) -> str:
        """The edited file's text as written to ``dest`` (``None``: beside the source). An
        ``extends`` path is rewritten, when ``dest`` lies in another folder, to the relative
        path from that folder to the same parent file (an absolute path when none exists, e.g.
        another drive; one already absolute is kept)."""
        text = self._doc.as_string()
        if text.endswith("\n\n") and not self._source.endswith("\n\n"):
            text = text.rstrip("\n") + "\n"  # a table made at the end leaves no blank line behind it
        if self._extends is None or dest is None or os.path.isabs(self._extends):
            return text
        dest_dir = Path(dest).parent.resolve()
        if dest_dir == self.path.parent.resolve():
            return text
        try:
            rel = Path(os.path.relpath(self._parent_file, dest_dir)).as_posix()
        except ValueError:  # another drive
            rel = self._parent_file.as_posix()
        doc = tomlkit.parse(text)
        doc["extends"] = rel  # keeps the line's place and comment
        return doc.as_string()

    def write(self, dest: str | Path, *, overwrite: bool = False,
              validate: Callable[[Path], Any] | None = None) -> Path:
        """Write the edited file as a new file ``dest``, checked first
        (:func:`calib.data.files.check_output`: an existing ``dest`` only with ``overwrite``,
        its folder must exist; :class:`OutputError`) and never the source itself (that is
        :meth:`write_in_place`). The text is loaded by ``validate`` (default
        :func:`calib.config.bench.load_bench`) from a temporary file in ``dest``'s folder
        before it is published atomically; a failure is a :class:`ProcedureError` and
        nothing is written. Returns ``dest``."""
        dest = Path(dest)
        check_output(dest, overwrite=overwrite)
        if _same_file(dest, self.path):
            raise OutputError(f"{dest}: is the bench file being edited; replace it in place "
                              f"(with a backup) instead")
        text = self.text(dest)
        with atomic_path(dest, overwrite=overwrite, suffix=".toml") as tmp:
            _write(tmp, text)
            self._validate(Path(tmp), dest, validate)
        return dest

    def write_in_place(self, *, backup_suffix: str | None = None,
                       validate: Callable[[Path], Any] | None = None) -> Path:
        """Replace the source file with the edited text, after copying it to
        ``<file name><backup_suffix>`` beside it (default ``.bak-<UTC YYYYmmddTHHMMSSZ>``; an
        existing backup is never replaced: ``-1``, ``-2`` … are appended). Refused
        (:class:`ProcedureError`) when the file changed on disk since it was read, or when
        the new text does not load (``validate``, as :meth:`write`); nothing is written then.
        The new file keeps the old one's permissions. Returns the backup's path."""
        self._check_unchanged()
        text = self.text(None)
        with atomic_path(self.path, overwrite=True, suffix=".toml") as tmp:
            _write(tmp, text)
            shutil.copymode(self.path, tmp)
            self._validate(Path(tmp), self.path, validate)
            backup = self._backup(backup_suffix)
            try:
                self._check_unchanged()
            except ProcedureError:
                backup.unlink()
                raise
        self._bytes, self._source = text.encode("utf-8"), text
        return backup

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _parts(table: str) -> list[str]:
        parts = table.split(".") if table else []
        if any(not p for p in parts):
            raise ValueError(f"{table!r}: not a dotted table name")
        return parts

    def _table(self, table: str, *, create: bool):
        """The tomlkit container of ``table`` in this file (made when missing with ``create``;
        else ``None``)."""
        c: Any = self._doc
        done: list[str] = []
        for part in self._parts(table):
            done.append(part)
            if part not in c:
                if not create:
                    return None
                if isinstance(c, InlineTable):
                    c[part] = tomlkit.inline_table()
                else:
                    c[part] = tomlkit.table(is_super_table=len(done) < len(self._parts(table)))
                    self._made.add(".".join(done))
            c = c[part]
            if not _is_table(c):
                raise ProcedureError(f"{self.path}: {'.'.join(done)}: is a {type(c).__name__.lower()} "
                                     f"in the file, not a table")
        return c

    def _validate(self, tmp: Path, dest: Path, validate: Callable[[Path], Any] | None) -> None:
        if validate is None:
            from calib.config.bench import load_bench  # bench.py imports the plant: only when writing
            validate = load_bench
        try:
            validate(tmp)
        except (ProcedureError, ValueError) as e:
            msg = str(e).replace(str(tmp), str(dest))
            what = ", ".join(self._changed) or "nothing"
            raise ProcedureError(f"{dest}: the edited bench file does not load (changed: {what}): "
                                 f"{msg}; nothing written") from None

    def _check_unchanged(self) -> None:
        try:
            now = self.path.read_bytes()
        except OSError:
            now = None
        if now != self._bytes:
            raise ProcedureError(f"{self.path}: changed since it was read; run again")

    def _backup(self, suffix: str | None) -> Path:
        suffix = suffix if suffix is not None else ".bak-" + datetime.now(UTC).strftime(BACKUP_STAMP)
        base = self.path.name + suffix
        for n in range(10_000):
            cand = self.path.with_name(base if n == 0 else f"{base}-{n}")
            if cand.exists():
                continue
            try:
                with atomic_path(cand, overwrite=False) as tmp:
                    Path(tmp).write_bytes(self._bytes)
                    shutil.copystat(self.path, tmp)
            except OutputError:  # made by another writer meanwhile
                continue
            return cand
        raise ProcedureError(f"{self.path}: no free backup name {base}-N")


def _plain(item: Any) -> Any:
    return item.unwrap() if hasattr(item, "unwrap") else item


def _record_table(rec: dict) -> Table:
    """A tomlkit table of a normalised record: plain keys first, then sub-tables; ends in a
    blank line."""
    t = tomlkit.table()
    for k, v in rec.items():
        if not isinstance(v, dict):
            t.add(k, _value_item(v))
    for k, v in rec.items():
        if isinstance(v, dict):
            t.add(k, _record_table(v))
    if not _ends_blank(t):
        _tail_container(t).append(None, tomlkit.nl())
    return t


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def _write(path: str, text: str) -> None:
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(text)
