"""The perception interface.

An :class:`Estimate` describes one camera frame: the TEP pixel (``tep_px``, OpenCV pixel
convention), the trocar axis in the camera frame (``axis_cam``, unit, pointing out of the
eye), a confidence in [0, 1], the frame's capture ``timestamp`` (s, not the time the result
became available) and ``found``. ``hub_major_px`` is the apparent hub diameter (major axis of
the projected hub ellipse) when the perception measures it; the monocular depth uses it.
``tip_px`` is the instrument tip's pixel when the perception sees it (the camera rides on the
tool, so it is constant up to the hand-eye error: the planner corrects the calibration with it).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Estimate:
    found: bool
    timestamp: float
    tep_px: np.ndarray | None = None
    axis_cam: np.ndarray | None = None
    confidence: float = 0.0
    hub_major_px: float | None = None
    frame_index: int = -1
    tip_px: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @staticmethod
    def missing(timestamp: float, frame_index: int = -1, **extra) -> Estimate:
        return Estimate(found=False, timestamp=timestamp, frame_index=frame_index, extra=dict(extra))

    def to_json(self) -> dict:
        return {
            "found": bool(self.found), "t": float(self.timestamp), "frame": int(self.frame_index),
            "tep_px": None if self.tep_px is None else [float(x) for x in self.tep_px],
            "axis_cam": None if self.axis_cam is None else [float(x) for x in self.axis_cam],
            "confidence": float(self.confidence),
            "hub_major_px": None if self.hub_major_px is None else float(self.hub_major_px),
            "tip_px": None if self.tip_px is None else [float(x) for x in self.tip_px],
            **({"hub_refused": str(self.extra["hub_refused"])} if self.extra.get("hub_refused") else {}),
            **({"axis_source": str(self.extra["axis_source"])} if self.extra.get("axis_source") else {}),
        }


@dataclass
class FrameTruth:
    """What the simulator knows about a frame: the trocar pose in the camera frame at capture
    (and the true tool pose in it, whose origin is the instrument tip, when it is known)."""

    timestamp: float
    T_cam_trocar: np.ndarray
    frame_index: int = -1
    occluded: bool = False
    T_cam_tool: np.ndarray | None = None


class Perception(ABC):
    """``process`` takes the newest frame (an RGB :class:`~colibri_dock.cameras.base.Frame`,
    or the simulator's :class:`FrameTruth` for oracle-based perceptions, or both) and returns
    the newest estimate available at ``now`` (``None`` when nothing new is ready, e.g. while a
    simulated latency has not elapsed)."""

    name: str = "perception"

    @abstractmethod
    def process(self, frame=None, truth: FrameTruth | None = None, now: float | None = None) -> Estimate | None:
        ...

    def want_tip(self, wanted: bool) -> None:  # noqa: B027 - optional hook
        """Whether the caller (the planner, via the loop) still uses instrument-tip sightings; a
        perception that measures the tip at a cost may stop when not."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget temporal state (filters, queues) before a new run."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release backends."""
