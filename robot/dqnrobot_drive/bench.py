"""The driver's latency per step on this machine: recorded frames through the whole loop
(preprocessing, inference, a dry-run wheel command), not paced."""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from dqnrobot_drive.cameras import RecordedFrames
from dqnrobot_drive.drive import preprocessor_for, run
from dqnrobot_drive.motors import DryRun
from dqnrobot_drive.policy import Policy


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def latency(policy_path: Path, frames: Path, repeats: int = 5, warmup: int = 20) -> dict[str, Any]:
    """Seconds per step of the driving loop over recorded frames.

    Each repeat reads the recording afresh (its PNG decoding counts, as a camera's capture would)
    and times every step from asking for the image to the wheel command.

    Args:
        policy_path: the export folder or its policy.json.
        frames: a folder of frames or a video file.
        repeats: passes over the recording.
        warmup: steps timed but left out (the first inferences allocate).

    Returns:
        ``cpu``, ``steps``, ``mean_ms``, ``median_ms``, ``p95_ms``, ``max_ms`` of the loop's
        steps, ``inference_ms`` (the network alone, median) and ``preprocess_640x480_ms`` (a
        640 x 480 camera image cropped, shrunk, turned gray and stacked, median).
    """
    policy = Policy(policy_path)
    seconds: list[float] = []
    for _ in range(repeats):
        source = RecordedFrames(frames)
        pre = preprocessor_for(policy)
        steps = run(source, policy, DryRun(policy.max_wheel_speed, out=None), pre, pace=False)
        source.close()
        seconds += [s.seconds for s in steps]
    timed = np.array(seconds[warmup:] if len(seconds) > warmup else seconds) * 1e3
    width, height = policy.frame_size
    state = np.zeros((2, height, width), np.uint8)
    inference = []
    for _ in range(max(100, len(timed))):
        t0 = time.perf_counter()
        policy.q_values(state)
        inference.append(time.perf_counter() - t0)
    # A camera's image is larger than a recorded frame: its crop and shrink, timed apart.
    camera_image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    pre = preprocessor_for(policy)
    shrink = []
    for _ in range(100):
        t0 = time.perf_counter()
        pre(camera_image)
        shrink.append(time.perf_counter() - t0)
    return {
        "cpu": cpu_name(),
        "steps": int(timed.size),
        "mean_ms": float(timed.mean()),
        "median_ms": float(np.median(timed)),
        "p95_ms": float(np.percentile(timed, 95)),
        "max_ms": float(timed.max()),
        "inference_ms": float(np.median(inference) * 1e3),
        "preprocess_640x480_ms": float(np.median(shrink) * 1e3),
    }
