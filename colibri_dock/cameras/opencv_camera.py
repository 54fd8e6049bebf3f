"""A live camera through OpenCV ``VideoCapture`` (device index, device path, URL or pipeline)."""

from __future__ import annotations

import time

from colibri_dock.cameras.base import Camera, CameraError, Frame


class OpenCVCamera(Camera):
    """OpenCV capture; requests ``width x height`` (default 1280x720) and reports what the
    device actually delivers in ``self.width`` / ``self.height`` after the first frame.

    ``source``: an int device index (``0``), a device path (``/dev/video2``), a video URL or
    a GStreamer pipeline string. Timestamps are ``time.monotonic()`` at grab.
    """

    def __init__(self, source: int | str = 0, width: int = 1280, height: int = 720,
                 fps: float | None = None, buffer_size: int = 1) -> None:
        import cv2

        self.source = source
        self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            raise CameraError(f"camera {source!r}: cannot open (is the device index / path right?)")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        if fps:
            self._cap.set(cv2.CAP_PROP_FPS, float(fps))
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, int(buffer_size))  # newest frame, low latency
        self.requested_size = (int(width), int(height))
        self.width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)) or int(width)
        self.height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) or int(height)
        self._index = 0

    def read(self) -> Frame:
        import cv2

        if self._cap is None:
            raise CameraError(f"camera {self.source!r}: closed")
        ok, bgr = self._cap.read()
        t = time.monotonic()
        if not ok or bgr is None:
            raise CameraError(f"camera {self.source!r}: no frame (disconnected?)")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB if bgr.ndim == 2 else cv2.COLOR_BGR2RGB)
        self.height, self.width = rgb.shape[:2]
        return self._emit(rgb, t)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
