"""The machine a timing runs on: torch's thread count held for a piece of work
(:func:`torch_threads`, the one set-and-restore of it)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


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
