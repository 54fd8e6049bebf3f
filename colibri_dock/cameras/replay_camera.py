"""Replay a recorded video file or a folder of images as a camera."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from colibri_core.dataset import read_rgb
from colibri_dock.cameras.base import Camera, CameraError, Frame

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


class ReplayCamera(Camera):
    """Frames from a video file or an image folder (sorted by name).

    ``fps``: frame rate used for timestamps (video: the file's rate when ``None``; folder: 30).
    ``realtime``: sleep so that frames come at ``fps`` (for rig dry runs); otherwise as fast
    as read. ``loop``: start again at the end instead of raising ``EOFError``.
    """

    def __init__(self, path: str | Path, fps: float | None = None, realtime: bool = False,
                 loop: bool = False) -> None:
        import cv2

        self.path = Path(path)
        self.realtime = realtime
        self.loop = loop
        self._index = 0
        self._t0 = time.monotonic()
        self._cap = None
        self._files: list[Path] = []
        if self.path.is_dir():
            self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise CameraError(f"replay {self.path}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
            self.fps = float(fps or 30.0)
            first = self._load(self._files[0])
            self.height, self.width = first.shape[:2]
        elif self.path.is_file():
            self._cap = cv2.VideoCapture(str(self.path))
            if not self._cap.isOpened():
                raise CameraError(f"replay {self.path}: cannot open as a video")
            self.fps = float(fps or self._cap.get(cv2.CAP_PROP_FPS) or 30.0)
            self.width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            self.height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        else:
            raise CameraError(f"replay {self.path}: no such file or folder")

    def __len__(self) -> int:
        if self._files:
            return len(self._files)
        import cv2

        return int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)) if self._cap is not None else 0

    @staticmethod
    def _load(path: Path) -> np.ndarray:
        return read_rgb(path, CameraError, "replay image")

    def read(self) -> Frame:
        import cv2

        if self._files:
            if self._index >= len(self._files) * (1 if not self.loop else 10**12):
                raise EOFError(str(self.path))
            rgb = self._load(self._files[self._index % len(self._files)])
        else:
            if self._cap is None:
                raise CameraError(f"replay {self.path}: closed")
            ok, bgr = self._cap.read()
            if not ok and self.loop:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, bgr = self._cap.read()
            if not ok:
                raise EOFError(str(self.path))
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        t = self._index / self.fps
        if self.realtime:
            delay = self._t0 + t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return self._emit(rgb, t)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
