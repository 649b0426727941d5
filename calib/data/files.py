"""Writing output files, once for every command: atomic publication, hashes, JSON.

Every file a command writes goes through :func:`atomic_path`: the content is written to a
temporary file beside the target, flushed to disk (fsync), given the usual permissions, and
only then moved into place, so a crash, Ctrl-C or full disk never leaves a half-written
file under the target's name. Without ``overwrite`` an existing target is never replaced;
the check is made again at the moment of publication (a hard link that fails if the name
exists), so two runs racing for one name cannot clobber each other.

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
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import CalibError


class OutputError(CalibError):
    """An output path that cannot be written (exists, folder missing, not a file); one line."""


def check_output(path: str | os.PathLike, *, overwrite: bool = False, option: str = "",
                 new_folder: bool = False) -> Path:
    """Refuse, before any work starts, an output that would overwrite a file (unless
    ``overwrite``) or that lies in a folder that does not exist (unless ``new_folder``: the
    caller makes it, see :func:`prepare_outputs`). ``option`` names the CLI option the path
    came from, so the message says what the user typed."""
    p = Path(path)
    said = f"{option} {path}" if option else str(path)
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
    for p, _ in todo:
        parent = Path(p).parent
        if str(parent) and not parent.is_dir():
            parent.mkdir(parents=True)
            made.append(parent)
    return made


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a file's content to disk (best effort on filesystems that cannot)."""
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
    rename is atomic). ``suffix`` keeps an extension that a writer looks at (``.png``)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp" + suffix,
                               dir=folder)
    os.close(fd)
    os.chmod(tmp, _usual_mode())  # mkstemp's 0600 → the permissions a plain open() gives
    return tmp


def publish(tmp: str | os.PathLike, path: str | os.PathLike, *, overwrite: bool = True) -> None:
    """Move a finished temporary file to ``path`` atomically, after flushing it to disk.
    Without ``overwrite`` an existing ``path`` is never replaced (:class:`OutputError`)."""
    tmp, path = os.fspath(tmp), os.fspath(path)
    fsync_file(tmp)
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
    """The JSON text :func:`write_json` writes (strict JSON: no NaN or Infinity)."""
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


def read_json_document(path: str | os.PathLike, schema: str, error: type[Exception], *, said: str = "",
                       prefix: bool = False) -> dict:
    """The JSON object of an input file of a known ``schema`` (one of ours: a subset, a
    physics file, a few-shot study …); ``error(message)`` with one line, naming the file as
    ``said`` (e.g. ``--study FILE``; default the path), when it is missing, not JSON, or of
    another schema (``prefix``: any version of it, ``schema`` ending in ``/``)."""
    from calib.messages import one_line

    said = said or str(path)
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{said}: no such file") from None
    except (OSError, ValueError) as e:
        raise error(f"{said}: not a JSON file ({one_line(e)})") from None
    found = doc.get("schema") if isinstance(doc, dict) else None
    if not (isinstance(found, str) and (found.startswith(schema) if prefix else found == schema)):
        raise error(f"{said}: not a {schema}{'…' if prefix else ''} file (schema {found!r})")
    return doc
