"""Shared fixtures and what the `ros` and `slow` markers mean.

`pytest -m "not ros"` is the fast inner loop (plain-Python cores and the in-process experiments,
no process started), spread over the cores by pytest-xdist (hook below; `-n 0` for one process);
`-m "not ros and not slow"` also leaves out the whole experiments (`slow`). The tests
that start ROS 2 processes carry `@pytest.mark.ros` (or a module-level `pytestmark`). Every test
has pytest-timeout's hang guard (setup.cfg); tests that legitimately run longer say so with
`@pytest.mark.timeout(...)`.
"""
from __future__ import annotations

import sys

import pytest

# PYTHONDONTWRITEBYTECODE (set on these machines) makes every run re-compile and re-rewrite the
# asserts of every test module, the packages and hypothesis: ~7 s of each collection. The caches go
# to __pycache__/ (git-ignored); Python checks them against the source's mtime, so they never go stale.
sys.dont_write_bytecode = False


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """`-m "not ros"` starts no process, so it runs on every core (pytest-xdist) unless `-n` is
    given; the ROS tests stay in one process (each already runs a graph of five)."""
    if getattr(config.option, "numprocesses", 0) is None and "not ros" in (config.option.markexpr or "") \
            and not hasattr(config, "workerinput") and not config.option.collectonly:
        config.option.numprocesses = "auto"
        if config.option.dist == "no":
            config.option.dist = "worksteal"     # the few whole-experiment tests balance out


@pytest.fixture(scope="session")
def model():
    """The nominal reactor model (Hagrot 2019 data, compiled kinetics): built once per session, read-only."""
    from perfusion_model.reactor import ReactorModel
    return ReactorModel()
