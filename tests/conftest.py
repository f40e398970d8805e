"""Shared test set-up.

The slowest tests carry the ``slow`` marker (pyproject.toml): ``pytest`` runs them, ``pytest -m
"not slow"`` skips them."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import torch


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
