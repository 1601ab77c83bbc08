"""An OpenCV camera (opencv-python-headless): ``/dev/video0``, ``0`` (a device index) or
``/path/clip.mp4`` (a video file: for tests and dry runs). A grabber thread reads frames
continuously so the newest frame is at hand when an observation is taken (latest wins; frames
are never queued). Frames are converted to RGB uint8 and resized to the policy's image size
(``cv2.INTER_AREA``); a video file loops. Chosen by name as ``opencv:DEVICE``
(:mod:`vote_ctrl.app.sources`).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from vote_ctrl.errors import VoteCtrlError

OPENCV = "opencv:"


class CameraError(VoteCtrlError):
    """A camera that cannot be opened or read."""


class OpenCVCamera:
    """One OpenCV capture with a grabber thread (see the module docstring).

    Args:
        device: ``/dev/videoN``, a device index or a video file.
        size: ``(height, width)`` of the images handed out; None: the camera's own (a remote
            policy resizes with padding to its server's size).
        name: for messages.
    """

    def __init__(self, device: str, size: tuple[int, int] | None, name: str) -> None:
        try:
            import cv2
        except ImportError:
            raise CameraError(
                f"camera {name!r} ({OPENCV}{device}) needs opencv-python-headless: "
                "pip install opencv-python-headless"
            ) from None
        self._cv2: Any = cv2
        self.name = name
        self.size = size
        self.label = f"{OPENCV}{device}"
        self._is_file = not device.isdigit() and not device.startswith("/dev/")
        self._cap = cv2.VideoCapture(int(device) if device.isdigit() else device)
        if not self._cap.isOpened():
            raise CameraError(f"camera {name!r}: cannot open {self.label}")
        ok, frame = self._cap.read()
        if not ok or frame is None:
            self._cap.release()
            raise CameraError(f"camera {name!r}: {self.label} opened but gave no frame")
        self._lock = threading.Lock()
        self._frame: npt.NDArray[np.uint8] = self._convert(frame)
        self._t = time.monotonic()
        self.frames = 1
        self.read_failures = 0
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._file_period = 1.0 / fps if self._is_file and fps > 0 else 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab, name=f"camera-{name}", daemon=True)
        self._thread.start()

    def _convert(self, frame: Any) -> npt.NDArray[np.uint8]:
        cv2 = self._cv2
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        if self.size is None:
            return np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = self.size
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(rgb, dtype=np.uint8)

    def _grab(self) -> None:
        while not self._stop.is_set():
            ok, frame = self._cap.read()
            if not ok or frame is None:
                if self._is_file:  # a clip loops
                    self._cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                self.read_failures += 1
                time.sleep(0.01)
                continue
            image = self._convert(frame)
            with self._lock:
                self._frame, self._t = image, time.monotonic()
                self.frames += 1
            if self._file_period:
                time.sleep(self._file_period)  # a clip plays at its own rate

    def latest(self) -> tuple[npt.NDArray[np.uint8], float]:
        """The newest image ``[H, W, 3]`` uint8 RGB and its age, s."""
        with self._lock:
            return self._frame, time.monotonic() - self._t

    def close(self) -> None:
        """Stop grabbing and release the device."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._cap.release()
