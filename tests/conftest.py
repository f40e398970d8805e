"""Shared test set-up.

The slowest tests carry the ``slow`` marker (pyproject.toml): ``pytest`` runs them, ``pytest -m
"not slow"`` skips them.

``make test`` runs the suite on two workers (pytest-xdist, ``-n 2``), with the scheduler below:
each test module is one unit of work (its module-scoped fixtures are then built once), the Ray
modules (``test_ray_*.py``) are one unit between them, so that two Ray instances never start
side by side, and the units holding a slow test are handed out first, so that the longest (the
soak, the Ray tests) do not start last. Plain ``pytest`` runs in one process, in the same
order."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch


def _unit(nodeid: str) -> str:
    """The unit of work a test belongs to: its module, or "ray" for the Ray modules."""
    module = nodeid.split("::", 1)[0]
    return "ray" if Path(module).name.startswith("test_ray_") else module


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The units that hold a slow test first; otherwise (sort is stable) collection order."""
    slow = {_unit(item.nodeid) for item in items if item.get_closest_marker("slow") is not None}
    items.sort(key=lambda item: _unit(item.nodeid) not in slow)


@pytest.hookimpl(optionalhook=True)  # a hook of pytest-xdist's, called only under -n
def pytest_xdist_make_scheduler(config: pytest.Config, log: Any) -> Any:
    """Under ``-n`` with xdist's default ``--dist load``: one unit of work per ``_unit``, handed
    out in collection order. (xdist's own ``loadgroup`` cannot do this with pytest 9.2: its
    groups travel in the node ids, which pytest 9.2 no longer lets it rename,
    pytest-dev/pytest-xdist#1386.) Another ``--dist`` asked for is xdist's."""
    if config.getvalue("dist") != "load":
        return None
    from xdist.scheduler import LoadScopeScheduling

    class ModuleUnits(LoadScopeScheduling):
        # LoadScopeScheduling's own extension point, as its loadfile and loadgroup subclasses use
        def _split_scope(self, nodeid: str) -> str:
            return _unit(nodeid)

    config.option.loadscopereorder = False  # keep the order above, not the largest units first
    return ModuleUnits(config, log)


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
