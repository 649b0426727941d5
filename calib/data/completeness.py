"""Whether a run is whole: nothing builds on half the data.

A run written resumably says how much was planned: a collection run ``/@n_planned``
configurations (``/@n_complete`` of them written), a live recording
``/@stream_planned_frames`` frames (``/@stream_frames`` recorded, ``/@stream_complete``
false when it was stopped). :func:`run_completeness` reads that; ``calib validate`` prints
it ("incomplete: k/N"), and every step that reads a run refuses an incomplete one
(:func:`require_complete`) unless told (``--allow-incomplete``): then it says so, in its
output too (:func:`incomplete_note`).
"""

from __future__ import annotations

import os
import shlex
from dataclasses import dataclass

import h5py

from calib.errors import UserError


class IncompleteRunError(UserError):
    """A step asked to build on a run that was stopped before its end."""


@dataclass(frozen=True)
class Completeness:
    done: int
    planned: int
    unit: str  # "configurations", "frames"
    resume: str  # how to finish it ("" when it cannot be continued)

    @property
    def complete(self) -> bool:
        return self.done >= self.planned

    def text(self) -> str:
        return f"{self.done}/{self.planned} {self.unit}"


def _int(v) -> int | None:
    try:
        return None if v is None else int(v)
    except (TypeError, ValueError):
        return None


def run_completeness(path: str | os.PathLike) -> Completeness | None:
    """How much of its plan a run holds; None when the file does not say (imported,
    simulated: published whole) or cannot be read (the reader will say why)."""
    try:
        with h5py.File(path, "r") as f:
            a = dict(f.attrs)
    except (OSError, ValueError):
        return None
    planned, done = _int(a.get("n_planned")), _int(a.get("n_complete"))
    if planned is not None and done is not None:
        return Completeness(done, planned, "configurations",
                            f"calib collect --out {shlex.quote(os.fspath(path))} --resume")
    planned, done = _int(a.get("stream_planned_frames")), _int(a.get("stream_frames"))
    if planned is not None and done is not None:
        if bool(a.get("stream_complete", True)):
            done = max(done, planned)  # a whole recording may have a frame more or less than planned
        return Completeness(done, planned, "frames", "")
    return None


def require_complete(path: str | os.PathLike, *, allow_incomplete: bool = False,
                     said: str = "") -> str | None:
    """Refuse (:class:`IncompleteRunError`, one line) a run stopped before its end, unless
    ``allow_incomplete``; then return the note every output of the step carries (None for
    a whole run)."""
    c = run_completeness(path)
    if c is None or c.complete:
        return None
    said = said or os.fspath(path)
    if not allow_incomplete:
        finish = f"finish it ({c.resume}) or " if c.resume else ""
        raise IncompleteRunError(f"{said}: incomplete run ({c.text()}); {finish}pass --allow-incomplete to use "
                                 "what it has")
    return incomplete_note(said, c)


def incomplete_note(said: str, c: Completeness) -> str:
    return f"built on an incomplete run: {said} has {c.text()} (--allow-incomplete)"


def require_all_complete(paths, *, allow_incomplete: bool = False) -> list[str]:
    """:func:`require_complete` for each run (None ones left out), before any work: the first
    incomplete one refused unless ``allow_incomplete``; then each one's note is a caveat every
    output of the running command carries (:func:`calib.data.files.add_caveat`). Returns the
    notes of the runs used incomplete, for the command to warn."""
    from calib.data.ownership import add_caveat

    notes = []
    for p in paths:
        note = None if p is None else require_complete(p, allow_incomplete=allow_incomplete)
        if note:
            notes.append(note)
            add_caveat(note)
    return notes
