"""Live curves (``dqnrobot run --tensorboard``): read back with TensorBoard's own reader, they are
the run's train.csv and evals.csv; they change no bit of the run; a resumed run continues the
same curves, with no point twice and none missing."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import TIMES, csv_rows, run_in_process
from protocols import as_sets, tiny
from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

from dqnrobot import layout
from dqnrobot.config import load_config
from dqnrobot.experiment.live import LOG_EVERY, LiveCurves, cut_back, read_records
from dqnrobot.experiment.loop import train_seed
from dqnrobot.experiment.saved_state import load_target_network_state
from dqnrobot.world.reversal import starts_needing_reversal
from dqnrobot.world.track import load_track

#: 100 warm-up steps, then 2 tests 60 steps apart (steps 160 and 220), test runs of at most 15
#: steps, the probe on: the progress report of step 200 comes between the first checkpoint and the
#: second, where the interrupted run is stopped.
OVERRIDES = tiny(
    warmup_steps=100, test_interval=60, num_tests=2, target_update_interval=60, test_max_steps=15
)
TESTS_AT = [160, 220]
METHOD = "method-d"
#: The tags whose values are wall-clock measurements, not results.
CLOCK_TAGS = ("time/steps_per_s",)


class Stop(Exception):
    """Raised from the progress callback: the run stops between two checkpoints."""


def curves(rdir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the run folder's event file: tag -> [(step, value)], as TensorBoard
    reads them (every point kept, no sampling)."""
    acc = EventAccumulator(str(rdir), size_guidance={SCALARS: 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def f32(text: str) -> float:
    """A CSV number as TensorBoard keeps it (a float32)."""
    return float(np.float32(float(text)))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same run three ways: without the curves, with them through the CLI, and with them
    stopped after its first checkpoint (at step 200) and resumed."""
    out = tmp_path_factory.mktemp("tb")
    config = load_config(METHOD, None, OVERRIDES)
    plain = train_seed(config, 0, out / "plain" / METHOD / "seed-0")
    r = run_in_process(
        out / "live", METHOD, "--seed", "0", "--tensorboard", sets=as_sets(OVERRIDES)
    )
    assert r.exit_code == 0, r.stderr

    resumed = out / "resumed" / METHOD / "seed-0"

    def stop_at_200(d: dict) -> None:
        if d["event"] == "step" and d["step"] == 200:
            raise Stop

    with pytest.raises(Stop):
        train_seed(config, 0, resumed, stop_at_200, tensorboard=True)
    before = curves(resumed)
    assert not (resumed / layout.DONE).exists()
    # The stopped run wrote points past its checkpoint (step 160), which the resume must drop.
    assert max(s for s, _ in before["rollout/ep_return"]) > TESTS_AT[0]
    train_seed(config, 0, resumed, tensorboard=True)
    return {"plain": plain, "live": out / "live" / METHOD / "seed-0", "resumed": resumed}


def test_logging_changes_no_bit_of_the_run(runs: dict[str, Path]) -> None:
    plain, live = runs["plain"], runs["live"]
    assert not (plain / layout.EVENTS_FILE).exists()
    assert (live / layout.EVENTS_FILE).is_file()
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert csv_rows(live / name) == csv_rows(plain / name), name
    assert csv_rows(live / "probe.csv", drop=TIMES) == csv_rows(plain / "probe.csv", drop=TIMES)
    a = torch.load(live / "model.pt", weights_only=True)
    b = torch.load(plain / "model.pt", weights_only=True)
    for part in ("online", "target", "best_target"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    a, b = (load_target_network_state(r / "target.pt") for r in (live, plain))
    assert all(torch.equal(a[k], b[k]) for k in b)
    # config.json records no trace of the option: the run's identity and digest are the same.
    assert (live / "config.json").read_text() == (plain / "config.json").read_text()


def test_the_curves_are_train_csv_and_evals_csv(runs: dict[str, Path]) -> None:
    rdir = runs["live"]
    c = curves(rdir)
    train = csv_rows(rdir / "train.csv")
    assert len(train) >= 5
    for tag, column in (
        ("ep_return", "return"),
        ("ep_length", "steps"),
        ("ep_collisions", "collisions"),
    ):
        assert c[f"rollout/{tag}"] == [(int(r["step"]), f32(r[column])) for r in train], tag

    evals = csv_rows(rdir / "evals.csv")
    assert [int(r["step"]) for r in evals] == TESTS_AT
    for tag, column in (
        ("reward", "reward"),
        ("steps", "steps"),
        ("collided", "collided"),
        ("reuse_fired", "reuse_fired"),
    ):
        assert c[f"test/{tag}"] == [(int(r["step"]), f32(r[column])) for r in evals], tag

    # The probe's mean over the starts that need no reversing (C1-C4's measure), and over all.
    hard = set(starts_needing_reversal(load_track("figure8")))
    assert len(hard) == 4
    probe = csv_rows(rdir / "probe.csv", drop=TIMES)
    means = zip((1, 2), c["test/probe_mean"], c["test/probe_mean_all"], strict=True)
    for test, (step, mean), (_, mean_all) in means:
        rewards = {
            int(r["start_index"]): float(r["reward"]) for r in probe if r["test"] == str(test)
        }
        assert len(rewards) == 24 and step == TESTS_AT[test - 1]
        assert mean == f32(np.mean([v for i, v in rewards.items() if i not in hard]))
        assert mean_all == f32(np.mean(list(rewards.values())))

    # An interval ends every LOG_EVERY steps (and at each test): epsilon 1 in the warm-up's
    # uniform actions, 0.2 after; the loss and max Q only where updates were made.
    assert LOG_EVERY == 100
    eps = f32("0.2")
    assert c["rollout/exploration_rate"] == [(100, 1.0), (160, eps), (200, eps), (220, eps)]
    assert [s for s, _ in c["train/loss"]] == [160, 200, 220]
    assert [s for s, _ in c["train/mean_max_q"]] == [160, 200, 220]
    assert all(v > 0 and np.isfinite(v) for _, v in c["train/loss"])
    assert [s for s, _ in c["time/steps_per_s"]] == [100, 160, 200, 220]


def test_a_resumed_run_continues_the_same_curves(runs: dict[str, Path]) -> None:
    live, resumed = curves(runs["live"]), curves(runs["resumed"])
    assert set(resumed) == set(live)
    for tag, points in resumed.items():
        steps = [s for s, _ in points]
        assert steps == sorted(steps) and len(set(steps)) == len(steps), tag  # none twice
        if tag in CLOCK_TAGS:
            assert steps == [s for s, _ in live[tag]]
        else:
            assert points == live[tag], tag  # none missing, none changed
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert csv_rows(runs["resumed"] / name) == csv_rows(runs["live"] / name), name


def test_a_record_cut_short_by_a_kill_is_cut_off(tmp_path: Path) -> None:
    with LiveCurves(tmp_path, 0, warmup_steps=0, epsilon=0.2) as live:
        for step in (10, 20, 30):
            live.episode(step, 10.0 * step, step, 0)
    path = tmp_path / layout.EVENTS_FILE
    whole = path.read_bytes()
    records = read_records(path)
    assert [e.step for _, e in records] == [0, 10, 20, 30]  # the file version, then the points
    assert records[0][1].file_version == "brain.Event:2"
    # A kill in the middle of the next record: its length is there, its data not.
    path.write_bytes(whole + struct.pack("<Q", 40) + b"\x00\x01")
    assert [e.step for _, e in read_records(path)] == [0, 10, 20, 30]
    cut_back(path, 20)  # the resume from a checkpoint at step 20
    assert [e.step for _, e in read_records(path)] == [0, 10, 20]
    assert path.read_bytes() == whole[: records[2][0]]
    # Resumed, it appends after what it kept, without a second file version.
    with LiveCurves(tmp_path, 20, warmup_steps=0, epsilon=0.2) as live:
        live.episode(25, 1.0, 5, 1)
    assert curves(tmp_path)["rollout/ep_return"] == [(10, 100.0), (20, 200.0), (25, 1.0)]
    # Cut back before every point, the file keeps its version, and gets no second one.
    cut_back(path, 5)
    LiveCurves(tmp_path, 5, warmup_steps=0, epsilon=0.2).close()
    assert [(e.step, e.file_version) for _, e in read_records(path)] == [(0, "brain.Event:2")]
    # An empty file (a fresh run's, the old one removed) starts with the version.
    path.write_bytes(b"")
    LiveCurves(tmp_path, 0, warmup_steps=0, epsilon=0.2).close()
    assert [e.file_version for _, e in read_records(path)] == ["brain.Event:2"]
