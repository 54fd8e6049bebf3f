"""The ``Camera`` interface: ``read() -> Frame`` and ``close()``.

Frames are RGB ``uint8`` arrays ``H x W x 3`` (OpenCV captures are converted from BGR), with
a timestamp in seconds (the camera's clock: monotonic wall time for live cameras, the
simulation clock for rendered ones, the video time for replays) and a running index.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


class CameraError(RuntimeError):
    """A camera could not be opened or a frame could not be read."""


@dataclass
class Frame:
    rgb: np.ndarray  # H x W x 3 uint8, RGB
    timestamp: float  # s
    index: int

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


class Camera(ABC):
    """A source of RGB frames. Use as a context manager or call :meth:`close`."""

    width: int
    height: int

    @abstractmethod
    def read(self) -> Frame:
        """The next frame; raises :class:`CameraError` when none can be read (end of a replay
        raises ``EOFError``, a subclass-free signal that the source is exhausted)."""

    @abstractmethod
    def close(self) -> None: ...

    def _emit(self, rgb: np.ndarray, timestamp: float) -> Frame:
        """The next :class:`Frame` of this camera (contiguous uint8 RGB, running index)."""
        index = getattr(self, "_index", 0)
        self._index = index + 1
        return Frame(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), timestamp=float(timestamp), index=index)

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self):
        """Frames until the source ends (replays) or fails."""
        while True:
            try:
                yield self.read()
            except EOFError:
                return
