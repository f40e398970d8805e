"""``dqnrobot export``: a run's final network as ONNX, equal to PyTorch's on the network's own
episodes, for a published bf16 network and a float32 one; the JSON beside it says what the
simulation does around the network."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from helpers import run_in_process
from protocols import ONE_TEST_NO_PROBE, as_sets
from typer.testing import CliRunner

from dqnrobot.cli import app
from dqnrobot.env import make_env
from dqnrobot.errors import DqnRobotError
from dqnrobot.experiment.evaluate import single_thread
from dqnrobot.experiment.record import read_config_record
from dqnrobot.export import (
    JSON_NAME,
    ONNX_NAME,
    OPSET,
    export_run,
    load_run_network,
    sample_observations,
)
from dqnrobot.world.camera import GRAY_WEIGHTS
from dqnrobot.world.physics import RobotSpec

#: A published run of the paper's protocol: its target.pt holds bfloat16 values.
PUBLISHED = Path(__file__).parent.parent / "results" / "paper" / "method-d" / "seed-0"
#: States from the network's own episodes each check drives through both runtimes.
STATES = 1000


def onnx_q(folder: Path, states: np.ndarray) -> np.ndarray:
    """The exported model's Q-values of ``states`` in onnxruntime."""
    session = ort.InferenceSession(str(folder / ONNX_NAME), providers=["CPUExecutionProvider"])
    return session.run(None, {"obs": states})[0]


def torch_q(net: torch.nn.Module, states: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return net(torch.from_numpy(states)).numpy()


def check_equal_on_episodes(run_dir: Path, out: Path, weights: str) -> float:
    """Compare the export in ``out`` with PyTorch on STATES states of the network's episodes.

    Returns:
        the largest |dQ|.
    """
    net = load_run_network(run_dir, weights)
    config = read_config_record(run_dir)["config"]
    with single_thread():
        states = sample_observations(config, net, STATES)
        theirs = torch_q(net, states)
    assert states.shape == (STATES, 2, 30, 50) and states.dtype == np.uint8
    assert len({s.tobytes() for s in states}) > STATES // 4  # real states, not one repeated
    ours = onnx_q(out, states)
    assert ours.dtype == np.float32 and ours.shape == (STATES, 4)
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-3)
    assert np.array_equal(ours.argmax(axis=1), theirs.argmax(axis=1))
    # One state at a time (the robot's case) gives the batch's numbers.
    np.testing.assert_allclose(onnx_q(out, states[:1]), ours[:1], rtol=1e-6, atol=1e-4)
    return float(np.abs(ours - theirs).max())


@pytest.fixture(scope="module")
def published_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``dqnrobot export`` of the published network."""
    out = tmp_path_factory.mktemp("export")
    results = str(PUBLISHED.parent.parent)
    r = CliRunner().invoke(
        app, ["export", "method-d", "--seed", "0", "--results", results, "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert r.output.splitlines() == [f"wrote {out / ONNX_NAME}", f"wrote {out / JSON_NAME}"]
    return out


def test_a_published_bf16_network_exports_to_the_same_q_values(published_export: Path) -> None:
    assert read_config_record(PUBLISHED)["config"]["precision"] == "bf16"
    state = torch.load(PUBLISHED / "target.pt", weights_only=True)
    assert {v.dtype for v in state.values()} == {torch.bfloat16}
    assert check_equal_on_episodes(PUBLISHED, published_export, "target") < 1e-3

    model = onnx.load(str(published_export / ONNX_NAME))
    onnx.checker.check_model(model)
    assert OPSET >= 14 and {o.version for o in model.opset_import if o.domain == ""} == {OPSET}
    (inp,), (outp,) = model.graph.input, model.graph.output
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.UINT8
    dims = [d.dim_value or d.dim_param for d in inp.type.tensor_type.shape.dim]
    assert dims == ["batch", 2, 30, 50]
    assert [d.dim_value or d.dim_param for d in outp.type.tensor_type.shape.dim] == ["batch", 4]


def test_a_float32_network_exports_to_the_same_q_values(tmp_path: Path) -> None:
    """model.pt's float32 target network of a run trained here (published target.pt files are
    all bfloat16, the reference fp32-fast runs publish no network)."""
    sets = as_sets([*ONE_TEST_NO_PROBE, "precision=fp32"])
    r = run_in_process(tmp_path / "results", "method-d", "--seed", "0", sets=sets)
    assert r.exit_code == 0, r.stderr
    run_dir = tmp_path / "results" / "method-d" / "seed-0"
    weights = torch.load(run_dir / "model.pt", weights_only=True)["target"]
    w = weights["head.0.weight"]
    assert w.dtype == torch.float32 and not torch.equal(w, w.bfloat16().float())  # not bf16
    export_run(run_dir, tmp_path / "export", "model", check_states=32)
    assert check_equal_on_episodes(run_dir, tmp_path / "export", "model") < 1e-3


def test_the_json_says_what_the_simulation_does(published_export: Path) -> None:
    d = json.loads((published_export / JSON_NAME).read_text())
    assert d["format"] == "dqnrobot-policy" and d["network"]["file"] == ONNX_NAME
    assert d["source"] == {
        "method": "method-d",
        "seed": 0,
        "version": read_config_record(PUBLISHED)["version"],
        "config_digest": read_config_record(PUBLISHED)["digest"],
        "precision": "bf16",
    }
    pre = d["preprocessing"]
    assert pre["frame"] == {"width": 50, "height": 30, "channels": "RGB"}
    assert tuple(pre["gray"]["weights_rgb"]) == GRAY_WEIGHTS
    assert pre["stack"]["frames"] == 2
    # The run's camera: the Webots preset (config.json), level, 45 degrees across.
    cam = d["camera"]
    assert (cam["preset"], cam["mount"], cam["hfov_deg"], cam["horizon_row"]) == (
        "webots",
        "body",
        45.0,
        15.0,
    )
    assert (cam["height_m"], cam["forward_m"], cam["tilt_deg"]) == (0.145, -0.06, 0.0)
    assert cam["focal_px"] == pytest.approx(25 / math.tan(math.radians(22.5)))
    assert cam["degrees_below_horizon"] == pytest.approx(math.degrees(math.atan(15 / 60.355)), 1e-4)
    # The action table: the physics' wheel speeds, as shares of the fastest wheel.
    spec = RobotSpec()
    acts = d["actions"]
    assert acts["duration_s"] == spec.action_duration == 0.5
    table = acts["table"]
    assert [a["name"] for a in table] == ["forward", "turn right", "turn left", "backward"]
    for a in table:
        assert (a["left_mps"], a["right_mps"]) == spec.wheel_speeds(a["index"])
        assert a["left"] == a["left_mps"] / acts["max_wheel_speed_mps"]
    assert max(max(abs(a["left"]), abs(a["right"])) for a in table) == 1.0
    assert (table[0]["left"], table[0]["right"]) == pytest.approx((0.5805, 0.5805), abs=1e-4)
    right = table[1]
    assert right["left"] == 1.0 and right["right"] == pytest.approx(0.6255, abs=1e-4)
    # The gray conversion it names is the env's: RGB frames through it are the env's states.
    env = make_env(max_steps=5)
    gray = env.env  # FrameStackObservation -> GrayscaleObservation
    rgb = np.random.default_rng(0).integers(0, 256, (30, 50, 3), dtype=np.uint8)
    weights = np.array(pre["gray"]["weights_rgb"])
    assert np.array_equal(gray.observation(rgb), np.sum(rgb * weights, axis=-1).astype(np.uint8))
    env.close()


def test_an_unfinished_run_or_a_missing_network_is_one_error_line(tmp_path: Path) -> None:
    with pytest.raises(DqnRobotError, match="no run in"):
        export_run(tmp_path, tmp_path / "out")
    r = CliRunner().invoke(app, ["export", "method-z", "--results", str(tmp_path)])
    assert r.exit_code == 2
    assert r.stderr.startswith("error: no run in") and len(r.stderr.splitlines()) == 1
    with pytest.raises(DqnRobotError, match="weights must be one of target, model"):
        load_run_network(PUBLISHED, "online")
    with pytest.raises(DqnRobotError, match="model.pt"):
        load_run_network(PUBLISHED, "model")  # never published
