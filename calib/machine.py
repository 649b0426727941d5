"""The machine a timing runs on: the cores this process may use (:func:`usable_cores`) and
torch's thread count held for a piece of work (:func:`torch_threads`, the one set-and-restore
of it)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the system tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[int]:
    """Run the block on ``n`` torch threads (at least 1), and give the caller's count back
    however the block ends; yields the count set."""
    import torch

    before = torch.get_num_threads()
    n = max(1, int(n))
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)
