"""Where the actions go: the wheels (gpiozero) or a dry run that logs them."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Protocol, TextIO

from dqnrobot_drive.policy import Action


class MotorError(Exception):
    """The motors cannot do what the action table asks (a wheel faster than full speed)."""


class Motors(Protocol):
    """Drives the two wheels."""

    def drive(self, action: Action) -> None:
        """Set both wheels to ``action``'s speeds; they keep them until the next call."""
        ...

    def stop(self) -> None:
        """Stop both wheels at once."""
        ...

    def close(self) -> None:
        """Stop and release the motors."""
        ...


def wheel_values(action: Action, max_speed: float) -> tuple[float, float]:
    """The (left, right) motor values (-1..1, the share of full speed) of ``action``.

    Args:
        action: the action.
        max_speed: the ground speed (m/s) of a wheel at value 1 (full PWM duty), measured on
            the robot; the action table's fastest wheel when it is not known.

    Raises:
        MotorError: the action asks more than full speed of a wheel.
    """
    left, right = action.left_mps / max_speed, action.right_mps / max_speed
    if max(abs(left), abs(right)) > 1 + 1e-9:
        raise MotorError(
            f"{action.name} needs {max(abs(action.left_mps), abs(action.right_mps)):.3f} m/s of "
            f"a wheel, more than its full speed {max_speed:.3f} m/s"
        )
    return max(-1.0, min(1.0, left)), max(-1.0, min(1.0, right))


@dataclass
class DryRun:
    """Logs each action instead of driving (a dry run, the tests).

    Attributes:
        max_speed: as in :func:`wheel_values`.
        out: where each action's line goes (None: nowhere).
        log: every (action index, left value, right value) driven, and (-1, 0, 0) for a stop.
    """

    max_speed: float
    out: TextIO | None = field(default_factory=lambda: sys.stdout)
    log: list[tuple[int, float, float]] = field(default_factory=list)

    def drive(self, action: Action) -> None:
        """Log ``action`` with its motor values."""
        left, right = wheel_values(action, self.max_speed)
        self.log.append((action.index, left, right))
        if self.out is not None:
            print(
                f"step {len(self.log) - 1}: {action.index} {action.name:<10} "
                f"left {left:+.3f} right {right:+.3f}",
                file=self.out,
                flush=True,
            )

    def stop(self) -> None:
        """Log the stop."""
        self.log.append((-1, 0.0, 0.0))

    def close(self) -> None:
        """Nothing to release."""


class GpioMotors:
    """The two wheels through gpiozero's ``Robot``: each a ``Motor`` (a forward and a backward
    pin, an H-bridge such as the L298N or DRV8833) or a ``PhaseEnableMotor`` (a phase/direction
    and an enable/PWM pin, such as the DRV8835; gpiozero's ``PhaseEnableRobot``).

    Args:
        left: the left motor's pins (forward, backward) or (phase, enable).
        right: the right motor's pins.
        max_speed: as in :func:`wheel_values`.
        phase_enable: the motors take phase/enable pins (``PhaseEnableMotor``).
        pin_factory: gpiozero's pin factory (None: its default, the Pi's pins; the tests give a
            ``MockFactory``).
    """

    def __init__(
        self,
        left: tuple[Any, Any],
        right: tuple[Any, Any],
        max_speed: float,
        phase_enable: bool = False,
        pin_factory: Any = None,
    ) -> None:
        from gpiozero import Motor, PhaseEnableMotor, Robot

        kind = PhaseEnableMotor if phase_enable else Motor
        self.robot = Robot(
            kind(*left, pin_factory=pin_factory),
            kind(*right, pin_factory=pin_factory),
            pin_factory=pin_factory,
        )
        self.max_speed = max_speed

    def drive(self, action: Action) -> None:
        """Set both wheels to ``action``'s speeds (PWM duty = the share of full speed)."""
        self.robot.value = wheel_values(action, self.max_speed)

    def stop(self) -> None:
        """Both wheels off."""
        self.robot.stop()

    def close(self) -> None:
        """Stop, then release the pins."""
        self.robot.stop()
        self.robot.close()
