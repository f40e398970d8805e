"""A camera image -> the network's state: the simulated camera's field of view cut out, shrunk to
50 x 30, turned gray as in training, the newest two frames stacked.

The field of view. The simulated camera is a level pinhole camera: ``hfov_deg`` across its 50
columns, its horizon (the optical axis) at row ``horizon_row`` of 30 (policy.json's
``camera``). A real camera, taken as a pinhole with its optical axis at the image's centre and
square pixels, sees the same rays in a window of its image: ``2 F tan(hfov / 2)`` pixels wide,
``F`` its focal length in pixels (``(W / 2) / tan(camera_hfov / 2)``), 30/50 of that high, its
row ``horizon_row`` on the optical axis when the camera is level like the simulated one
(``axis_row``: the frame's row the real optical axis meets). Cutting out that window and
shrinking it keeps every pixel's direction: a wall or the center line appears at the same row
and column as in the simulation, at any camera resolution. Without the camera's field of view
the image's width is taken to span the simulated camera's.

Shrinking with OpenCV's ``INTER_AREA``: each frame pixel becomes the mean of the camera pixels
under its footprint, which is how the simulated camera makes its pixels (it renders at 2 x 2
sub-samples and area-averages them down, dqnrobot/world/camera.py), so the thin center line far
ahead shows as a lighter pixel in both rather than flickering in and out as it would with
nearest or bilinear sampling.

An image that already has the frame's size (a recorded simulated frame) is taken as it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


class PreprocessError(Exception):
    """The camera cannot give the simulated camera's view (too narrow a lens for the preset)."""


def to_gray(rgb: np.ndarray, weights: tuple[float, float, float]) -> np.ndarray:
    """An RGB frame as the training saw it in gray: gymnasium's ``GrayscaleObservation``, the
    same expression, so the same rounding (the float64 weighted sum truncated to uint8).

    Args:
        rgb: (H, W, 3) uint8, channels in R, G, B order.
        weights: the R, G, B weights (policy.json's ``preprocessing.gray.weights_rgb``).
    """
    return np.sum(np.multiply(rgb, np.array(weights)), axis=-1).astype(np.uint8)


@dataclass(frozen=True)
class Window:
    """The part of a camera image that the simulated camera sees: columns ``x .. x + w``, rows
    ``y .. y + h`` (pixels)."""

    x: int
    y: int
    w: int
    h: int


def crop_window(
    width: int,
    height: int,
    hfov_deg: float,
    horizon_row: float,
    frame_size: tuple[int, int] = (50, 30),
    camera_hfov_deg: float | None = None,
    axis_row: float | None = None,
) -> Window:
    """The window of a ``width`` x ``height`` camera image that sees what the simulated camera
    sees (see the module's docstring).

    Args:
        width: the camera image's width (pixels).
        height: its height.
        hfov_deg: the simulated camera's horizontal field of view (policy.json).
        horizon_row: the simulated camera's horizon row (policy.json).
        frame_size: the network's (width, height).
        camera_hfov_deg: the real camera's horizontal field of view; None: its image's width spans
            ``hfov_deg``.
        axis_row: the frame row on the real camera's optical axis: ``horizon_row`` (the default)
            for a level camera; ``frame height / 2`` for one tilted down by the preset's
            ``tilt_deg`` (the frame's centre on its axis, with the tilt's converging verticals).

    Raises:
        PreprocessError: the window does not fit in the image (a lens too narrow for the
            preset, or a camera that must be tilted).
    """
    fw, fh = frame_size
    cam_hfov = hfov_deg if camera_hfov_deg is None else camera_hfov_deg
    focal = (width / 2) / math.tan(math.radians(cam_hfov) / 2)
    w = 2 * focal * math.tan(math.radians(hfov_deg) / 2)
    scale = w / fw  # camera pixels per frame pixel
    h = fh * scale
    row = horizon_row if axis_row is None else axis_row
    x0, y0 = width / 2 - w / 2, height / 2 - row * scale
    # Half a pixel of slack: the window's edges are rounded to whole pixels below.
    if x0 < -0.5 or y0 < -0.5 or x0 + w > width + 0.5 or y0 + h > height + 0.5:
        raise PreprocessError(
            f"a {width}x{height} image with a {cam_hfov:g} degree field of view does not hold the "
            f"simulated camera's view ({hfov_deg:g} degrees across, its horizon at row "
            f"{horizon_row:g} of {fh}): it needs {w:.0f}x{h:.0f} pixels from row {y0:.0f}; use a "
            f"wider lens, or tilt the camera down and say so (axis_row)"
        )
    x, y = max(0, round(x0)), max(0, round(y0))
    return Window(x, y, min(width - x, round(w)), min(height - y, round(h)))


class FrameStack:
    """The newest two gray frames as the network's state, ``[0]`` the previous, ``[-1]`` the
    newest; the first frame counts twice (gymnasium's ``FrameStackObservation`` at reset)."""

    def __init__(self) -> None:
        self._state: np.ndarray | None = None

    def push(self, gray: np.ndarray) -> np.ndarray:
        """Add the newest frame; returns the (2, H, W) uint8 state.

        Args:
            gray: (H, W) uint8.
        """
        if self._state is None:
            self._state = np.stack([gray, gray])
        else:
            self._state = np.stack([self._state[-1], gray])
        return self._state

    def reset(self) -> None:
        """Forget the frames: the next one starts a new state."""
        self._state = None


class Preprocessor:
    """Camera images -> the network's states, one call per image.

    Args:
        hfov_deg: the simulated camera's horizontal field of view (policy.json ``camera``).
        horizon_row: its horizon row.
        gray_weights: the R, G, B weights of the gray conversion.
        frame_size: the network's (width, height).
        camera_hfov_deg: the real camera's horizontal field of view, or None (see
            :func:`crop_window`).
        axis_row: the frame row on the real camera's optical axis, or None (a level camera).
    """

    def __init__(
        self,
        hfov_deg: float,
        horizon_row: float,
        gray_weights: tuple[float, float, float],
        frame_size: tuple[int, int] = (50, 30),
        camera_hfov_deg: float | None = None,
        axis_row: float | None = None,
    ) -> None:
        self.hfov_deg, self.horizon_row = hfov_deg, horizon_row
        self.gray_weights = gray_weights
        self.frame_size = frame_size
        self.camera_hfov_deg, self.axis_row = camera_hfov_deg, axis_row
        self.stack = FrameStack()
        self._windows: dict[tuple[int, int], Window] = {}

    def frame(self, rgb: np.ndarray) -> np.ndarray:
        """One camera image -> the (H, W, 3) RGB frame the simulated camera would have given.

        Args:
            rgb: (height, width, 3) uint8, R, G, B order.
        """
        height, width = rgb.shape[:2]
        if (width, height) == self.frame_size:
            return rgb
        if (width, height) not in self._windows:
            self._windows[(width, height)] = crop_window(
                width,
                height,
                self.hfov_deg,
                self.horizon_row,
                self.frame_size,
                self.camera_hfov_deg,
                self.axis_row,
            )
        win = self._windows[(width, height)]
        crop = rgb[win.y : win.y + win.h, win.x : win.x + win.w]
        return cv2.resize(crop, self.frame_size, interpolation=cv2.INTER_AREA)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """One camera image -> the network's next (2, H, W) uint8 state.

        Args:
            rgb: (height, width, 3) uint8, R, G, B order.
        """
        return self.stack.push(to_gray(self.frame(rgb), self.gray_weights))
