"""Fixtures of the unit tests."""

import pytest


@pytest.fixture(autouse=True)
def _unit_tests_use_one_torch_thread(one_torch_thread):
    """Every unit test runs with one torch thread (tests/conftest.py ``one_torch_thread``)."""
    yield
