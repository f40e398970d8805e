"""An MP4 of one greedy episode: the course with robot and trail, the camera view, the Q-values.

Each frame shows one state of the episode (the start and the state after every action, so an
episode of n actions gives n + 1 frames): on the left the env's top-down picture, on the right the
newest gray camera frame phi_t the network sees, enlarged, and below it Q(s, a) of the four
actions as bars, the greedy one highlighted. The episode starts from test start ``VIDEO_START``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np

from dqnrobot.actions import short_name
from dqnrobot.errors import DqnRobotError
from dqnrobot.layout import TARGET_PT, find_runs, track_stem

#: The test start pose the video's episode begins from (the same as fig9's FIXED_START).
VIDEO_START = 0
#: Frames per second of the MP4 (the env's render_fps).
FPS = 10
#: Height of every frame in pixels; the course picture is scaled to it.
FRAME_HEIGHT = 400
#: The 50x30 camera frame is enlarged by this factor (nearest neighbour: pixels stay visible).
CAMERA_SCALE = 6
_PANEL_W = 50 * CAMERA_SCALE + 20
_BG = (255, 255, 255)
_BAR = (150, 150, 150)
_BEST = (60, 160, 40)


def _q_panel(q: np.ndarray, width: int, height: int, qrange: float) -> np.ndarray:
    """Four vertical bars of Q(s, a) around a zero line, labelled (BGR)."""
    img = np.full((height, width, 3), _BG, np.uint8)
    top, bottom = 34, height - 34
    zero = (top + bottom) // 2
    scale = (bottom - top) / 2 / max(qrange, 1e-9)
    slot = width // 4
    best = int(np.argmax(q))
    cv2.line(img, (0, zero), (width, zero), (0, 0, 0), 1)
    cv2.putText(img, "Q(s, a)", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for a, value in enumerate(q):
        x0 = a * slot + 8
        y1 = int(round(zero - value * scale))
        cv2.rectangle(
            img,
            (x0, min(zero, y1)),
            (x0 + slot - 16, max(zero, y1)),
            _BEST if a == best else _BAR,
            -1,
        )
        label = short_name(a)
        cv2.putText(
            img,
            label,
            (x0 - 4, height - 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        # The value sits just beyond the bar's end: above a positive bar, below a negative one.
        y_text = y1 - 4 if value >= 0 else y1 + 12
        cv2.putText(
            img,
            f"{value:.1f}",
            (x0, int(np.clip(y_text, 10, height - 20))),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.38,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    return img


def compose_frame(
    course_rgb: np.ndarray, camera_gray: np.ndarray, q: np.ndarray, qrange: float, caption: str
) -> np.ndarray:
    """One video frame (BGR uint8, height FRAME_HEIGHT): course | camera over the Q bars.

    Args:
        course_rgb: the env's top-down picture (H, W, 3) RGB.
        camera_gray: the newest gray camera frame (30, 50).
        q: the four Q-values of this state.
        qrange: the largest |Q| of the episode, so the bars keep one scale across frames.
        caption: a line of text written under the camera view.
    """
    h, w = course_rgb.shape[:2]
    cw = int(round(w * FRAME_HEIGHT / h))
    course = cv2.resize(
        cv2.cvtColor(course_rgb, cv2.COLOR_RGB2BGR),
        (cw, FRAME_HEIGHT),
        interpolation=cv2.INTER_AREA,
    )
    panel = np.full((FRAME_HEIGHT, _PANEL_W, 3), _BG, np.uint8)
    cam = cv2.resize(
        camera_gray, (50 * CAMERA_SCALE, 30 * CAMERA_SCALE), interpolation=cv2.INTER_NEAREST
    )
    panel[10 : 10 + cam.shape[0], 10 : 10 + cam.shape[1]] = cv2.cvtColor(cam, cv2.COLOR_GRAY2BGR)
    y_text = 10 + cam.shape[0] + 18
    cv2.putText(
        panel, caption, (10, y_text), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA
    )
    bars_top = y_text + 8
    panel[bars_top:] = _q_panel(q, _PANEL_W, FRAME_HEIGHT - bars_top, qrange)
    frame = np.concatenate([course, panel], axis=1)
    if frame.shape[1] % 2:  # many MP4 players need even frame sizes
        frame = np.concatenate([frame, np.full((FRAME_HEIGHT, 1, 3), _BG, np.uint8)], axis=1)
    return frame


def write_video(
    method: str,
    seed: int = 0,
    track: str = "figure8",
    results: Path = Path("results"),
    out: Path | None = None,
) -> Path:
    """Write an MP4 (mp4v) of one greedy episode of a trained network.

    Args:
        method: the method's results-folder name (``method-d``).
        seed: which seed's final target network drives.
        track: a course name or course file path.
        results: the results directory.
        out: the MP4 path (default ``results/<method>/seed-<k>/video-<track>.mp4``).

    Returns:
        The path of the MP4.

    Raises:
        DqnRobotError: when the run has no target.pt or the video cannot be written.
    """
    from dqnrobot.experiment.envs import make_run_env
    from dqnrobot.experiment.evaluate import load_target_network, run_episode, single_thread

    results = Path(results)
    run = next((r for r in find_runs(results) if r.method == method and r.seed == seed), None)
    if run is None or not run.file(TARGET_PT).is_file():
        raise DqnRobotError(
            f"no trained run {results / method / f'seed-{seed}'}/{TARGET_PT}; "
            f"train first with `dqnrobot run {method} --seed {seed}`"
        )
    net = load_target_network(run.file(TARGET_PT))
    cap = int(run.config.get("test_max_steps", 300))
    env = make_run_env(run.config, cap, track=track, render_mode="rgb_array")
    states: list[tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]] = []

    def keep(obs: np.ndarray, q: np.ndarray, info: dict[str, Any], env: Any) -> None:
        # PNG-encoded: 300 raw course pictures would take ~150 MB; the bars need every Q first.
        ok, png = cv2.imencode(".png", env.render())
        states.append((png, np.asarray(obs)[-1].copy(), q, info))

    try:
        with single_thread():
            ep = run_episode(env, net, VIDEO_START, hook=keep)
    finally:
        env.close()
    out = Path(out) if out is not None else run.path / f"video-{track_stem(track)}.mp4"
    out.parent.mkdir(parents=True, exist_ok=True)
    qrange = max(float(np.max(np.abs([s[2] for s in states]))), 1e-6)
    total = 0.0
    frames = []
    for t, (png, cam, q, info) in enumerate(states):
        # the RGB array, as encoded (cast: imdecode gives None only for bytes it cannot read)
        course = cast(np.ndarray, cv2.imdecode(png, cv2.IMREAD_UNCHANGED))
        if t > 0:
            total = sum(r["reward"] for r in ep.rows[:t])
        hit = " COLLISION" if info.get("collided") else ""
        frames.append(compose_frame(course, cam, q, qrange, f"t={t} reward={total:.0f}{hit}"))
    h, w = frames[0].shape[:2]
    # Write next to the target and rename, so a half-written video never has the final name.
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    # ignore: OpenCV's stubs list VideoWriter.fourcc only; cv2.VideoWriter_fourcc is the same
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h))  # type: ignore[attr-defined]
    if not writer.isOpened():
        raise DqnRobotError(f"cannot write an MP4 to {out} (OpenCV VideoWriter, mp4v)")
    try:
        for f in frames:
            writer.write(f)
    finally:
        writer.release()
    tmp.replace(out)
    return out
