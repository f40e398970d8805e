"""The probe (greedy runs from every test start at every test) and the starts only reversing
survives: written by the loop, read by the report, and without any effect on the training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import TIMES, csv_rows
from protocols import TWO_SHORT_TESTS
from synthetic import METHODS, NUM_TESTS, build_good, write_run

from dqnrobot import layout
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.analysis.claims import evaluate_claims
from dqnrobot.analysis.report import write_report
from dqnrobot.analysis.results import load_probe, probe_scores
from dqnrobot.config import load_config
from dqnrobot.experiment.loop import train_seed
from dqnrobot.experiment.saved_state import load_checkpoint
from dqnrobot.layout import find_runs
from dqnrobot.world.physics import Physics, RobotSpec
from dqnrobot.world.reversal import starts_needing_reversal, survives_without_reversing
from dqnrobot.world.track import load_track

# 64 warm-up steps, then 2 tests 32 steps apart; test runs of at most 15 steps.
TINY = TWO_SHORT_TESTS


def test_the_figure8_starts_that_only_reversing_survives_are_the_four_facing_the_loop_wall() -> (
    None
):
    track = load_track("figure8")
    # The loop points heading 45° / 225° (a wall ~0.22 m ahead; a turn circle has radius 0.30 m).
    assert starts_needing_reversal(track) == (9, 13, 17, 21)
    physics = Physics(track.walls, RobotSpec())
    assert survives_without_reversing(physics, track.test_starts[0])  # the centre, facing right
    assert not survives_without_reversing(physics, track.test_starts[9])


@pytest.fixture(scope="module")
def probed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("probe")
    on = root / "on" / "method-c" / "seed-0"
    off = root / "off" / "method-c" / "seed-0"
    train_seed(load_config("method-c", None, TINY), 0, on)
    train_seed(load_config("method-c", None, [*TINY, "probe_starts=false"]), 0, off)
    return on, off


def test_the_probe_drives_every_test_start_at_every_test(probed) -> None:
    on, off = probed
    probe = pd.read_csv(on / layout.PROBE_CSV)
    assert list(probe.columns) == list(layout.PROBE_COLUMNS)
    assert len(probe) == 2 * 24
    assert probe.groupby("test")["start_index"].apply(list).tolist() == [list(range(24))] * 2
    assert (probe["steps"] >= 1).all() and (probe["steps"] <= 15).all()
    # a run ends at the cap or at a collision, never both short and safe
    short = probe[probe["steps"] < 15]
    assert short["collided"].all()
    # rewards are sums of per-step rewards in {-20, -10, 0, +10}
    assert (probe["reward"] % 10 == 0).all()
    assert not (off / layout.PROBE_CSV).exists()


def test_the_probe_changes_nothing_the_training_writes(probed) -> None:
    on, off = probed
    for name in (layout.EVALS_CSV, layout.TRAIN_CSV, layout.TRAJECTORIES_CSV):
        assert csv_rows(on / name, drop=TIMES) == csv_rows(off / name, drop=TIMES), name


def test_the_paper_test_run_is_one_of_the_probes_episodes(probed) -> None:
    on, _ = probed
    evals = pd.read_csv(on / layout.EVALS_CSV)
    probe = pd.read_csv(on / layout.PROBE_CSV)
    for _, e in evals.iterrows():
        p = probe[(probe["test"] == e["test"]) & (probe["start_index"] == e["start_index"])]
        assert len(p) == 1
        # the same network from the same start, greedy and noise-free: the same episode
        assert p["reward"].item() == e["reward"] and p["steps"].item() == e["steps"]


def test_reuse_judged_on_the_probe_uses_the_probe_mean(tmp_path: Path) -> None:
    rdir = tmp_path / "method-g" / "seed-0"
    train_seed(load_config("method-g", None, TINY), 0, rdir)
    probe = pd.read_csv(rdir / layout.PROBE_CSV)
    evals = pd.read_csv(rdir / layout.EVALS_CSV)
    assert len(evals) == 2 and len(probe) == 48
    kept = probe[~probe["start_index"].isin((9, 13, 17, 21))]
    means = kept.groupby("test")["reward"].mean().to_numpy()
    # the rule of BestTargetReuse on those means: the second test fires iff it drops below 30 %
    fires = means[0] > 0 and means[1] < 0.3 * means[0]
    assert bool(evals["reuse_fired"].iloc[1]) == fires


def test_collisions_that_are_not_terminal_bootstrap_through_the_recovery(tmp_path: Path) -> None:
    config = load_config(
        "method-b", None, [*TINY, "collision_terminal=false", "probe_starts=false"]
    )
    rdir = tmp_path / "method-b" / "seed-0"
    train_seed(config, 0, rdir)
    ckpt = load_checkpoint(rdir / layout.CHECKPOINT_PT)
    memory = ReplayMemory(config.replay_capacity)
    memory.load_state_dict(ckpt["memory"])
    n = len(memory)
    batch = memory.sample(n)  # with replacement, but n draws of ~150 see most of them
    rewards, dones = np.asarray(batch.rewards), np.asarray(batch.dones)
    assert (rewards == -20).any(), "no collision in the memory: the test proves nothing"
    assert not dones.any()  # nothing is terminal, collisions included
    train = pd.read_csv(rdir / layout.TRAIN_CSV)
    assert train["collisions"].sum() >= 1


def _with_probe(run: Path, rewards_by_test: list[float], reversal_reward: float) -> None:
    rows = []
    for t, r in enumerate(rewards_by_test, start=1):
        for i in range(24):
            rev = i in (9, 13, 17, 21)
            rows.append(
                {
                    "test": t,
                    "step": 100 * t,
                    "start_index": i,
                    "reward": reversal_reward if rev else r,
                    "steps": 3 if rev else 30,
                    "collided": rev,
                    "far_share": 0.5,
                    "seconds": 0.01,
                }
            )
    pd.DataFrame(rows).to_csv(run / layout.PROBE_CSV, index=False)


def test_the_report_rests_on_the_probe_and_prints_the_papers_measure_beside_it(
    tmp_path: Path,
) -> None:
    build_good(tmp_path)
    # The probe says the opposite of the one-start measure for C1: (a) drives well, (b) poorly.
    for run in find_runs(tmp_path):
        level = {"method-a": 250.0, "method-b": 60.0}.get(run.method, 280.0)
        _with_probe(run.path, [level + run.seed] * NUM_TESTS, reversal_reward=-20.0)
    scores = probe_scores(load_probe(find_runs(tmp_path)))
    one = scores[(scores["method"] == "method-a") & (scores["seed"] == 0)]
    assert one["reward"].tolist() == [250.0] * NUM_TESTS  # the reversal starts are left out
    assert one["reversal_reward"].tolist() == [-20.0] * NUM_TESTS
    claims = {c.key: c for c in evaluate_claims(tmp_path)}
    c1 = claims["C1"]
    assert c1.measure == "probe"
    assert c1.estimate == pytest.approx(60.0 - 250.0)
    assert c1.verdict == "not supported"
    assert any(d.startswith("the paper's measure") and "supported" in d for d in c1.details)
    text = write_report(tmp_path).read_text()
    assert "| C1 | mean test reward over the whole run, (b) − (a) | probe |" in text
    assert "of which the probe" in text


def test_runs_without_a_probe_keep_the_papers_measure(tmp_path: Path) -> None:
    for m in METHODS:
        for s in range(2):
            write_run(tmp_path, m, s, [100.0 + s] * NUM_TESTS)
    claims = {c.key: c for c in evaluate_claims(tmp_path)}
    assert claims["C1"].measure == "one start"
