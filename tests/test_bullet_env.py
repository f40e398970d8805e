"""The pybullet world behind the env (issue 35): the Gymnasium contract, the registered 3D ids,
quiet output, and a run in it that is killed and resumes to the same results."""

from __future__ import annotations

import subprocess
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from helpers import TIMES, csv_rows, kill_after_first_checkpoint, run_command
from protocols import THREE_TESTS_NO_PROBE, as_sets

import dqnrobot  # noqa: F401  (registers the ids)
from dqnrobot.config import load_config
from dqnrobot.env import RobotEnv, make_env
from dqnrobot.env_state import restore, snapshot
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.world.bullet import BulletWorld

pytest.importorskip("pybullet")

SETS = as_sets([*THREE_TESTS_NO_PROBE, "world=pybullet"])


def test_check_env_in_the_3d_world() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # check_env warns that a wrapped env is not unwrapped
        check_env(RobotEnv(world="pybullet", render_mode="rgb_array"), skip_render_check=False)
        check_env(make_env(world="pybullet", max_steps=30), skip_render_check=True)


def test_the_3d_ids_and_a_run_config_build_the_pybullet_world(capfd) -> None:
    capfd.readouterr()
    for name in ("dqnrobot/Figure8-3D-v0", "dqnrobot/Concave-3D-v0"):
        env = gym.make(name, max_episode_steps=20)
        assert isinstance(env.unwrapped.world, BulletWorld)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (2, 30, 50) and obs.dtype == np.uint8
        env.close()
    run_env = make_run_env(load_config("method-d", overrides=["world=pybullet"]), 50)
    assert isinstance(run_env.unwrapped.world, BulletWorld)
    out, err = capfd.readouterr()
    # pybullet's C banner and its "argv[0]=" never reach a command's output
    assert "pybullet" not in out + err and "argv" not in out + err


def test_a_3d_episode_snapshot_repeats_in_a_new_env() -> None:
    env = make_env(world="pybullet", max_steps=300)
    env.reset(seed=4)
    actions = [int(a) for a in np.random.default_rng(1).integers(4, size=80)]
    for a in actions[:40]:
        *_, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(options={"start": "recover"})
    other = make_env(world="pybullet", max_steps=300)
    restore(other, snapshot(env))
    for a in actions[40:]:
        o1, r1, t1, _, i1 = env.step(a)
        o2, r2, t2, _, i2 = other.step(a)
        assert np.array_equal(o1, o2) and (r1, t1, i1["pose"]) == (r2, t2, i2["pose"])
        if t1:
            env.reset(options={"start": "recover"})
            other.reset(options={"start": "recover"})


@pytest.mark.slow
def test_a_killed_3d_run_resumes_to_the_uninterrupted_results(tmp_path: Path) -> None:
    whole = tmp_path / "whole"
    subprocess.run(
        run_command(whole, "method-d", "--seed", "0", sets=SETS),
        check=True,
        capture_output=True,
        timeout=300,
    )
    out = tmp_path / "killed"
    rdir = out / "method-d" / "seed-0"
    cmd = run_command(out, "method-d", "--seed", "0", sets=SETS)
    kill_after_first_checkpoint(cmd, rdir, after=0.3)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ref = whole / "method-d" / "seed-0"
    for name in ("evals.csv", "train.csv", "trajectories.csv"):
        assert csv_rows(rdir / name, drop=TIMES) == csv_rows(ref / name, drop=TIMES), name
    assert len(csv_rows(rdir / "evals.csv")) == 3
    a = torch.load(rdir / "model.pt", weights_only=True)
    b = torch.load(ref / "model.pt", weights_only=True)
    for k in a["online"]:
        assert torch.equal(a["online"][k], b["online"][k]), k


def test_bench_env_times_the_3d_world(capsys) -> None:
    from dqnrobot.bench.env import TARGET_3D_STEPS_PER_S, bench_env

    out = bench_env(steps=60, world="pybullet")
    assert set(out) >= {"3d_env_steps_per_s", "3d_drive_ms", "3d_frame_ms", "3d_sensors_ms"}
    assert out["3d_env_steps_per_s"] > 0 and 0 < out["3d_frame_ms"] < 100
    printed = capsys.readouterr().out
    assert f"the target of {TARGET_3D_STEPS_PER_S:.0f}" in printed
    assert "env_steps_per_s " not in printed.replace("3d env_steps_per_s", "")  # 3D only
