"""The robot-side driver (robot/, package ``dqnrobot_drive``), with no hardware: a recorded
simulated episode fed through it gives the simulated rollout's actions; its wheel commands reach
gpiozero's mock pins in order and stop on Ctrl-C or an error; its preprocessing is the
training's; and it installs and dry-runs in a fresh venv without torch."""

from __future__ import annotations

import csv
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from dqnrobot_drive.bench import latency
from dqnrobot_drive.cameras import CameraError, RecordedFrames, open_source
from dqnrobot_drive.cli import main as drive_main
from dqnrobot_drive.drive import preprocessor_for, run
from dqnrobot_drive.motors import DryRun, GpioMotors, MotorError, wheel_values
from dqnrobot_drive.policy import Policy, PolicyError
from dqnrobot_drive.preprocess import (
    FrameStack,
    PreprocessError,
    Preprocessor,
    crop_window,
    to_gray,
)
from gpiozero.pins.mock import MockFactory, MockPWMPin

from dqnrobot.experiment.envs import make_run_env
from dqnrobot.experiment.evaluate import load_target_network, run_episode, single_thread
from dqnrobot.experiment.record import read_config_record
from dqnrobot.export import EXPECTED_CSV, FRAMES_DIR, export_run, record_episode
from dqnrobot.world.camera import GRAY_WEIGHTS

ROOT = Path(__file__).parent.parent
PUBLISHED = ROOT / "results" / "paper" / "method-d" / "seed-0"
#: What a copy of robot/ leaves out: what an install or a test run left there.
IGNORED = shutil.ignore_patterns("build", "*.egg-info", "__pycache__")
#: A test start from which the published network drives the whole test run (300 steps).
START = 5


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(the export folder of the published network, its recorded episode from START)."""
    out = tmp_path_factory.mktemp("drive")
    export_run(PUBLISHED, out / "export", check_states=32)
    episode = record_episode(PUBLISHED, out / "episode", START)
    return out / "export", episode


def expected_actions(episode: Path) -> list[int]:
    with open(episode / EXPECTED_CSV, newline="") as f:
        return [int(r["action"]) for r in csv.DictReader(f)]


def test_a_recorded_episode_drives_as_the_simulated_rollout(exported: tuple[Path, Path]) -> None:
    export, episode = exported
    # The simulated rollout, as `dqnrobot evaluate` drives it: the PyTorch network in the env.
    config = read_config_record(PUBLISHED)["config"]
    env = make_run_env(config, config["test_max_steps"])
    with single_thread():
        rollout = run_episode(env, load_target_network(PUBLISHED / "target.pt"), START)
    env.close()
    assert rollout.steps == 300 and not rollout.collided
    frames = sorted((episode / FRAMES_DIR).glob("*.png"))
    assert len(frames) == rollout.steps + 1  # the start's frame, then one per action
    # The PNGs are the simulated camera's frames bit for bit (lossless, RGB kept).
    assert cv2.imread(str(frames[0])).shape == (30, 50, 3)

    policy = Policy(export)
    dry = DryRun(policy.max_wheel_speed, out=None)
    source = RecordedFrames(episode / FRAMES_DIR)
    steps = run(source, policy, dry, preprocessor_for(policy), pace=False)
    actions = [s.action for s in steps]
    assert actions[:-1] == [r["action"] for r in rollout.rows]  # every one of the 300
    assert actions == expected_actions(episode)  # the last: the state the episode ended in
    # The wheels got each action's table values, in order, then a stop.
    table = {a.index: (a.left, a.right) for a in policy.actions}
    assert dry.log == [(a, *table[a]) for a in actions] + [(-1, 0.0, 0.0)]
    # Q-values as the simulation's (float error apart).
    q = np.array([[r[f"q{i}"] for i in range(4)] for r in rollout.rows])
    np.testing.assert_allclose(np.stack([s.q for s in steps[:-1]]), q, rtol=1e-5, atol=1e-3)


def test_a_lossless_video_drives_as_its_frames(exported: tuple[Path, Path], tmp_path: Path) -> None:
    export, episode = exported
    video = tmp_path / "episode.mkv"
    files = sorted((episode / FRAMES_DIR).glob("*.png"))
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 2, (50, 30))
    for f in files:
        writer.write(cv2.imread(str(f)))
    writer.release()
    policy = Policy(export)
    dry = DryRun(policy.max_wheel_speed, out=None)
    steps = run(open_source(str(video)), policy, dry, preprocessor_for(policy), pace=False)
    assert [s.action for s in steps] == expected_actions(episode)


def test_the_gray_frames_and_their_stack_are_the_training_envs() -> None:
    from gymnasium.wrappers import FrameStackObservation, GrayscaleObservation

    from dqnrobot.env import make_env

    env = make_env(max_steps=6)
    wrapper = env.env
    assert isinstance(env, FrameStackObservation) and isinstance(wrapper, GrayscaleObservation)
    rng = np.random.default_rng(1)
    for _ in range(20):
        rgb = rng.integers(0, 256, (30, 50, 3), dtype=np.uint8)
        assert np.array_equal(to_gray(rgb, GRAY_WEIGHTS), wrapper.observation(rgb))
    white = np.full((30, 50, 3), 255, np.uint8)
    assert np.array_equal(to_gray(white, GRAY_WEIGHTS), wrapper.observation(white))
    # The stack: the first frame twice, then the previous and the newest.
    obs, _ = env.reset(seed=0)
    stack = FrameStack()
    a, b, c = (np.full((30, 50), v, np.uint8) for v in (1, 2, 3))
    assert np.array_equal(stack.push(a), np.stack([a, a]))
    assert np.array_equal(stack.push(b), np.stack([a, b]))
    assert np.array_equal(stack.push(c), np.stack([b, c]))
    assert np.array_equal(obs[0], obs[1])  # the env's first state: its frame twice
    env.close()


@pytest.mark.parametrize(
    ("hfov", "horizon_row", "camera_hfov", "k"),
    [(45.0, 15.0, 45.0, 4), (45.0, 15.0, 70.0, 6), (60.0, 3.0, 110.0, 8)],
)
def test_a_camera_image_is_cut_to_the_simulated_field_of_view(
    hfov: float, horizon_row: float, camera_hfov: float, k: int
) -> None:
    """A camera image that holds the simulated frame, each of its pixels k x k camera pixels
    at the place a level pinhole camera of ``camera_hfov`` would see it, gives the frame back."""
    frame = np.random.default_rng(2).integers(0, 256, (30, 50, 3), dtype=np.uint8)
    big = cv2.resize(frame, (50 * k, 30 * k), interpolation=cv2.INTER_NEAREST)
    # The camera's image: width W with the same focal length in pixels as the enlarged frame.
    focal = k * 25 / math.tan(math.radians(hfov) / 2)
    width = 2 * round(focal * math.tan(math.radians(camera_hfov) / 2))  # even: centred exactly
    height = 2 * round(width * 0.375)
    camera_hfov = math.degrees(2 * math.atan(width / 2 / focal))  # of the whole-pixel width
    x0, y0 = (width - 50 * k) // 2, height // 2 - round(horizon_row * k)
    image = np.zeros((height, width, 3), np.uint8)
    image[y0 : y0 + 30 * k, x0 : x0 + 50 * k] = big
    win = crop_window(width, height, hfov, horizon_row, camera_hfov_deg=camera_hfov)
    assert (win.x, win.y, win.w, win.h) == (x0, y0, 50 * k, 30 * k)
    pre = Preprocessor(hfov, horizon_row, GRAY_WEIGHTS, camera_hfov_deg=camera_hfov)
    assert np.array_equal(pre.frame(image), frame)


def test_a_lens_too_narrow_or_a_level_camera_for_a_lens_shift_is_refused() -> None:
    with pytest.raises(PreprocessError, match="use a wider lens"):
        crop_window(640, 480, 45.0, 15.0, camera_hfov_deg=40.0)
    # "ours": the horizon at row 3 of 30 needs a tall view below it from a level camera ...
    with pytest.raises(PreprocessError, match="tilt the camera"):
        crop_window(640, 480, 60.0, 3.0, camera_hfov_deg=62.0)
    # ... or the camera tilted so that the frame's centre is on its axis.
    win = crop_window(640, 480, 60.0, 3.0, camera_hfov_deg=62.0, axis_row=15.0)
    assert win.h == round(win.w * 0.6) and abs(win.y + win.h / 2 - 240) <= 1


def test_the_wheels_get_each_action_in_order_and_stop_on_an_error(
    exported: tuple[Path, Path],
) -> None:
    export, episode = exported
    policy = Policy(export)
    expected = expected_actions(episode)
    for phase_enable in (False, True):
        factory = MockFactory(pin_class=MockPWMPin)
        motors = GpioMotors((5, 6), (13, 19), policy.max_wheel_speed, phase_enable, factory)
        pins = [factory.pin(n) for n in (5, 6, 13, 19)]
        seen = _drive_until_the_camera_fails(episode, policy, motors, pins, after=12)
        want = []
        for a in expected[:12]:
            left, right = wheel_values(policy.actions[a], policy.max_wheel_speed)
            if phase_enable:  # (phase, enable): the phase pin high for backward
                want.append((float(left < 0), abs(left), float(right < 0), abs(right)))
            else:  # (forward, backward)
                want.append((max(left, 0), max(-left, 0), max(right, 0), max(-right, 0)))
        assert seen == [tuple(round(v, 6) for v in w) for w in want]
        assert any(0 < v < 1 for w in want for v in w)  # PWM duties, not just on and off
        assert [p.state for p in pins] == [0, 0, 0, 0]  # stopped before the error went on
        motors.close()


def _drive_until_the_camera_fails(
    episode: Path, policy: Policy, motors: GpioMotors, pins: list, after: int
) -> list[tuple[float, ...]]:
    """Drive on the recorded frames until the camera fails after ``after`` frames; returns the
    pins' states after each wheel command."""
    seen: list[tuple[float, ...]] = []

    class Failing(RecordedFrames):
        def read(self) -> np.ndarray | None:
            if len(seen) == after:
                raise OSError("camera unplugged")
            return super().read()

    def record(step: object) -> None:
        seen.append(tuple(round(p.state, 6) for p in pins))

    with pytest.raises(OSError, match="unplugged"):
        source = Failing(episode / FRAMES_DIR)
        run(source, policy, motors, preprocessor_for(policy), on_step=record, pace=False)
    return seen


def test_ctrl_c_stops_the_motors_first(
    exported: tuple[Path, Path], capsys: pytest.CaptureFixture
) -> None:
    export, episode = exported
    policy = Policy(export)
    dry = DryRun(policy.max_wheel_speed, out=None)

    class Interrupted(RecordedFrames):
        def read(self) -> np.ndarray | None:
            if len(dry.log) == 3:
                raise KeyboardInterrupt
            return super().read()

    with pytest.raises(KeyboardInterrupt):
        run(Interrupted(episode / FRAMES_DIR), policy, dry, preprocessor_for(policy), pace=False)
    assert len(dry.log) == 4 and dry.log[-1] == (-1, 0.0, 0.0)


def test_each_action_is_held_for_its_duration(exported: tuple[Path, Path]) -> None:
    export, episode = exported
    policy = Policy(export)
    now = [100.0]
    slept: list[float] = []

    def clock() -> float:
        now[0] += 0.004  # each look at the clock: 4 ms of capture and inference
        return now[0]

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    steps = run(
        RecordedFrames(episode / FRAMES_DIR),
        policy,
        DryRun(policy.max_wheel_speed, out=None),
        preprocessor_for(policy),
        steps=5,
        clock=clock,
        sleep=sleep,
    )
    assert len(steps) == 5 and policy.duration == 0.5
    assert slept == pytest.approx([0.5 - 0.008] * 5)  # the rest of each action's 0.5 s
    assert [s.seconds for s in steps] == pytest.approx([0.004] * 5)


def test_the_command_dry_runs_and_bad_input_is_one_line(
    exported: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    export, episode = exported
    code = drive_main(
        [str(export), "--source", str(episode / FRAMES_DIR), "--no-pace", "--steps", "7"]
    )
    out, err = capsys.readouterr()
    assert code == 0 and err.strip() == "7 actions"
    logged = [int(line.split()[2]) for line in out.splitlines() if line.startswith("step ")]
    assert logged == expected_actions(episode)[:7]

    assert drive_main([str(tmp_path), "--source", str(episode / FRAMES_DIR)]) == 2
    assert capsys.readouterr().err.startswith("error: cannot read the policy description")
    assert drive_main([str(export), "--source", str(tmp_path / "none")]) == 2
    assert "no such camera or recording" in capsys.readouterr().err
    assert drive_main([str(export), "--source", str(episode / FRAMES_DIR), "--motors", "gpio"]) == 2
    assert "needs --left and --right" in capsys.readouterr().err
    with pytest.raises(CameraError, match="no frames"):
        open_source(str(tmp_path))
    (tmp_path / "policy.json").write_text('{"format": "other"}')
    with pytest.raises(PolicyError, match="not a dqnrobot-policy v1"):
        Policy(tmp_path)
    turn = Policy(export).actions[1]  # turn right: the left wheel the table's fastest
    with pytest.raises(MotorError, match="more than its full speed"):
        wheel_values(turn, 0.1)
    assert wheel_values(turn, turn.left_mps) == (1.0, turn.right)
    # A motor faster than the simulated robot's fastest wheel runs at a share of its power.
    assert wheel_values(turn, 2 * turn.left_mps) == (0.5, turn.right / 2)


def test_the_latency_benchmark_times_every_step(exported: tuple[Path, Path]) -> None:
    export, episode = exported
    result = latency(export, episode / FRAMES_DIR, repeats=1, warmup=5)
    assert result["steps"] == 301 - 5 and result["cpu"]
    assert 0 < result["inference_ms"] <= result["median_ms"] <= result["max_ms"]
    assert result["preprocess_640x480_ms"] > 0


@pytest.mark.slow
def test_the_driver_installs_and_dry_runs_in_a_fresh_venv_without_torch(
    exported: tuple[Path, Path], tmp_path: Path
) -> None:
    export, episode = exported
    # A copy of the package: pip builds in the source folder, which must stay clean.
    source = shutil.copytree(ROOT / "robot", tmp_path / "robot", ignore=IGNORED)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    # This venv's pip installs into the fresh one, from the package index as configured here.
    install = [sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet"]
    r = subprocess.run([*install, str(source)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    for heavy in ("torch", "pymunk", "matplotlib", "dqnrobot"):
        gone = subprocess.run([str(python), "-c", f"import {heavy}"], capture_output=True)
        assert gone.returncode != 0, f"{heavy} is importable in the robot's venv"
    drive = venv / "bin" / "dqnrobot-drive"
    r = subprocess.run(
        [str(drive), str(export), "--source", str(episode / FRAMES_DIR), "--no-pace"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    logged = [int(line.split()[2]) for line in r.stdout.splitlines() if line.startswith("step ")]
    assert logged == expected_actions(episode)
