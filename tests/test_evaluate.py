"""Experiment 2 (evaluate_method) and the video, on runs with a randomly initialised network."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from dqnrobot.agent.network import QNetwork
from dqnrobot.analysis.video import FRAME_HEIGHT, VIDEO_START, write_video
from dqnrobot.config import load_config
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.experiment.evaluate import (
    evaluate_method,
    load_target_network,
    run_episode,
    single_thread,
)
from dqnrobot.experiment.record import read_config_record
from dqnrobot.experiment.saved_state import save_target_network
from dqnrobot.layout import EVAL_COLUMNS, EVAL_TRAJECTORY_COLUMNS

CAP = 12  # test_max_steps of the fake runs: short episodes keep the test fast


def trained_run(root: Path, method: str, seed: int, cap: int = CAP) -> Path:
    """A run folder with config.json and the target.pt of a randomly initialised QNetwork."""
    run = root / method / f"seed-{seed}"
    run.mkdir(parents=True)
    cfg = load_config(method).to_dict()
    cfg["test_max_steps"] = cap
    (run / "config.json").write_text(
        json.dumps(
            {"method": method, "seed": seed, "version": "test", "protocol": None, "config": cfg}
        )
    )
    torch.manual_seed(seed)
    save_target_network(run / "target.pt", QNetwork().state_dict())
    return run


def test_evaluate_writes_one_row_per_seed_and_start(tmp_path: Path) -> None:
    for seed in (0, 3):
        trained_run(tmp_path, "method-d", seed)
    (tmp_path / "method-d" / "seed-7").mkdir()  # no target.pt: not evaluated
    path = evaluate_method("method-d", track="concave", results=tmp_path)
    assert path == tmp_path / "method-d" / "eval-concave.csv"
    ev = pd.read_csv(path)
    assert list(ev.columns) == list(EVAL_COLUMNS)
    assert sorted(ev["seed"].unique()) == [0, 3]
    assert ev.groupby("seed")["start_index"].apply(list).tolist() == [list(range(24))] * 2
    assert ev["steps"].between(1, CAP).all()
    # An episode ends early only on a wall, and a wall ends it.
    assert (ev.loc[ev["steps"] < CAP, "collided"]).all()
    assert ev["far_share"].between(0, 1).all()

    traj = pd.read_csv(tmp_path / "method-d" / "eval-concave-trajectories.csv")
    assert list(traj.columns) == list(EVAL_TRAJECTORY_COLUMNS)
    assert (traj["test"] == -1).all()
    per_ep = traj.groupby(["seed", "start_index"])
    merged = ev.set_index(["seed", "start_index"]).join(
        pd.DataFrame(
            {
                "n": per_ep.size(),
                "r": per_ep["reward"].sum(),
                "lefts": per_ep["action"].apply(lambda a: int((a == 2).sum())),
                "rights": per_ep["action"].apply(lambda a: int((a == 1).sum())),
                "hit": per_ep["collided"].any(),
            }
        )
    )
    assert (merged["n"] == merged["steps"]).all()
    assert np.allclose(merged["r"], merged["reward"])
    assert (merged["lefts"] == merged["left_turns"]).all()
    assert (merged["rights"] == merged["right_turns"]).all()
    assert (merged["hit"] == merged["collided"]).all()
    # Greedy: every action taken is the argmax of the Q-values logged with it.
    q = traj[["q0", "q1", "q2", "q3"]].to_numpy()
    assert (q.argmax(axis=1) == traj["action"].to_numpy()).all()

    # The logged Q-values are those of the stored target network on a fresh rollout.
    run = tmp_path / "method-d" / "seed-3"
    net = load_target_network(run / "target.pt")
    # the run's own camera and rules (its config.json), on the other course
    env = make_run_env(read_config_record(run)["config"], CAP, track="concave")
    with single_thread():
        ep = run_episode(env, net, 5)
    rows = traj[(traj["seed"] == 3) & (traj["start_index"] == 5)]
    assert np.allclose(rows["q0"], [r["q0"] for r in ep.rows])
    assert np.allclose(rows["x"], [r["x"] for r in ep.rows])
    assert not list(tmp_path.glob("method-d/.*tmp"))  # atomic writes leave no temp file


def test_evaluate_without_runs_is_a_clean_error(tmp_path: Path) -> None:
    with pytest.raises(DqnRobotError, match="no trained runs of method-d"):
        evaluate_method("method-d", results=tmp_path)
    run = trained_run(tmp_path, "method-c", 0)
    (run / "target.pt").write_bytes(b"not a model")
    with pytest.raises(DqnRobotError, match="cannot read"):
        evaluate_method("method-c", results=tmp_path)


def test_video_has_one_frame_per_state(tmp_path: Path) -> None:
    run = trained_run(tmp_path, "method-b", 1, cap=8)
    path = write_video("method-b", seed=1, track="figure8", results=tmp_path)
    assert path == run / "video-figure8.mp4"
    net = load_target_network(run / "target.pt")
    with single_thread():
        env = make_run_env(read_config_record(run)["config"], 8)
        steps = run_episode(env, net, VIDEO_START).steps
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == steps + 1
    ok, frame = cap.read()
    assert ok and frame.shape[0] == FRAME_HEIGHT
    assert frame.shape[1] == int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) > FRAME_HEIGHT
    # The camera panel: the enlarged 50x30 view sits at the right, gray (equal channels).
    cam = frame[20:180, -310:-30].astype(int)
    assert np.abs(cam[..., 0] - cam[..., 2]).mean() < 12
    cap.release()
    with pytest.raises(DqnRobotError, match="no trained run"):
        write_video("method-b", seed=9, results=tmp_path)
