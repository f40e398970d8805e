"""One seed's training loop on the real env and agent, at a tiny size."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import csv_rows, run_in_process
from protocols import THREE_TESTS_NO_PROBE, as_sets

from dqnrobot.agent.engine import select
from dqnrobot.config import load_config
from dqnrobot.experiment.loop import run_test, train_seed
from dqnrobot.experiment.saved_state import load_checkpoint

# 200 warm-up steps, then 3 tests 50 steps apart: 350 steps and 150 minibatch updates.
TINY = THREE_TESTS_NO_PROBE


@pytest.fixture(scope="module")
def method_b_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    config = load_config("method-b", None, TINY)
    rdir = tmp_path_factory.mktemp("results") / "method-b" / "seed-0"
    events: list[dict] = []
    train_seed(config, 0, rdir, events.append, protocol=None)
    return rdir, config, events


def test_a_run_writes_every_file_of_the_layout(method_b_run) -> None:
    rdir, config, events = method_b_run
    names = {p.name for p in rdir.iterdir()}
    assert {
        "config.json",
        "evals.csv",
        "train.csv",
        "trajectories.csv",
        "model.pt",
        "checkpoint.pt",
        "DONE",
    } <= names
    assert not [n for n in names if ".tmp-" in n]  # no temporary file left behind

    record = json.loads((rdir / "config.json").read_text())
    assert record["method"] == "method-b"
    assert record["seed"] == 0
    assert record["protocol"] is None
    # the config as run: "auto" recorded as the precision this machine gave it
    resolved = select.resolve_precision(config.precision).precision
    assert record["config"] == {**config.to_dict(), "precision": resolved}
    assert record["engine"]["precision"] == resolved
    assert record["version"]

    model = torch.load(rdir / "model.pt", weights_only=True)
    assert set(model) == {"online", "target", "best_target"}
    assert model["best_target"] is None  # method b has no best-target reuse
    # The last step (350) is a sync step (C = 50), so the saved target equals the online net.
    for k, v in model["online"].items():
        assert torch.equal(v, model["target"][k])

    assert events[0]["event"] == "start" and events[-1]["event"] == "done"
    assert events[-1]["step"] == config.total_steps == 350
    assert [e["test"] for e in events if e["event"] == "test"] == [1, 2, 3]


def test_evals_and_trajectories_agree(method_b_run) -> None:
    rdir, config, _ = method_b_run
    evals = csv_rows(rdir / "evals.csv", drop=())
    assert [int(r["test"]) for r in evals] == [1, 2, 3]
    assert [int(r["step"]) for r in evals] == [250, 300, 350]
    assert all(float(r["wall_time"]) > 0 for r in evals)
    traj = csv_rows(rdir / "trajectories.csv")
    for e in evals:
        mine = [t for t in traj if t["test"] == e["test"]]
        steps = int(e["steps"])
        assert 1 <= steps <= config.test_max_steps
        assert len(mine) == steps
        assert [int(t["t"]) for t in mine] == list(range(steps))
        assert sum(float(t["reward"]) for t in mine) == pytest.approx(float(e["reward"]))
        assert all(t["start_index"] == e["start_index"] for t in mine)
        assert 0 <= int(e["start_index"]) < 24
        # A test ends at a collision (its last step) or at the step cap.
        assert (e["collided"] == "1") == (mine[-1]["collided"] == "1")
        assert e["collided"] == "1" or steps == config.test_max_steps
        assert all(t["collided"] == "0" for t in mine[:-1])
        # The action is greedy w.r.t. the q-values written with it.
        for t in mine:
            q = [float(t[f"q{i}"]) for i in range(4)]
            assert int(t["action"]) == int(np.argmax(q))
    assert all(r["reuse_fired"] == "0" for r in evals)


def test_the_last_test_is_driven_by_the_saved_target_network(method_b_run) -> None:
    """Replaying test 3 greedily with model.pt's target network reproduces its trajectory:
    the test runs on the target network, after the sync of the same step."""
    from dqnrobot.agent.learner import DQNLearner
    from dqnrobot.experiment.envs import make_run_env
    from dqnrobot.experiment.loop import _test_reset_seed

    rdir, config, _ = method_b_run
    learner = DQNLearner(config, 0)
    learner.target.load_state_dict(torch.load(rdir / "model.pt", weights_only=True)["target"])
    last = [t for t in csv_rows(rdir / "trajectories.csv") if t["test"] == "3"]
    env = make_run_env(config, config.test_max_steps)
    total, steps, _, again = run_test(
        env, learner, int(last[0]["start_index"]), _test_reset_seed(0, 3)
    )
    assert steps == len(last)
    assert [r["action"] for r in again] == [int(t["action"]) for t in last]
    assert [r["q0"] for r in again] == [float(t["q0"]) for t in last]
    assert float(last[0]["x"]) == pytest.approx(again[0]["x"])


def test_train_csv_has_one_row_per_learning_episode(method_b_run) -> None:
    rdir, config, _ = method_b_run
    train = csv_rows(rdir / "train.csv")
    assert len(train) >= 2
    assert [int(r["episode"]) for r in train] == list(range(len(train)))
    ends = [int(r["step"]) for r in train]
    assert ends == sorted(ends) and ends[-1] <= config.total_steps
    # Episode lengths add up to the step at which each ended.
    assert np.cumsum([int(r["steps"]) for r in train]).tolist() == ends
    for r in train:
        assert int(r["steps"]) <= config.train_max_steps
        # A collision ends an episode; otherwise it ran into the step cap.
        assert r["collisions"] == "1" or int(r["steps"]) == config.train_max_steps
        warmup_only = int(r["step"]) <= config.warmup_steps
        assert (r["mean_loss"] == "") == warmup_only
        if not warmup_only:
            assert float(r["mean_loss"]) >= 0 and np.isfinite(float(r["mean_max_q"]))


def test_same_seed_gives_identical_files_and_another_seed_does_not(
    tmp_path: Path, method_b_run
) -> None:
    rdir, _, _ = method_b_run
    for seed in (0, 1):
        r = run_in_process(tmp_path, "method-b", "--seed", str(seed), sets=as_sets(TINY))
        assert r.exit_code == 0, r.stderr
    again = tmp_path / "method-b" / "seed-0"
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert csv_rows(again / name) == csv_rows(rdir / name), name
    other = csv_rows(tmp_path / "method-b" / "seed-1" / "trajectories.csv")
    assert other != csv_rows(rdir / "trajectories.csv")


def test_profit_sharing_rewrites_the_rewards_before_a_collision(tmp_path: Path) -> None:
    """method-d's replay memory holds -20 * 0.7**i rewards; method-b's holds only the env's."""
    ps_rewards = {round(-20 * 0.7**i, 4) for i in range(1, 6)}
    found = {}
    for method in ("method-b", "method-d"):
        config = load_config(method, None, [*TINY, "num_tests=1"])
        rdir = train_seed(config, 0, tmp_path / method / "seed-0")
        ckpt = load_checkpoint(rdir / "checkpoint.pt")
        rewards = {round(float(r), 4) for r in ckpt["memory"]["rewards"].numpy()}
        found[method] = rewards
        assert -20.0 in rewards  # collisions happened
    assert found["method-b"] <= {10.0, 0.0, -10.0, -20.0}
    assert {-14.0, -9.8} <= found["method-d"] & ps_rewards


def test_method_f_switches_profit_sharing_off_after_its_test(tmp_path: Path) -> None:
    config = load_config("method-f", None, [*TINY, "ps_until_test=2"])
    assert config.profit_sharing and config.best_target_reuse
    rdir = train_seed(config, 0, tmp_path / "method-f" / "seed-0")
    ckpt = load_checkpoint(rdir / "checkpoint.pt")
    assert ckpt["sharing"]["enabled"] is False
    assert ckpt["reuse"]["best_reward"] == max(
        float(r["reward"]) for r in csv_rows(rdir / "evals.csv")
    )
    best = torch.load(rdir / "model.pt", weights_only=True)["best_target"]
    assert best is not None and set(best) == set(ckpt["learner"]["target"])


def test_best_target_reuse_fires_as_the_rule_says(tmp_path: Path) -> None:
    """With threshold 1 the best target comes back after every test below a positive best."""
    config = load_config("method-c", None, [*TINY, "num_tests=4", "reuse_threshold=1.0"])
    rdir = train_seed(config, 3, tmp_path / "method-c" / "seed-3")
    evals = csv_rows(rdir / "evals.csv")
    best = None
    for r in evals:
        reward = float(r["reward"])
        expect = best is not None and best > 0 and reward < best
        assert (r["reuse_fired"] == "1") == expect, evals
        best = reward if best is None else max(best, reward)
    assert any(r["reuse_fired"] == "1" for r in evals)  # the rule was exercised
