"""Shared fixtures and what the `ros` and `slow` markers mean.

`pytest -m "not ros and not slow"` is the fast inner loop (plain-Python cores, no process started,
no whole experiment); `pytest -m "not ros"` adds the in-process experiments (`slow`). The tests
that start ROS 2 processes carry `@pytest.mark.ros` (or a module-level `pytestmark`). Every test
has pytest-timeout's hang guard (setup.cfg); tests that legitimately run longer say so with
`@pytest.mark.timeout(...)`.
"""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def model():
    """The nominal reactor model (Hagrot 2019 data, compiled kinetics): built once per session, read-only."""
    from perfusion_model.reactor import ReactorModel
    return ReactorModel()
