"""Ctrl-C where it cannot do harm: never inside a write.

A ``KeyboardInterrupt`` raised while h5py runs one of its Python callbacks (a close, a
weakref finalizer, an iteration) is printed as "Exception ignored …" and swallowed, and the
command goes on as if nothing happened; one raised half-way through appending a unit leaves
the writer to clean up what it half did. So the writers mark what they write as
:func:`critical`: a Ctrl-C that arrives inside is held (the SIGINT handler sets a flag) and
raised as ``KeyboardInterrupt`` the moment the outermost critical section ends — between two
units, in the command's own loop. A second Ctrl-C while one is held is honoured at once.

Outside a critical section Ctrl-C behaves as Python's default: ``KeyboardInterrupt`` where the
program is. The handler is installed, from the main thread, by the first critical section.

A Ctrl-C that lands in a C library's Python callback outside any critical section (numba
loading a cached kernel through llvmlite's object-cache callback, an h5py finalizer) would be
printed as "Exception ignored" and lost; :func:`deliver_swallowed_interrupts` makes such a
swallowed ``KeyboardInterrupt`` arrive again a moment later, where the program is.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator

_depth = 0
_held = False


def _on_sigint(signum, frame) -> None:
    global _held
    if _depth > 0 and not _held:
        _held = True  # raised when the write in progress is done
        return
    _held = False
    raise KeyboardInterrupt


def _install() -> None:
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)


def interrupt_pending() -> bool:
    """A Ctrl-C arrived inside a critical section and is held."""
    return _held


@contextlib.contextmanager
def critical() -> Iterator[None]:
    """Hold Ctrl-C until this block (and every block it is in) is done; then raise it."""
    global _depth, _held
    on_main = threading.current_thread() is threading.main_thread()
    if not on_main:  # signals are delivered to the main thread only
        yield
        return
    _install()
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0 and _held:
            _held = False
            raise KeyboardInterrupt


def _on_unraisable(u) -> None:
    if u.exc_type is not None and issubclass(u.exc_type, KeyboardInterrupt):
        # swallowed by the C code that called back into Python: the same Ctrl-C, a moment
        # later (the callback has returned by then), where the program is
        threading.Timer(0.01, os.kill, (os.getpid(), signal.SIGINT)).start()
        return
    _previous_hook(u)


_previous_hook = sys.unraisablehook


def deliver_swallowed_interrupts() -> None:
    """Install the hook that delivers again a Ctrl-C a C callback swallowed (idempotent)."""
    global _previous_hook
    if sys.unraisablehook is not _on_unraisable:
        _previous_hook = sys.unraisablehook
        sys.unraisablehook = _on_unraisable
