"""``dqnrobot-drive``: drive the robot (or a dry run) with an exported network.

Examples::

    dqnrobot-drive export/ --source frames/                 # dry run on recorded frames
    dqnrobot-drive export/ --source usb:0 --camera-hfov 60  # a USB camera, motors logged only
    dqnrobot-drive export/ --source pi --motors gpio --left 17,18 --right 22,23
    dqnrobot-drive export/ --source frames/ --bench         # the loop's latency per step
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from dqnrobot_drive.cameras import CameraError, open_source
from dqnrobot_drive.drive import Step, preprocessor_for, run
from dqnrobot_drive.motors import DryRun, GpioMotors, MotorError, Motors
from dqnrobot_drive.policy import Policy, PolicyError
from dqnrobot_drive.preprocess import PreprocessError


def _pins(text: str) -> tuple[str, str]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise argparse.ArgumentTypeError(
            f"two pins, as FORWARD,BACKWARD (or PHASE,ENABLE): {text!r}"
        )
    return parts[0], parts[1]


def parser() -> argparse.ArgumentParser:
    """The command's arguments."""
    p = argparse.ArgumentParser(
        prog="dqnrobot-drive",
        description="Drive a two-wheeled robot with a network exported by `dqnrobot export`.",
    )
    p.add_argument("policy", type=Path, help="the export folder (or its policy.json)")
    p.add_argument(
        "--source",
        required=True,
        help="usb, usb:N (a USB camera), pi (picamera2), or a folder of frames / a video file",
    )
    p.add_argument("--width", type=int, help="capture width asked of a camera")
    p.add_argument("--height", type=int, help="capture height asked of a camera")
    p.add_argument(
        "--camera-hfov",
        type=float,
        help="the camera's horizontal field of view (degrees); default: the simulated camera's",
    )
    p.add_argument(
        "--tilted",
        action="store_true",
        help="the camera is tilted down by policy.json's camera.tilt_deg (not level)",
    )
    p.add_argument("--motors", choices=("dry", "gpio"), default="dry", help="default: dry")
    p.add_argument("--left", type=_pins, help="left motor pins FORWARD,BACKWARD (gpio)")
    p.add_argument("--right", type=_pins, help="right motor pins FORWARD,BACKWARD (gpio)")
    p.add_argument(
        "--phase-enable",
        action="store_true",
        help="the motor driver takes PHASE,ENABLE pins (gpiozero's PhaseEnableMotor)",
    )
    p.add_argument(
        "--max-speed",
        type=float,
        help="a wheel's ground speed at full power (m/s), measured; default: the table's fastest",
    )
    p.add_argument("--steps", type=int, help="stop after this many actions")
    p.add_argument(
        "--no-pace",
        action="store_true",
        help="do not hold each action for its duration (recorded input: as fast as it goes)",
    )
    p.add_argument("--bench", action="store_true", help="print the loop's latency per step")
    return p


def _motors(args: argparse.Namespace, policy: Policy) -> Motors:
    max_speed = args.max_speed or policy.max_wheel_speed
    if args.motors == "dry":
        return DryRun(max_speed)
    if args.left is None or args.right is None:
        raise MotorError("--motors gpio needs --left and --right pins")
    return GpioMotors(args.left, args.right, max_speed, phase_enable=args.phase_enable)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns its exit status (2: bad input, 130: Ctrl-C).

    Args:
        argv: the arguments (default: the command line's).
    """
    args = parser().parse_args(argv)
    try:
        if args.bench:
            from dqnrobot_drive.bench import latency

            print(json.dumps(latency(args.policy, Path(args.source)), indent=2))
            return 0
        policy = Policy(args.policy)
        axis_row = policy.frame_size[1] / 2 if args.tilted else None
        preprocess = preprocessor_for(policy, args.camera_hfov, axis_row)
        source = open_source(args.source, args.width, args.height)
        try:
            motors = _motors(args, policy)
            try:

                def say(step: Step) -> None:
                    q = " ".join(f"{v:.2f}" for v in step.q)
                    print(f"  q {q}  ({step.seconds * 1e3:.1f} ms)", flush=True)

                taken = run(
                    source,
                    policy,
                    motors,
                    preprocess,
                    steps=args.steps,
                    pace=not args.no_pace,
                    on_step=say if args.motors == "dry" else None,
                )
            finally:
                motors.close()
        finally:
            source.close()
    except (PolicyError, CameraError, MotorError, PreprocessError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: motors stopped", file=sys.stderr)
        return 130
    print(f"{len(taken)} actions", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
