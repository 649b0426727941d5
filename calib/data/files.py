"""Writing output files, once for every command: atomic publication, ownership, hashes, JSON.

The one rule for every file a command writes: it is either **published whole** or **written
resumably**.

- Published whole (:func:`atomic_path`, :func:`publish`): the content is written to a
  temporary file beside the target, flushed to disk (fsync), given the usual permissions,
  and only then moved into place (the folder flushed too), so a crash, Ctrl-C, SIGKILL or
  full disk never leaves a half-written file under the target's name. A temporary file is
  named ``.<name>.<pid>.<random>.tmp``: the next run of any command on that output
  (:func:`check_output`, :func:`temp_beside`) removes those whose writer is no longer
  running (:func:`remove_stale_temps`). Without ``overwrite`` an existing target is never
  replaced; the check is made again at the moment of publication (a hard link that fails
  if the name exists), so two runs racing for one name cannot clobber each other.
- Written resumably (``calib collect``'s :class:`~calib.data.writer.DatasetWriter`, the
  LUT's ``<out>.partial``): each unit flushed to disk, the file a valid prefix that says how
  many units were planned, and ``--resume`` continues it.

**An output is owned while it is written**: inside a command (:func:`command_scope`, which
the command line opens around every command) :func:`check_output` takes a lock beside the
output, ``.<name>.lock``, made atomically (it holds the writer's pid and command); a second
writer of the same output is refused in one line naming the other process
(:class:`OutputBusy`), a lock whose process is gone is taken over with a note, and the
scope's end releases it.

JSON is written by :func:`write_json`: numpy values become Python values and non-finite
floats become ``null``, so the file opens in any JSON reader (MATLAB's ``jsondecode``,
Python's ``json``, a browser).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import CalibError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


class OutputError(CalibError):
    """An output path that cannot be written (exists, folder missing, not a file); one line."""


class OutputBusy(OutputError):
    """An output another running process is writing (its lock is held); one line naming it."""


# ---------------------------------------------------------------- writers and their pids
def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` is running (a zombie, killed but not yet reaped, is not)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):
        return True


def _temp_pattern(name: str) -> re.Pattern:
    return re.compile(r"\." + re.escape(name) + r"\.(\d+)\.[A-Za-z0-9_]+\.tmp")


def remove_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of ``path`` (``.<name>.<pid>.<random>.tmp…``) whose writer
    is no longer running — what a killed run left; returns those removed."""
    p = Path(os.path.abspath(os.fspath(path)))
    folder, pattern = p.parent, _temp_pattern(p.name)
    removed: list[Path] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for n in names:
        m = pattern.match(n)
        if m and int(m.group(1)) != os.getpid() and not pid_alive(int(m.group(1))):
            try:
                os.unlink(folder / n)
                removed.append(folder / n)
            except OSError:
                pass
    return removed


# ---------------------------------------------------------------- who owns an output
@dataclass
class CommandScope:
    """One command's run: its name (written in its locks), where its notes go, the locks it
    took (released when it ends) and what it published."""

    command: str
    note: Callable[[str], None] | None = None
    locks: list[Path] = field(default_factory=list)
    published: list[str] = field(default_factory=list)
    caveats: list[str] = field(default_factory=list)  # carried by every JSON and HDF5 output


def add_caveat(text: str) -> None:
    """Something every output of the running command must say (it was built on an
    incomplete run): a JSON document written gets a ``caveats`` list, an HDF5 file a
    ``/@caveats`` attribute (:func:`json_text`, :func:`publish`)."""
    scope = current_scope()
    if scope is not None and text not in scope.caveats:
        scope.caveats.append(text)


def _caveats() -> list[str]:
    return [c for s in _scopes for c in s.caveats]


_scopes: list[CommandScope] = []
_held: set[str] = set()  # lock files this process holds


@contextlib.contextmanager
def command_scope(command: str, note: Callable[[str], None] | None = None) -> Iterator[CommandScope]:
    """Run a command: the outputs it checks are locked until it ends (nested scopes — a step
    of ``calib demo`` — release only the locks they took)."""
    scope = CommandScope(command, note)
    _scopes.append(scope)
    try:
        yield scope
    finally:
        _scopes.remove(scope)
        release_locks(scope)


def release_locks(scope: CommandScope) -> None:
    """Release the locks ``scope`` took (a command that failed does so before taking back
    the folders it made)."""
    while scope.locks:
        _release(scope.locks.pop())


def current_scope() -> CommandScope | None:
    return _scopes[-1] if _scopes else None


def lock_path(path: str | os.PathLike) -> Path:
    """The lock of an output: ``.<name>.lock`` beside it."""
    p = Path(os.path.abspath(os.fspath(path)))
    return p.parent / f".{p.name}.lock"


def _read_lock(lock: Path) -> tuple[int, str]:
    try:
        text = lock.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return 0, ""
    head, _, rest = text.partition("\n")
    pid, _, command = head.partition(" ")
    try:
        return int(pid), command.strip() or "?"
    except ValueError:
        return 0, "?"


def _link_lock(lock: Path, body: str) -> bool:
    """Make ``lock`` with ``body`` atomically (it appears whole, or not at all); False when
    it exists."""
    # named as any temp of the lock file (.<lock name>.<pid>.<random>.tmp): one a killed writer
    # left is removed by the next run (remove_stale_temps(lock) in own_output)
    fd, tmp = tempfile.mkstemp(prefix=f".{lock.name}.{os.getpid()}.", suffix=".tmp", dir=lock.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(body)
        try:
            os.link(tmp, lock)
        except FileExistsError:
            return False
        except OSError:  # a filesystem without hard links
            try:
                fd2 = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd2, "w", encoding="utf-8") as f:
                f.write(body)
        return True
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def own_output(path: str | os.PathLike, said: str = "") -> None:
    """Take the lock of output ``path`` for the running command (no-op outside a
    :func:`command_scope`, or when this process holds it already). :class:`OutputBusy` when a
    running process holds it; a lock left by a process that is gone is taken over with a
    note. ``said`` names the output as the user typed it."""
    scope = current_scope()
    if scope is None:
        return
    lock = lock_path(path)
    if str(lock) in _held or not lock.parent.is_dir():
        return
    said = said or os.fspath(path)
    remove_stale_temps(lock)
    body = f"{os.getpid()} {scope.command}\n{time.strftime('%Y-%m-%d %H:%M:%S')}\n"
    for _ in range(5):
        if _link_lock(lock, body):
            _held.add(str(lock))
            scope.locks.append(lock)
            return
        pid, command = _read_lock(lock)
        if pid == os.getpid():  # ours, from an earlier command of this process that did not end cleanly
            _held.add(str(lock))
            scope.locks.append(lock)
            return
        if pid and pid_alive(pid):
            raise OutputBusy(f"{said}: being written by process {pid} ({command}); wait for it to finish or "
                             "stop it, then run again")
        if not pid and lock.exists() and time.time() - lock.stat().st_mtime < 5.0:
            time.sleep(0.2)  # a lock being made this instant
            continue
        # named as a temp of the lock, so that a run killed right here leaves nothing the next one keeps
        stale = lock.with_name(f".{lock.name}.{os.getpid()}.stale.tmp")
        try:
            os.rename(lock, stale)  # only one taker wins the rename
        except FileNotFoundError:
            continue
        if _read_lock(stale)[0] != pid:  # we took a live lock made meanwhile: give it back
            with contextlib.suppress(OSError):
                os.link(stale, lock)
            with contextlib.suppress(OSError):
                os.unlink(stale)
            continue
        with contextlib.suppress(OSError):
            os.unlink(stale)
        if scope.note is not None:
            scope.note(f"{said}: took over the lock of process {pid or '?'} ({command}), which is no longer "
                       "running; what it left is checked as usual")
    raise OutputBusy(f"{said}: cannot take its lock {lock}; another process keeps taking it")


def _release(lock: Path) -> None:
    _held.discard(str(lock))
    if _read_lock(lock)[0] == os.getpid():
        with contextlib.suppress(OSError):
            lock.unlink()


def check_output(path: str | os.PathLike, *, overwrite: bool = False, option: str = "",
                 new_folder: bool = False) -> Path:
    """Refuse, before any work starts, an output that would overwrite a file (unless
    ``overwrite``) or that lies in a folder that does not exist (unless ``new_folder``: the
    caller makes it, see :func:`prepare_outputs`). ``option`` names the CLI option the path
    came from, so the message says what the user typed."""
    p = Path(path)
    said = f"{option} {path}" if option else str(path)
    if p.parent.is_dir() and not p.is_dir():
        own_output(p, said)  # before the checks: a second writer is refused here
        remove_stale_temps(p)
    if p.is_dir():
        raise OutputError(f"{said}: is a folder; give a file name")
    if p.exists() and not overwrite:
        raise OutputError(f"{said}: file exists; pass --overwrite to replace it")
    parent = p.parent if str(p.parent) else Path(".")
    for up in (parent, *parent.parents):  # the nearest folder that exists must be a folder
        if up.exists():
            if not up.is_dir():
                raise OutputError(f"{said}: {up} is a file, not a folder")
            break
    if not new_folder and not parent.is_dir():
        raise OutputError(f"{said}: folder {parent} does not exist")
    return p


def is_stdout(path: str | os.PathLike | None) -> bool:
    """``-`` as an output path means standard output (text outputs only)."""
    return path is not None and os.fspath(path) == "-"


def prepare_outputs(outputs, *, overwrite: bool = False) -> list[Path]:
    """The one check of a command's outputs, before any work: every ``(path, option)`` is
    checked (:func:`check_output`; ``None`` and ``-`` are skipped), and only when all pass
    are their missing folders made. Returns the folders made, for the command to say so."""
    todo = [(p, o) for p, o in outputs if p is not None and not is_stdout(p)]
    for p, o in todo:
        check_output(p, overwrite=overwrite, option=o, new_folder=True)
    made: list[Path] = []
    for p, o in todo:
        parent = Path(p).parent
        if str(parent) and not parent.is_dir():
            parent.mkdir(parents=True)
            made.append(parent)
        own_output(p, f"{o} {p}" if o else str(p))  # those in a folder just made
    return made


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a file's content (or a folder's entries) to disk (best effort on filesystems
    that cannot)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _usual_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def temp_beside(path: str | os.PathLike, suffix: str = "") -> str:
    """A new empty temporary file in the target's folder (same filesystem, so the final
    rename is atomic), named ``.<name>.<pid>.<random>.tmp<suffix>`` so that a later run
    removes it if this process dies first (:func:`remove_stale_temps`, done here too).
    ``suffix`` keeps an extension that a writer looks at (``.png``)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    remove_stale_temps(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.{os.getpid()}.", suffix=".tmp" + suffix,
                               dir=folder)
    os.close(fd)
    os.chmod(tmp, _usual_mode())  # mkstemp's 0600 → the permissions a plain open() gives
    return tmp


def publish(tmp: str | os.PathLike, path: str | os.PathLike, *, overwrite: bool = True) -> None:
    """Move a finished temporary file to ``path`` atomically, after flushing it to disk.
    Without ``overwrite`` an existing ``path`` is never replaced (:class:`OutputError`)."""
    tmp, path = os.fspath(tmp), os.fspath(path)
    _mark_caveats(tmp)
    fsync_file(tmp)
    _put_in_place(tmp, path, overwrite)
    fsync_file(os.path.dirname(os.path.abspath(path)))  # the new name survives a power cut too
    scope = current_scope()
    if scope is not None:
        scope.published.append(path)


def _mark_caveats(tmp: str) -> None:
    """An HDF5 output of a command with caveats says them (``/@caveats``)."""
    caveats = _caveats()
    if not caveats:
        return
    with open(tmp, "rb") as f:
        if f.read(8) != HDF5_SIGNATURE:
            return
    import h5py

    with h5py.File(tmp, "a") as h:
        h.attrs["caveats"] = "; ".join(caveats)


def _put_in_place(tmp: str, path: str, overwrite: bool) -> None:
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)  # fails if path exists: no race with another writer
    except FileExistsError:
        raise OutputError(f"{path}: file exists; refusing to overwrite it") from None
    except OSError:  # a filesystem without hard links
        if os.path.exists(path):
            raise OutputError(f"{path}: file exists; refusing to overwrite it") from None
        os.replace(tmp, path)
        return
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, overwrite: bool = True, suffix: str = "") -> Iterator[str]:
    """``with atomic_path(out) as tmp:`` write the whole file to ``tmp``; on a clean exit it
    is published as ``out`` (:func:`publish`), on an exception it is removed."""
    tmp = temp_beside(path, suffix)
    try:
        yield tmp
        publish(tmp, path, overwrite=overwrite)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: str | os.PathLike, text: str, *, overwrite: bool = True) -> None:
    """Write a text file (UTF-8) atomically."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(text)


def json_safe(obj: Any) -> Any:
    """JSON-safe: numpy to Python, tuples to lists, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def json_text(obj: Any, *, indent: int | None = 1) -> str:
    """The JSON text :func:`write_json` writes (strict JSON: no NaN or Infinity); a document
    (an object) written by a command with caveats carries them (``caveats``)."""
    caveats = _caveats()
    if caveats and isinstance(obj, dict) and "caveats" not in obj:
        obj = {**obj, "caveats": caveats}
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False) + ("\n" if indent is not None else "")


def write_json(path: str | os.PathLike, obj: Any, *, overwrite: bool = True, indent: int = 1) -> None:
    """Write ``obj`` as strict JSON, atomically (see :func:`json_safe`)."""
    write_text(path, json_text(obj, indent=indent), overwrite=overwrite)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (provenance: which dataset a result came from)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------- what a path is
def path_kind(path: str | os.PathLike) -> str:
    """What is at ``path``, in words, for a message saying it is not what an option expects:
    ``no such file``, ``a folder``, ``a PyTorch checkpoint``, ``an HDF5 file (schema
    pirnet-lut/1)``, ``a JSON file (schema pirnet-physics/1)``, ``a TOML file``, ``a text
    file`` or ``a binary file`` — read from the file's first bytes, never from its name."""
    p = Path(path)
    if p.is_dir():
        return "a folder"
    if not p.exists():
        return "no such file"
    try:
        with open(p, "rb") as f:
            head = f.read(1 << 16)
    except OSError as e:
        return f"a file that cannot be read ({os.strerror(e.errno) if e.errno else e})"
    if head.startswith(HDF5_SIGNATURE):
        return _hdf5_kind(p)
    if head[:2] in (b"\x80\x02", b"\x80\x04", b"\x80\x05"):
        return "a PyTorch checkpoint"
    if head.startswith(b"PK\x03\x04"):
        import zipfile

        what = "PyTorch checkpoint" if b"data.pkl" in head else "zip file"
        return f"a {what}" if zipfile.is_zipfile(p) else f"a truncated or damaged {what}"
    return _text_kind(p, head)


#: h5py's words for a file cut short (its end before the end its header records)
_TRUNCATED = re.compile(r"truncated file: eof = (\d+),.*stored_eof = (\d+)")


def hdf5_truncation(reason: BaseException | str) -> tuple[int, int] | None:
    """``(bytes there, bytes its header says)`` when h5py refused a file for being cut short."""
    m = _TRUNCATED.search(str(reason))
    return (int(m.group(1)), int(m.group(2))) if m else None


def _hdf5_kind(p: Path) -> str:
    try:
        import h5py

        with h5py.File(p, "r") as h:
            schema = h.attrs.get("schema")
    except Exception as e:  # noqa: BLE001 - a damaged file is still named by its signature
        cut = hdf5_truncation(e)
        return f"a truncated HDF5 file ({cut[0]} of its {cut[1]} bytes)" if cut else "an HDF5 file"
    if isinstance(schema, bytes):
        schema = schema.decode("utf-8", errors="replace")
    return f"an HDF5 file (schema {schema})" if schema else "an HDF5 file"


def _text_kind(p: Path, head: bytes) -> str:
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(head) - 4:  # not a character cut at the end of what was read
            return "a binary file"
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        pass
    else:
        schema = doc.get("schema") if isinstance(doc, dict) else None
        return f"a JSON file (schema {schema})" if isinstance(schema, str) else "a JSON file without a schema"
    import tomllib

    try:
        tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "a text file"
    return "a TOML file"


#: :func:`path_kind`'s words for the inputs options expect (:func:`require_kind`), and the material
#: a method is built from, by its option: the kind it must be, and its name
DATASET_KIND, LUT_KIND = ("an HDF5 file (schema pirnet-calib/",), ("an HDF5 file (schema pirnet-lut/",)
TEXT_KINDS = ("a text file", "a TOML file", "a JSON file")
MATERIAL = {"--model": (("a PyTorch checkpoint",), "a PIRNet checkpoint of calib finetune"),
            "--lut": (LUT_KIND, "a lookup table of calib lut (HDF5)"),
            "--physics": (("a JSON file (schema pirnet-physics/",), "a pirnet-physics/1 file (JSON)"),
            "--resnet": (("a PyTorch checkpoint",), "a ResNet checkpoint of calib train-resnet")}


def require_kind(path: str | os.PathLike, kinds: tuple[str, ...], expected: str, said: str = "",
                 error: type[Exception] = CalibError) -> str:
    """An input checked by its kind before any work: :func:`path_kind` must start with one of
    ``kinds``, else ``error`` in one line (:func:`not_what_expected`; ``said``: the path as
    typed, with its option). Returns the kind; what the file holds is its reader's to check."""
    kind = path_kind(path)
    if not kind.startswith(kinds):
        raise error(not_what_expected(path, expected, said))
    return kind


def require_material(error: type[Exception] = CalibError, **given) -> None:
    """Each material file given (``model=``, ``lut=``, ``physics=``, ``resnet=``: a path or
    None) checked by its kind (:data:`MATERIAL`) before any work."""
    for name, path in given.items():
        if path is not None:
            require_kind(path, *MATERIAL[f"--{name}"], f"--{name} {path}", error)


def is_hdf5(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a file that starts with HDF5's signature."""
    try:
        with open(path, "rb") as f:
            return f.read(8) == HDF5_SIGNATURE
    except OSError:
        return False


def not_what_expected(path: str | os.PathLike, expected: str, said: str = "") -> str:
    """``<said>: <what it is>, not <expected>`` (``<said>: no such file`` when nothing is
    there), ``said`` naming it as the user typed it (default the path)."""
    said = said or os.fspath(path)
    kind = path_kind(path)
    return f"{said}: no such file" if kind == "no such file" else f"{said}: {kind}, not {expected}"


def read_json_document(path: str | os.PathLike, schema: str, error: type[Exception], *, said: str = "",
                       prefix: bool = False) -> dict:
    """The JSON object of an input file of a known ``schema`` (one of ours: a subset, a
    physics file, a few-shot study …); ``error(message)`` with one line, naming the file as
    ``said`` (e.g. ``--study FILE``; default the path), when it is missing, not JSON, or of
    another schema (``prefix``: any version of it, ``schema`` ending in ``/``)."""
    from calib.messages import one_line

    said = said or str(path)
    p = Path(path)
    if not p.is_file():
        raise error(not_what_expected(p, f"a {schema}{'…' if prefix else ''} file", said))
    try:
        doc = json.loads(p.read_text())
    except UnicodeDecodeError:
        raise error(not_what_expected(p, f"a {schema}{'…' if prefix else ''} file (JSON)", said)) from None
    except (OSError, ValueError) as e:
        raise error(f"{said}: not a JSON file ({one_line(e)})") from None
    found = doc.get("schema") if isinstance(doc, dict) else None
    if not (isinstance(found, str) and (found.startswith(schema) if prefix else found == schema)):
        raise error(f"{said}: not a {schema}{'…' if prefix else ''} file (schema {found!r})")
    return doc
