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
output, ``.<name>.lock``: the kernel's ``flock`` on that file, held while the command runs,
the writer's pid and command written in it; a second writer of the same output is refused
in one line naming the other process (:class:`OutputBusy`), a lock file left by a process
that is gone (the kernel let go of its lock when it died) is taken over with a note, and the
scope's end releases it. Without ``fcntl`` the file made atomically is the lock and its pid
the rule. That part is :mod:`calib.data.ownership`'s (its names are importable from here too).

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
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from calib.data.ownership import (  # noqa: F401 - the ownership of an output, named here too: one place for output files
    CommandScope,
    OutputBusy,
    OutputError,
    add_caveat,
    caveats,
    command_scope,
    current_scope,
    lock_path,
    own_output,
    pid_alive,
    release_locks,
    remove_stale_temps,
)
from calib.errors import CalibError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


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
    _no_file_on_the_way(parent, said)
    if not new_folder and not parent.is_dir():
        raise OutputError(f"{said}: folder {parent} does not exist")
    return p


def _no_file_on_the_way(folder: Path, said: str) -> None:
    """The nearest part of ``folder`` that exists must be a folder (:class:`OutputError`)."""
    for up in (folder, *folder.parents):
        if up.exists():
            if not up.is_dir():
                raise OutputError(f"{said}: {up} is a file, not a folder")
            break


def check_folder_output(path: str | os.PathLike, said: str = "", *, give: str = "a folder") -> Path:
    """An output that is a folder (``calib diagnose --out``, ``calib demo --out``), checked
    before any work: refused (one line, naming it as ``said``) where a file has its name —
    "is a file; give ``give``" — or where a file stands in its path. It is not made here."""
    p = Path(path)
    said = said or os.fspath(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{said}: is a file; give {give}")
    _no_file_on_the_way(p.parent, said)
    return p


def is_stdout(path: str | os.PathLike | None) -> bool:
    """``-`` as an output path means standard output (text outputs only)."""
    return path is not None and os.fspath(path) == "-"


def prepare_outputs(outputs, *, overwrite: bool = False) -> list[Path]:
    """The one check of a command's outputs, before any work: every ``(path, option)`` is
    checked (:func:`check_output`; ``None`` and ``-`` are skipped), and only when all pass
    are their missing folders made. Returns the folders made, for the command to say so;
    the running command's scope records them, so that a command that fails before writing
    takes back those it left empty (:func:`~calib.data.ownership.take_back_folders`)."""
    todo = [(p, o) for p, o in outputs if p is not None and not is_stdout(p)]
    for p, o in todo:
        check_output(p, overwrite=overwrite, option=o, new_folder=True)
    made: list[Path] = []
    scope = current_scope()
    for p, o in todo:
        parent = Path(p).parent
        if str(parent) and not parent.is_dir():
            missing = [d for d in (parent, *parent.parents) if str(d) not in ("", ".") and not d.exists()]
            parent.mkdir(parents=True)
            made.append(parent)
            if scope is not None:  # the folder, and the topmost one its mkdir made
                scope.made_folders.append((parent, missing[-1] if missing else parent))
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
    said = caveats()
    if not said:
        return
    if not is_hdf5(tmp):
        return
    import h5py

    with h5py.File(tmp, "a") as h:
        h.attrs["caveats"] = "; ".join(said)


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
    said = caveats()
    if said and isinstance(obj, dict) and "caveats" not in obj:
        obj = {**obj, "caveats": said}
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
            hdf5 = _hdf5_signed(f)
    except OSError as e:
        return f"a file that cannot be read ({os.strerror(e.errno) if e.errno else e})"
    if hdf5:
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


def _hdf5_signed(f) -> bool:
    """Whether the open binary file ``f`` holds HDF5's 8-byte signature where the format
    allows its superblock: at offset 0, or after a user block at 512, 1024, 2048 … (powers of
    two from 512, as long as the file is)."""
    size = os.fstat(f.fileno()).st_size
    offset = 0
    while offset + len(HDF5_SIGNATURE) <= size:
        f.seek(offset)
        if f.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
            return True
        offset = 512 if offset == 0 else offset * 2
    return False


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
    """Whether ``path`` is a file with HDF5's whole signature where the format puts it (at
    offset 0, or after a user block: 512, 1024, 2048 … bytes in), read from its bytes."""
    try:
        with open(path, "rb") as f:
            return _hdf5_signed(f)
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
