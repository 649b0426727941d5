"""Fixtures shared by the test modules."""

import pytest


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for the module (numba's parallel kernels share the OpenMP pool, and
    two torch threads on a loaded 2-core machine are many times slower than one)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
