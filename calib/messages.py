"""Errors are shown to the user as one line."""

from __future__ import annotations

from typing import Any


def one_line(x: Any) -> str:
    """``str(x)`` with every run of whitespace (newlines included) made one space; an exception
    with an empty message gives its class name."""
    text = " ".join(str(x).split())
    if not text and isinstance(x, BaseException):
        return type(x).__name__
    return text


def command_line(*words: Any) -> str:
    """A command to type again, each word quoted for a shell where it needs it (a path with
    spaces or quotes)."""
    import shlex

    return " ".join(shlex.quote(str(w)) for w in words)
