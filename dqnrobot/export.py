"""A run's final network for use outside this package (``dqnrobot export``): ONNX plus a JSON of
everything a driver must do around it, and a recorded simulated episode to check a driver with.

``export_run(run_dir, out)`` writes

    out/policy.onnx   the Q-network: input ``obs``, (N, 2, 30, 50) uint8 (N = 1 or more), the
                      1/255 scaling inside; output ``q``, (N, 4) float32; opset :data:`OPSET`
    out/policy.json   the preprocessing (frame size, grayscale weights and rounding, stacking
                      order), the camera's geometry from the run's config.json, the action table
                      (wheel speeds, duration) and where the network came from

and ``record_episode(run_dir, out, start_index)`` writes one greedy episode of the same network
in the run's simulated world, driven exactly as ``dqnrobot evaluate`` drives (its camera's RGB
frames, losslessly as PNG, and the actions the rollout took), the input of the robot-side
driver's dry run (``robot/``, package ``dqnrobot_drive``) and of its tests.

The ONNX file is exported with torch's TorchScript-based exporter (``dynamo=False``), which needs
no onnxscript, and checked at once: onnxruntime must give PyTorch's Q-values and greedy actions.
"""

from __future__ import annotations

import json
import math
import tempfile
import warnings
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import torch

from dqnrobot import layout
from dqnrobot.actions import ACTION_NAMES, NUM_ACTIONS
from dqnrobot.agent.network import QNetwork
from dqnrobot.env import RobotEnv, world_options
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.envs import make_run_env
from dqnrobot.experiment.evaluate import greedy_q, load_target_network, single_thread
from dqnrobot.experiment.files import atomic_write_bytes, atomic_write_text
from dqnrobot.experiment.record import read_config_record
from dqnrobot.experiment.rollout import greedy_episode
from dqnrobot.world.camera import GRAY_WEIGHTS, IMAGE_HEIGHT, IMAGE_WIDTH

#: The ONNX opset (>= 14, as Stable-Baselines3's export guide asks; 17 has every op used here).
OPSET = 17
ONNX_NAME = "policy.onnx"
JSON_NAME = "policy.json"
#: The JSON's format, for a driver to check it reads what it expects.
FORMAT = "dqnrobot-policy"
FORMAT_VERSION = 1
#: Which network of a run: its published final target network, or model.pt's float32 copy.
WEIGHTS = ("target", "model")
#: A recorded episode: its frames' folder and the actions the simulated rollout took.
FRAMES_DIR = "frames"
EXPECTED_CSV = "expected.csv"


def load_run_network(run_dir: Path, weights: str = "target") -> torch.nn.Module:
    """A finished run's final target network, float32, in eval mode.

    Args:
        run_dir: the run folder (``<results>/<method>/seed-<k>``, published or not).
        weights: ``"target"``: target.pt, the published network (bfloat16 values, what
            ``dqnrobot evaluate`` and the training's own test runs drive); ``"model"``: model.pt's
            float32 target network (only on the machine that trained the run: never published).

    Raises:
        DqnRobotError: an unknown ``weights``, or the file is missing or does not fit QNetwork.
    """
    run_dir = Path(run_dir)
    if weights == "target":
        return load_target_network(run_dir / layout.TARGET_PT)
    if weights != "model":
        raise DqnRobotError(f"weights must be one of {', '.join(WEIGHTS)}, got {weights!r}")
    path = run_dir / layout.MODEL_PT
    if not path.is_file():
        raise DqnRobotError(f"missing network file: {path} (only the training machine has it)")
    net = QNetwork()
    net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True)["target"])
    return net.eval()


def _run_config(run_dir: Path) -> dict[str, Any]:
    record = read_config_record(run_dir)
    if record is None:
        raise DqnRobotError(f"no run in {run_dir}: it has no {layout.CONFIG_JSON}")
    if not layout.is_done(run_dir):
        raise DqnRobotError(f"the run in {run_dir} has not finished (no {layout.DONE})")
    return record


def onnx_bytes(net: torch.nn.Module) -> bytes:
    """``net`` as an ONNX model: input ``obs`` (N, 2, 30, 50) uint8, output ``q`` (N, 4).

    Args:
        net: a :class:`~dqnrobot.agent.network.QNetwork` in eval mode.
    """
    example = torch.zeros((1, 2, IMAGE_HEIGHT, IMAGE_WIDTH), dtype=torch.uint8)
    with tempfile.TemporaryDirectory(prefix="dqnrobot-export-") as tmp, warnings.catch_warnings():
        # The legacy exporter's deprecation notice, and the tracer's note that the network's
        # input-shape check becomes a constant (it is: the shape is fixed but for the batch).
        warnings.simplefilter("ignore")
        path = Path(tmp) / ONNX_NAME
        torch.onnx.export(
            net,
            (example,),
            path,
            input_names=["obs"],
            output_names=["q"],
            dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
        return path.read_bytes()


def check_onnx(model: bytes, net: torch.nn.Module, observations: np.ndarray) -> float:
    """onnxruntime's Q-values of ``observations`` against PyTorch's.

    Args:
        model: the ONNX model.
        net: the network it was exported from.
        observations: (N, 2, 30, 50) uint8 states.

    Returns:
        the largest |Q_onnx - Q_torch|.

    Raises:
        DqnRobotError: a greedy action differs, or a Q-value by more than float tolerance.
    """
    import onnxruntime as ort

    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    ours = session.run(None, {"obs": observations})[0]
    with torch.inference_mode():
        theirs = net(torch.from_numpy(observations)).numpy()
    if not np.allclose(ours, theirs, rtol=1e-5, atol=1e-3):
        raise DqnRobotError("the ONNX model's Q-values differ from PyTorch's beyond float error")
    if not np.array_equal(ours.argmax(axis=1), theirs.argmax(axis=1)):
        raise DqnRobotError("the ONNX model's greedy actions differ from PyTorch's")
    return float(np.max(np.abs(ours - theirs)))


def policy_description(record: dict[str, Any], weights: str, max_abs_dq: float) -> dict[str, Any]:
    """policy.json's content for the run whose config.json is ``record``.

    Args:
        record: the run's config.json.
        weights: which of its networks was exported (:data:`WEIGHTS`).
        max_abs_dq: the export check's largest |Q_onnx - Q_torch|.
    """
    config = record["config"]
    geometry = world_options(config)["camera_geometry"]
    env = make_run_env(config, 1)
    spec = cast(RobotEnv, env.unwrapped).spec_robot  # the robot the run trained with
    env.close()
    f = geometry.focal_px
    speeds = [spec.wheel_speeds(a) for a in range(NUM_ACTIONS)]
    top = max(abs(v) for pair in speeds for v in pair)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "network": {
            "file": ONNX_NAME,
            "opset": OPSET,
            "input": {
                "name": "obs",
                "shape": ["N", 2, IMAGE_HEIGHT, IMAGE_WIDTH],
                "dtype": "uint8",
                "scaling": "divided by 255 inside the network",
            },
            "output": {"name": "q", "shape": ["N", NUM_ACTIONS], "dtype": "float32"},
            "greedy": "the action of the largest Q-value; of equal ones, the lowest action",
            "weights": weights,
            "export_check_max_abs_dq": max_abs_dq,
        },
        "source": {
            "method": record.get("method"),
            "seed": record.get("seed"),
            "version": record.get("version"),
            "config_digest": record.get("digest"),
            "precision": config.get("precision"),
        },
        "preprocessing": {
            "frame": {"width": IMAGE_WIDTH, "height": IMAGE_HEIGHT, "channels": "RGB"},
            "resize": (
                "crop the camera image to the frame's field of view (5:3, the horizon at "
                "camera.horizon_row), then shrink it by area averaging (OpenCV INTER_AREA)"
            ),
            "gray": {
                "weights_rgb": list(GRAY_WEIGHTS),
                "rounding": "truncate: uint8(w_r*R + w_g*G + w_b*B), summed in float64 (gymnasium "
                "GrayscaleObservation)",
            },
            "stack": {
                "frames": 2,
                "order": "obs[0] the previous frame phi_{t-1}, obs[-1] the newest frame phi_t",
                "first_state": "the first frame twice",
            },
        },
        "camera": {
            "preset": config.get("camera_preset"),
            "mount": geometry.mount,
            "height_m": geometry.height,
            "forward_m": geometry.forward,
            "hfov_deg": geometry.hfov_deg,
            "horizon_row": geometry.horizon_row,
            "focal_px": f,
            "degrees_above_horizon": math.degrees(math.atan(geometry.horizon_row / f)),
            "degrees_below_horizon": math.degrees(
                math.atan((IMAGE_HEIGHT - geometry.horizon_row) / f)
            ),
            "tilt_deg": geometry.tilt_deg,
            "level": "the optical axis horizontal; the horizon's row is a lens shift, not a tilt",
            "center_line": config.get("center_line"),
            "noise": config.get("camera_noise"),
        },
        "actions": {
            "duration_s": spec.action_duration,
            "max_wheel_speed_mps": top,
            "table": [
                {
                    "index": a,
                    "name": ACTION_NAMES[a],
                    "left_mps": left,
                    "right_mps": right,
                    "left": left / top,
                    "right": right / top,
                }
                for a, (left, right) in enumerate(speeds)
            ],
        },
        "robot": {
            "diameter_m": spec.diameter,
            "height_m": spec.height,
            "wheel_diameter_m": spec.wheel_diameter,
            "axle_track_m": spec.axle_track,
        },
    }


def sample_observations(config: dict[str, Any], net: torch.nn.Module, n: int) -> np.ndarray:
    """``n`` states from episodes of ``net`` in the run's world: from the test starts in turn,
    greedy but for one action in five drawn at random (so that the states also cover what a
    greedy run never reaches), each episode up to the run's test length.

    Args:
        config: the run's config.json ``config``.
        net: the network that drives.
        n: how many states.
    """
    env = make_run_env(config, int(config.get("test_max_steps", 300)))
    rng = np.random.default_rng(0)
    starts = len(cast(RobotEnv, env.unwrapped).track.test_starts)
    out: list[np.ndarray] = []
    episode = 0
    while len(out) < n:
        obs, _ = env.reset(seed=episode, options={"start": "test", "index": episode % starts})
        episode += 1
        done = False
        while not done and len(out) < n:
            out.append(obs)
            greedy = int(np.argmax(greedy_q(net, obs)))
            action = int(rng.integers(NUM_ACTIONS)) if rng.random() < 0.2 else greedy
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.close()
    return np.stack(out)


def export_run(
    run_dir: Path, out: Path, weights: str = "target", check_states: int = 256
) -> tuple[Path, Path]:
    """Write a finished run's final network as ``out/policy.onnx`` and ``out/policy.json``.

    Args:
        run_dir: the run folder.
        out: the folder to write into (created when missing).
        weights: ``"target"`` (target.pt) or ``"model"`` (model.pt's float32 target network).
        check_states: how many states of the network's own episodes the ONNX model is checked
            on before anything is written.

    Returns:
        (the ONNX file, the JSON file).

    Raises:
        DqnRobotError: no finished run there, an unreadable network, or a failed check.
    """
    run_dir, out = Path(run_dir), Path(out)
    record = _run_config(run_dir)
    net = load_run_network(run_dir, weights)
    with single_thread():
        model = onnx_bytes(net)
        states = sample_observations(record["config"], net, check_states)
        max_dq = check_onnx(model, net, states)
    description = policy_description(record, weights, max_dq)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / ONNX_NAME, model)
    atomic_write_text(out / JSON_NAME, json.dumps(description, indent=2) + "\n")
    return out / ONNX_NAME, out / JSON_NAME


class _FrameTap:
    """Keeps the RGB frames of a run env (``make_run_env``) as its GrayscaleObservation receives
    them: exactly the camera frames whose gray stack the network sees."""

    def __init__(self, env: Any) -> None:
        from gymnasium.wrappers import GrayscaleObservation

        self.frames: list[np.ndarray] = []
        wrapper = env
        while not isinstance(wrapper, GrayscaleObservation):
            wrapper = wrapper.env  # FrameStackObservation(GrayscaleObservation(...))
        to_gray = wrapper.func

        def tap(frame: np.ndarray) -> Any:
            self.frames.append(np.array(frame, copy=True))
            return to_gray(frame)

        wrapper.func = tap


def record_episode(
    run_dir: Path,
    out: Path,
    start_index: int,
    weights: str = "target",
    track: str | None = None,
) -> Path:
    """Record one greedy episode of a run's final network in its simulated world: the camera's
    RGB frames as ``out/frames/000000.png``... (lossless) and ``out/expected.csv`` with the
    greedy action of each frame's state (``t, action, q0..q3``; the last row is the state the
    episode ended in, which the simulation does not act on).

    Driven as ``dqnrobot evaluate`` drives: :func:`dqnrobot.experiment.rollout.greedy_episode`
    from test start ``start_index``, its reset seeded by the start index.

    Args:
        run_dir: the run folder.
        out: the folder to write into.
        start_index: the test start (0..23 on the 8).
        weights: as in :func:`export_run`.
        track: another course than the run's, or None.

    Returns:
        ``out``.
    """
    run_dir, out = Path(run_dir), Path(out)
    record = _run_config(run_dir)
    config = record["config"]
    net = load_run_network(run_dir, weights)
    env = make_run_env(config, int(config.get("test_max_steps", 300)), track=track)
    tap = _FrameTap(env)
    rows: list[str] = []

    def hook(obs: np.ndarray, q: np.ndarray, info: dict[str, Any], env: Any) -> None:
        q32 = [repr(float(np.float32(v))) for v in q]
        rows.append(",".join([str(len(rows)), str(int(np.argmax(q))), *q32]))

    with single_thread():
        greedy_episode(env, lambda o: greedy_q(net, o), start_index, start_index, hook)
    env.close()
    frames = out / FRAMES_DIR
    frames.mkdir(parents=True, exist_ok=True)
    for old in frames.glob("*.png"):
        old.unlink()
    for t, frame in enumerate(tap.frames):
        # cv2 writes BGR; PNG is lossless, so the frame reads back bit for bit.
        if not cv2.imwrite(str(frames / f"{t:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
            raise DqnRobotError(f"cannot write {frames / f'{t:06d}.png'}")
    header = "t,action," + ",".join(layout.Q_COLUMNS)
    atomic_write_text(out / EXPECTED_CSV, "\n".join([header, *rows]) + "\n")
    return out
