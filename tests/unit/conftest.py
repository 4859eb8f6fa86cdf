"""Fixtures of the unit tests."""

import sys

import pytest


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread for every unit test (where torch is loaded): their tensors are tiny, and on a shared
    2-core machine several threads spin against each other (a test took 4 s with one thread, 255 s with two)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
