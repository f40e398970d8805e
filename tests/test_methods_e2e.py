"""Every shipped method, through the real CLI, on a tiny protocol: the files of the results layout
and their columns, and that each method's switches reached the run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from helpers import run_in_process
from protocols import TWO_TESTS_100_APART, as_sets

from dqnrobot import layout


def _header(path: Path) -> tuple[str, ...]:
    with open(path, newline="") as f:
        return tuple(next(csv.reader(f)))


@pytest.mark.parametrize(
    ("method", "switches"),
    [
        ("method-a", {"camera": "nobody", "best_target_reuse": False, "profit_sharing": False}),
        ("method-b", {"camera": "body", "best_target_reuse": False, "profit_sharing": False}),
        ("method-c", {"camera": "body", "best_target_reuse": True, "profit_sharing": False}),
        ("method-d", {"camera": "body", "best_target_reuse": True, "profit_sharing": True}),
        ("method-e", {"profit_sharing": True, "double_dqn": True}),
        ("method-f", {"profit_sharing": True, "ps_until_test": 1}),
        ("method-g", {"best_target_reuse": True, "reuse_measure": "probe", "probe_starts": True}),
    ],
)
def test_every_method_runs_and_writes_the_layout(
    method: str, switches: dict, tmp_path: Path
) -> None:
    result = run_in_process(tmp_path, method, "--seed", "0", sets=as_sets(TWO_TESTS_100_APART))
    assert result.exit_code == 0, result.output

    rdir = tmp_path / method / "seed-0"
    assert (rdir / "DONE").is_file()
    record = json.loads((rdir / "config.json").read_text())
    assert record["method"] == method and record["seed"] == 0
    for key, value in switches.items():
        assert record["config"][key] == value, key

    assert _header(rdir / "evals.csv") == layout.EVALS_COLUMNS
    assert _header(rdir / "train.csv") == layout.TRAIN_COLUMNS
    assert _header(rdir / "trajectories.csv") == layout.TRAJECTORY_COLUMNS
    assert _header(rdir / "probe.csv") == layout.PROBE_COLUMNS  # on by default
    with open(rdir / "evals.csv", newline="") as f:
        evals = list(csv.DictReader(f))
    assert [int(r["test"]) for r in evals] == [1, 2]
    assert [int(r["step"]) for r in evals] == [300, 400]
    for r in evals:
        # a test reward is a sum of the paper's rewards: multiples of 10 between -20 and +10/step
        reward, steps = float(r["reward"]), int(r["steps"])
        assert 1 <= steps <= 40
        assert reward % 10 == 0 and -20 - 10 * steps <= reward <= 10 * steps
        assert 0 <= int(r["start_index"]) < 24
    with open(rdir / "trajectories.csv", newline="") as f:
        traj = list(csv.DictReader(f))
    assert len(traj) == sum(int(r["steps"]) for r in evals)

    model = torch.load(rdir / "model.pt", weights_only=True)
    assert set(model) == {"online", "target", "best_target"}
    assert (model["best_target"] is not None) == switches.get("best_target_reuse", True)
