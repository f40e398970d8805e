"""The exported network (``policy.onnx``) and its description (``policy.json``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: The description's format this driver reads (``dqnrobot.export.FORMAT``, ``FORMAT_VERSION``).
FORMAT = "dqnrobot-policy"
FORMAT_VERSION = 1
JSON_NAME = "policy.json"


class PolicyError(Exception):
    """The exported policy cannot be used (a missing or foreign file)."""


@dataclass(frozen=True)
class Action:
    """One action of the exported action table.

    Attributes:
        index: its number, the Q-network's output it belongs to.
        name: "forward", "turn right", "turn left" or "backward".
        left_mps: the left wheel's ground speed (m/s) in the simulation.
        right_mps: the right wheel's.
        left: the left wheel's speed as a share of the table's fastest wheel (-1..1).
        right: the right wheel's.
    """

    index: int
    name: str
    left_mps: float
    right_mps: float
    left: float
    right: float


class Policy:
    """The Q-network of an export folder and what its JSON says.

    Args:
        path: the export folder (``dqnrobot export --out``) or its ``policy.json``.
        threads: onnxruntime's threads for one inference (one: a single 2 x 30 x 50 state is
            too little work to split).

    Raises:
        PolicyError: no policy.json or ONNX file there, or a description of another format.
    """

    def __init__(self, path: Path, threads: int = 1) -> None:
        import onnxruntime as ort

        path = Path(path)
        json_path = path / JSON_NAME if path.is_dir() else path
        try:
            self.description: dict[str, Any] = json.loads(json_path.read_text())
        except (OSError, ValueError) as e:
            raise PolicyError(f"cannot read the policy description {json_path}: {e}") from None
        d = self.description
        if d.get("format") != FORMAT or d.get("format_version") != FORMAT_VERSION:
            raise PolicyError(f"{json_path} is not a {FORMAT} v{FORMAT_VERSION} description")
        onnx_path = json_path.parent / d["network"]["file"]
        if not onnx_path.is_file():
            raise PolicyError(f"missing network file: {onnx_path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(
            str(onnx_path), sess_options=options, providers=["CPUExecutionProvider"]
        )
        self.input_name: str = d["network"]["input"]["name"]
        self.actions: list[Action] = [
            Action(a["index"], a["name"], a["left_mps"], a["right_mps"], a["left"], a["right"])
            for a in d["actions"]["table"]
        ]

    @property
    def duration(self) -> float:
        """Seconds one action's wheel speeds are held (the simulation's action duration)."""
        return float(self.description["actions"]["duration_s"])

    @property
    def max_wheel_speed(self) -> float:
        """The action table's fastest wheel (m/s): the speed of a wheel value of 1."""
        return float(self.description["actions"]["max_wheel_speed_mps"])

    @property
    def camera(self) -> dict[str, Any]:
        """The simulated camera's geometry (policy.json's ``camera``)."""
        return dict(self.description["camera"])

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the network's frames."""
        frame = self.description["preprocessing"]["frame"]
        return int(frame["width"]), int(frame["height"])

    @property
    def gray_weights(self) -> tuple[float, float, float]:
        """The R, G, B weights of the gray conversion."""
        w = self.description["preprocessing"]["gray"]["weights_rgb"]
        return float(w[0]), float(w[1]), float(w[2])

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """Q-values of one stacked state (2, 30, 50) -> (4,), or of a batch (N, 2, 30, 50) ->
        (N, 4).

        Args:
            states: uint8 gray frames, ``[..., 0, :, :]`` the previous, ``[..., -1, :, :]`` the
                newest.
        """
        batch = states[None] if states.ndim == 3 else states
        q = self.session.run(None, {self.input_name: np.ascontiguousarray(batch, np.uint8)})[0]
        return np.asarray(q[0] if states.ndim == 3 else q)

    def act(self, state: np.ndarray) -> tuple[int, np.ndarray]:
        """The greedy action of one stacked state and its Q-values (ties: the lowest action,
        as ``numpy.argmax`` and the simulation's rollout choose).

        Args:
            state: (2, 30, 50) uint8.
        """
        q = self.q_values(state)
        return int(np.argmax(q)), q
