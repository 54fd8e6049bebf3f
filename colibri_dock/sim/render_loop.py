"""The render-in-the-loop simulation, honest about time and optics (``sim.render``, issue 14).

* **Latency** (:class:`PerceptionDelay`): the simulated clock does not stop while the learned
  perception works. A frame is taken only when the perception is free; its estimate (stamped with
  the frame's capture time) reaches the planner that long later in simulated time: the wall time
  the perception took on it on this machine (``latency_scale`` x, e.g. < 1 for a faster rig
  computer), or a configured ``latency_s``. Frames that arrive while it is busy are not rendered.
* **Motion blur** (:func:`exposure_motion`): the camera moves during the ``exposure_s`` exposure
  at the joint speeds measured over the last cycle; Cycles blurs the frame along that motion (the
  instrument, carried by the camera, stays sharp).
* **Depth of field**: the camera file's optics (``colibri_core.camera.read_camera_optics``) on the
  Blender camera (``SceneRenderer.set_optics``).
* **Eye motion** and **occlusion by the instrument** come from the trial itself: the eye moves
  (``sim.trocar_motion_*``) and the instrument is rendered at its true pose (``instrument``).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from colibri_core.kinematics import Kinematics
from colibri_core.transforms import invert_T


class PerceptionDelay:
    """A perception that takes time, on the simulated clock: ``busy(now)`` while it works on a
    frame; ``submit(est, now, seconds)`` when it took one at ``now``; ``deliver(now)`` the newest
    estimate whose time has come (None: nothing new)."""

    def __init__(self, latency_s: float | None = None, latency_scale: float = 1.0) -> None:
        self.latency_s = latency_s
        self.latency_scale = float(latency_scale)
        self.free_at = -np.inf
        self._queue: deque = deque()
        self.latencies: list[float] = []   # of the frames taken (s)

    def busy(self, now: float) -> bool:
        return now < self.free_at - 1e-9

    def submit(self, est, now: float, seconds: float) -> None:
        latency = self.latency_s if self.latency_s is not None else self.latency_scale * float(seconds)
        self.free_at = now + latency
        self.latencies.append(latency)
        if est is not None:
            self._queue.append((now + latency, est))

    def deliver(self, now: float):
        out = None
        while self._queue and self._queue[0][0] <= now + 1e-9:
            out = self._queue.popleft()[1]
        return out


def perception_seconds(perception, wall_s: float) -> float:
    """The time the perception took on its last frame: the sum of its per-part timings (the learned
    perception's ``timings``: detector, regressor, fit, hub, tip), else ``wall_s``."""
    parts = [v for k, v in (getattr(perception, "timings", None) or {}).items() if k.endswith("_s")]
    return float(sum(parts)) if parts else float(wall_s)


def exposure_motion(kin: Kinematics, T_tool_cam: np.ndarray, q: np.ndarray, qdot: np.ndarray,
                    exposure_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The camera at the start and the end of an exposure centred on the capture at joints ``q``,
    moving at ``qdot``: 4x4 poses in the camera frame at the capture (what
    ``SceneRenderer.set_motion`` takes)."""
    T_cam = kin.forward(q) @ T_tool_cam
    half = 0.5 * exposure_s * np.asarray(qdot, float)
    return tuple(invert_T(T_cam) @ kin.forward(q + s * half) @ T_tool_cam for s in (-1.0, 1.0))
