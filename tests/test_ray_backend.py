"""The Ray backend (experiment/backends/ray.py) on a local Ray instance: the same files as the
local processes. The tests of a Ray cluster are in test_ray_cluster.py, of Ray's listeners in
test_ray_loopback.py; every test_ray_*.py is one unit of work under `make test`'s two workers
(conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import evals_rows
from protocols import TWO_TESTS_NO_PROBE

from dqnrobot import layout
from dqnrobot.experiment.runner import run_methods

pytest.importorskip("ray")

TINY = TWO_TESTS_NO_PROBE


def test_the_ray_backend_gives_the_same_results_as_local_processes(tmp_path: Path) -> None:
    """Each (method, seed) is a Ray task; its files come back to the driver and are written here."""
    run_methods(["method-d"], [0, 1], out=tmp_path / "local", overrides=TINY, progress=False)
    run_methods(
        ["method-d"], [0, 1], out=tmp_path / "ray", overrides=TINY, backend="ray", progress=False
    )
    for seed in (0, 1):
        local, remote = (layout.run_dir(tmp_path / k, "method-d", seed) for k in ("local", "ray"))
        assert layout.is_done(remote)
        assert sorted(p.name for p in remote.iterdir()) == sorted(p.name for p in local.iterdir())
        assert evals_rows(remote) == evals_rows(local)
        assert not layout.lock_path(remote).exists()
    assert evals_rows(layout.run_dir(tmp_path / "ray", "method-d", 0)) != evals_rows(
        layout.run_dir(tmp_path / "ray", "method-d", 1)
    )
