"""Shared test set-up.

The slowest tests carry the ``slow`` marker (pyproject.toml): ``pytest`` runs them, ``pytest -m
"not slow"`` skips them.

``make test`` runs the suite on two workers (pytest-xdist, ``--dist loadgroup``): each module is
one unit of work (its module-scoped fixtures are then built once), the tests that start Ray
(marker ``ray``) are one unit of their own, so that two Ray clusters never run side by side,
and the units holding a slow test are handed out first, so that the longest unit (the soak) does
not start last. Plain ``pytest`` runs in one process, in the same order."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import torch


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Group the tests into xdist's units of work and hand out the slow ones first (above)."""
    for item in items:
        group = "ray" if item.get_closest_marker("ray") else item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))
    slow_units = {_unit(item) for item in items if item.get_closest_marker("slow") is not None}
    # sort is stable: within the slow units and the others, collection order is kept
    items.sort(key=lambda item: _unit(item) not in slow_units)


def _unit(item: pytest.Item) -> str:
    marker = item.get_closest_marker("xdist_group")
    return str(marker.args[0]) if marker is not None else item.nodeid


@pytest.fixture(autouse=True, scope="session")
def one_thread() -> Iterator[None]:
    """One torch thread for the whole suite, in this process and (through OMP_NUM_THREADS, which
    the backends' ``threads_per_job`` honours) in the processes it spawns: on a shared 2-core
    machine a second thread only adds contention (measured several times slower)."""
    before_threads, before_env = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    yield
    torch.set_num_threads(before_threads)
    if before_env is None:
        os.environ.pop("OMP_NUM_THREADS", None)
    else:
        os.environ["OMP_NUM_THREADS"] = before_env
