"""Shared pytest options and fixtures: ``--hostile-long`` runs the hostile suite's long version;
``domain_id`` gives each DDS test a domain of its own; ``paper_flight`` is the in-process paper
experiment (seed 1, the paper's 75 s schedule), flown once for every test that reads it."""

from __future__ import annotations

import itertools
import os
import random

import pytest

import companion  # noqa: F401  (before numpy: one BLAS thread, as in the service)

# Cyclone has one configuration per domain id in a process, and other test runs may share this
# host: every test takes a fresh id, starting at a random point of its share of the valid range
# (with pytest-xdist each worker has a share of its own, so parallel workers never meet).
_WORKERS = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0) % _WORKERS
_SPAN = 231 // _WORKERS
_IDS = itertools.count(random.Random(os.getpid()).randrange(0, _SPAN))


@pytest.fixture
def domain_id() -> int:
    return 1 + _WORKER * _SPAN + next(_IDS) % _SPAN


@pytest.fixture(scope="session")
def paper_flight():
    """:func:`lab.paper.run_flight` of seed 1, 75 s, adaptation on at 23 s."""
    from lab.paper import run_flight

    return run_flight(1, duration=75.0, t_on=23.0)


def pytest_addoption(parser) -> None:
    parser.addoption(
        "--hostile-long",
        action="store_true",
        default=False,
        help="hostile suite: every scenario, seeds 1-3, 20 s attacks, floods at 1000 and "
        "3000/s (tens of minutes) instead of the short version",
    )
