"""The runner over seeds: processes, a failing seed among good ones, threads, progress bars."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import evals_rows
from protocols import TWO_TESTS_NO_PROBE

from dqnrobot import layout
from dqnrobot.config import load_config
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.backends.base import Bars, Job, threads_per_job
from dqnrobot.experiment.files import atomic_write_json
from dqnrobot.experiment.record import config_record, read_config_record
from dqnrobot.experiment.runner import run_methods

TINY = TWO_TESTS_NO_PROBE


def test_seeds_train_in_parallel_and_a_failed_seed_does_not_stop_the_others(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = load_config("method-b", None, TINY)
    # Seed 2 is an unfinished run of this config whose checkpoint is broken: it must fail alone.
    bad = layout.run_dir(tmp_path, "method-b", 2)
    bad.mkdir(parents=True)
    atomic_write_json(bad / "config.json", config_record(config.to_dict(), "method-b", 2, None))
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint")

    with pytest.raises(DqnRobotError, match=r"^1 of 3 runs failed: method-b seed 2$"):
        run_methods(["method-b"], [0, 1, 2], jobs=2, out=tmp_path, overrides=TINY, progress=False)

    err = capsys.readouterr().err
    assert f"method-b seed 2 failed: checkpoint {bad / 'checkpoint.pt'} is corrupt" in err
    assert "method-b seed 0: done" in err and "method-b seed 1: done" in err
    for seed in (0, 1):
        rdir = layout.run_dir(tmp_path, "method-b", seed)
        assert layout.is_done(rdir)
        assert [r["test"] for r in evals_rows(rdir)] == ["1", "2"]
        assert not layout.lock_path(rdir).exists()
    assert evals_rows(layout.run_dir(tmp_path, "method-b", 0)) != evals_rows(
        layout.run_dir(tmp_path, "method-b", 1)
    )
    assert not layout.is_done(bad)
    assert (bad / "checkpoint.pt").read_bytes() == b"not a checkpoint"

    # Run again: the finished seeds are skipped with a line each, the broken one fails again.
    with pytest.raises(DqnRobotError, match="checkpoint .* is corrupt"):
        run_methods(["method-b"], [0, 1, 2], jobs=2, out=tmp_path, overrides=TINY, progress=False)
    err = capsys.readouterr().err
    assert err.count(": finished (") == 2 and "method-b seed 1: finished" in err


def test_threads_are_shared_out_between_jobs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert [threads_per_job(j, cpus=16) for j in (1, 2, 3, 16, 32)] == [16, 8, 5, 1, 1]
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    assert [threads_per_job(j, cpus=16) for j in (1, 2, 8)] == [4, 4, 2]


def test_a_progress_bar_per_run_shows_step_test_reward_and_speed(tmp_path: Path) -> None:
    config = load_config("method-b", None, TINY)
    jobs = [Job("method-b", s, layout.run_dir(tmp_path, "method-b", s), config) for s in (0, 3)]
    bars = Bars(True, jobs)
    try:
        event = {"step": 260, "test": 1, "num_tests": 2, "last_reward": 470.0, "steps_per_s": 123.4}
        bars.update("method-b seed 3", event)
        tasks = {t.description: t for t in bars.progress.tasks}
        assert set(tasks) == {"method-b seed 0", "method-b seed 3"}
        t = tasks["method-b seed 3"]
        assert (t.completed, t.total) == (260, config.total_steps)
        assert t.fields == {"test": 1, "num_tests": 2, "last": "470", "sps": "123"}
        assert tasks["method-b seed 0"].completed == 0
    finally:
        bars.stop()


def test_unknown_backend_and_an_address_without_ray_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DqnRobotError, match="backend must be"):
        run_methods(["method-b"], [0], out=tmp_path, overrides=TINY, backend="slurm")
    with pytest.raises(DqnRobotError, match="only for --backend ray"):
        run_methods(["method-b"], [0], out=tmp_path, overrides=TINY, address="ray://x:1")
    assert list(tmp_path.iterdir()) == []


def test_several_methods_share_one_pool_and_are_checked_before_anything_is_written(
    tmp_path: Path,
) -> None:
    # a bad second method: nothing of the first one is written either
    with pytest.raises(DqnRobotError, match="unknown method 'method-z'"):
        run_methods(["method-a", "method-z"], [0], out=tmp_path, overrides=TINY, progress=False)
    assert list(tmp_path.iterdir()) == []
    trained = run_methods(
        ["method-a", "method-c"], [0, 1], jobs=2, out=tmp_path, overrides=TINY, progress=False
    )
    # queued seed by seed, so that a command cut short has both methods at the same seeds
    assert [str(p.relative_to(tmp_path)) for p in trained] == [
        "method-a/seed-0",
        "method-c/seed-0",
        "method-a/seed-1",
        "method-c/seed-1",
    ]
    for rdir in trained:
        record = read_config_record(rdir)
        assert record["config"]["camera"] == ("nobody" if "method-a" in str(rdir) else "body")
        assert record["config"]["best_target_reuse"] == ("method-c" in str(rdir))
        assert layout.is_done(rdir)
