"""Who owns an output while it is written, for every command (:mod:`calib.data.files` names it
too): the running command's scope, the lock beside each output it writes, and the temporary
files of writers that are gone.

Inside a command (:func:`command_scope`, which the command line opens around every command)
:func:`calib.data.files.check_output` takes the lock of each output (:func:`own_output`),
``.<name>.lock`` beside it: the kernel's ``flock`` on that file, held while the command runs,
the writer's pid and command written in it; a second writer of the same output is refused in
one line naming the other process (:class:`OutputBusy`); a lock file left by a process that is
gone (the kernel let go of its lock when it died) is taken over with a note; the scope's end
releases it. Without ``fcntl`` (or on a filesystem without ``flock``) the file made atomically
is the lock and its pid the rule.

A temporary file of an output is named ``.<name>.<pid>.<random>.tmp``: the next run of any
command on that output removes those whose writer is no longer running
(:func:`remove_stale_temps`).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from calib.errors import CalibError

try:
    import fcntl
except ImportError:  # no kernel file locks here (Windows): the lock file's pid is the rule
    fcntl = None  # type: ignore[assignment]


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
    #: (folder, the topmost folder made with it) for its outputs (calib.data.files.prepare_outputs)
    made_folders: list[tuple[Path, Path]] = field(default_factory=list)


def add_caveat(text: str) -> None:
    """Something every output of the running command must say (it was built on an
    incomplete run): a JSON document written gets a ``caveats`` list, an HDF5 file a
    ``/@caveats`` attribute (:func:`json_text`, :func:`publish`)."""
    scope = current_scope()
    if scope is not None and text not in scope.caveats:
        scope.caveats.append(text)


def caveats() -> list[str]:
    """The caveats of every running command scope (what its outputs must say)."""
    return [c for s in _scopes for c in s.caveats]


_scopes: list[CommandScope] = []
_held: dict[str, int] = {}  # lock files this process holds → the open file holding its flock (-1: none)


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


def take_back_folders(scope: CommandScope) -> list[Path]:
    """Remove the folders ``scope`` made for its outputs that are still empty — a command
    refused after making them (an input found malformed once read) leaves nothing half-way;
    a folder that existed before, or one with anything in it, is never touched. The scope's
    locks (files in those folders) are released first. Returns the folders removed."""
    release_locks(scope)
    removed: list[Path] = []
    for folder, top in reversed(scope.made_folders):
        for d in (folder, *folder.parents):
            try:
                d.rmdir()  # only an empty one
            except OSError:
                break
            removed.append(d)
            if d == top:
                break
    scope.made_folders.clear()
    return removed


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
    it exists (the pid rule, where the kernel's file locks are not there)."""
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
    note. ``said`` names the output as the user typed it.

    The lock is the kernel's (``flock`` on ``.<name>.lock``, held while the command runs, the
    pid and command written in it for the message a second writer gets): a writer that dies,
    however, lets go of it, so a lock file left behind is taken over whatever process now has
    its number. Where there is no ``fcntl`` (or the filesystem refuses ``flock``) the file
    itself is the lock: made atomically, and taken over when its pid is not running."""
    scope = current_scope()
    if scope is None:
        return
    lock = lock_path(path)
    if str(lock) in _held or not lock.parent.is_dir():
        return
    said = said or os.fspath(path)
    remove_stale_temps(lock)
    body = f"{os.getpid()} {scope.command}\n{time.strftime('%Y-%m-%d %H:%M:%S')}\n"
    taken = _flock_output(lock, body, said) if fcntl is not None else None
    if taken is None:  # no kernel lock here: the pid rule
        taken = _pid_lock_output(lock, body, said)
    _held[str(lock)] = taken.fd
    scope.locks.append(lock)
    if taken.previous is not None and scope.note is not None:
        pid, command = taken.previous
        gone = "no longer holds it" if pid and pid_alive(pid) else "is no longer running"  # its number reused
        scope.note(f"{said}: took over the lock of process {pid or '?'} ({command}), which {gone}; what it "
                   "left is checked as usual")


@dataclass
class _Taken:
    fd: int  # the open lock file holding the kernel's lock (-1: the pid rule, nothing open)
    previous: tuple[int, str] | None = None  # the writer whose left lock was taken over


def _busy(said: str, lock: Path) -> OutputBusy:
    pid, command = _read_lock(lock)
    for _ in range(10):  # a holder that has its lock but not yet written its pid in it
        if pid:
            break
        time.sleep(0.05)
        pid, command = _read_lock(lock)
    return OutputBusy(f"{said}: being written by process {pid or '?'} ({command or '?'}); wait for it to finish or "
                      "stop it, then run again")


def _flock_output(lock: Path, body: str, said: str) -> _Taken | None:
    """The lock taken with ``flock`` (module description); None where the filesystem has no
    such locks (the caller falls back to the pid rule)."""
    assert fcntl is not None
    for _ in range(20):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except PermissionError:
            fd = os.open(lock, os.O_RDONLY)  # another user's lock: flock works on a read-only file too
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _busy(said, lock) from None
        except OSError:  # ENOLCK, EOPNOTSUPP: no kernel locks on this filesystem
            os.close(fd)
            return None
        try:  # a lock file its holder removed while we opened it: ours is no lock, try again
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        left = _read_lock(lock)
        previous = left if left[0] and left[0] != os.getpid() else None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, body.encode("utf-8"), 0)
        return _Taken(fd, previous)
    raise OutputBusy(f"{said}: cannot take its lock {lock}; another process keeps taking it")


def _pid_lock_output(lock: Path, body: str, said: str) -> _Taken:
    """The lock by the pid rule: the file made atomically is the lock; one whose pid is not
    running is taken over."""
    previous: tuple[int, str] | None = None
    for _ in range(5):
        if _link_lock(lock, body):
            return _Taken(-1, previous)
        pid, command = _read_lock(lock)
        if pid == os.getpid():  # ours, from an earlier command of this process that did not end cleanly
            return _Taken(-1)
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
        previous = (pid, command)
    raise OutputBusy(f"{said}: cannot take its lock {lock}; another process keeps taking it")


def _release(lock: Path) -> None:
    fd = _held.pop(str(lock), -1)
    if fd >= 0:  # the kernel's lock: the file removed while it is still held, then let go
        with contextlib.suppress(OSError):
            lock.unlink()
        with contextlib.suppress(OSError):
            os.close(fd)
        return
    if _read_lock(lock)[0] == os.getpid():
        with contextlib.suppress(OSError):
            lock.unlink()
