"""Where the images come from: a USB camera (OpenCV), the Pi's camera (picamera2) or recorded
frames (a folder of images or a lossless video), every one as RGB uint8 arrays."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

#: Image files a folder of recorded frames may hold, read in the order of their names.
FRAME_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".ppm")


class CameraError(Exception):
    """A camera or a recording that cannot be opened or read."""


class FrameSource(Protocol):
    """Gives one RGB image per call."""

    def read(self) -> np.ndarray | None:
        """The next image, (H, W, 3) uint8 in R, G, B order; None when a recording has ended."""
        ...

    def close(self) -> None:
        """Release the camera or the file."""
        ...


class RecordedFrames:
    """Recorded input for tests and dry runs: a folder of frames (PNG and other lossless
    formats, in the order of their names) or a video file (use a lossless codec, e.g. FFV1, so
    the frames are the recorded ones bit for bit).

    Args:
        path: the folder or the video file.

    Raises:
        CameraError: no frames there, or a video OpenCV cannot open.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._video: Any = None
        self._files: Iterator[Path] = iter(())
        if self.path.is_dir():
            files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
            if not files:
                raise CameraError(f"no frames ({', '.join(FRAME_SUFFIXES)}) in {self.path}")
            self._files = iter(files)
        else:
            self._video = cv2.VideoCapture(str(self.path))
            if not self._video.isOpened():
                raise CameraError(f"cannot open the video {self.path}")

    def read(self) -> np.ndarray | None:
        """The next recorded frame, or None after the last."""
        if self._video is not None:
            ok, bgr = self._video.read()
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if ok else None
        path = next(self._files, None)
        if path is None:
            return None
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CameraError(f"cannot read the frame {path}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        """Release the video file (nothing to do for a folder)."""
        if self._video is not None:
            self._video.release()


class OpenCVCamera:
    """A USB web camera (or any device or stream OpenCV's ``VideoCapture`` opens).

    Args:
        device: the camera's index (0: the first) or a device path / stream URL.
        width: the capture width asked for, or None (the camera's default).
        height: the capture height asked for, or None.
        stale: frames dropped before each read. A camera keeps a few frames queued; the one read
            must be taken now, after the last action, not one from before it.

    Raises:
        CameraError: the camera cannot be opened.
    """

    def __init__(
        self,
        device: int | str = 0,
        width: int | None = None,
        height: int | None = None,
        stale: int = 2,
    ) -> None:
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise CameraError(f"cannot open the camera {device!r}")
        if width is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self.stale = stale

    def read(self) -> np.ndarray | None:
        """A frame taken now.

        Raises:
            CameraError: the camera gave no frame.
        """
        for _ in range(self.stale):
            self._cap.grab()
        ok, bgr = self._cap.read()
        if not ok:
            raise CameraError("the camera gave no frame")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        """Release the camera."""
        self._cap.release()


class PiCamera:
    """The Raspberry Pi's camera through picamera2 (``apt install python3-picamera2``).

    Args:
        width: the capture width.
        height: the capture height.

    Raises:
        CameraError: picamera2 is not installed.
    """

    def __init__(self, width: int = 640, height: int = 480) -> None:
        try:
            from picamera2 import Picamera2
        except ImportError:
            raise CameraError(
                "picamera2 is not installed (apt install python3-picamera2, and a venv made "
                "with --system-site-packages)"
            ) from None
        self._cam = Picamera2()
        # "RGB888" is, in picamera2's naming, 8 bits a channel in B, G, R order in memory.
        config = self._cam.create_preview_configuration(
            main={"size": (width, height), "format": "RGB888"}
        )
        self._cam.configure(config)
        self._cam.start()

    def read(self) -> np.ndarray | None:
        """A frame taken now."""
        bgr = self._cam.capture_array("main")
        return cv2.cvtColor(np.asarray(bgr), cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        """Stop the camera."""
        self._cam.stop()
        self._cam.close()


def open_source(spec: str, width: int | None = None, height: int | None = None) -> FrameSource:
    """A frame source from its command-line form.

    Args:
        spec: ``usb`` or ``usb:N`` (the N-th USB camera), ``pi`` (picamera2), or the path of a
            folder of frames or a video file.
        width: the capture width of a camera, or None.
        height: the capture height of a camera, or None.

    Raises:
        CameraError: the source cannot be opened.
    """
    if spec == "pi":
        return PiCamera(width or 640, height or 480)
    if spec == "usb" or spec.startswith("usb:"):
        index = spec.partition(":")[2] or "0"
        device: int | str = int(index) if index.isdigit() else index
        return OpenCVCamera(device, width, height)
    path = Path(spec)
    if not path.exists():
        raise CameraError(f"no such camera or recording: {spec!r} (usb, usb:N, pi or a path)")
    return RecordedFrames(path)
