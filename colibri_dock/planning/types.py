"""What the staged planner returns and its small math: the stages, the ``Command`` sent through
the safety layer, the per-cycle ``PlanStep``, ViSP's adaptive gain and the axis rotation step."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class Stage(StrEnum):
    ACQUIRE = "acquire"
    ALIGN_AXIS = "align_axis"
    ALIGN_XY = "align_xy"
    APPROACH = "approach"
    INSERT = "insert"
    RETREAT = "retreat"     # back along the tool axis after a failed pre-insertion gate, then acquire again
    DONE = "done"
    ABORTED = "aborted"


MOTION_STAGES = (Stage.ALIGN_AXIS, Stage.ALIGN_XY, Stage.APPROACH)


@dataclass
class Command:
    """What to send: ``velocity`` (joint qdot with a TTL, stamped with the perception time it
    is based on), ``move`` (absolute joint target at ``v_max``), ``stop`` (commanded stop), or
    ``hold`` (send nothing new)."""

    kind: str
    qdot: np.ndarray | None = None
    q_target: np.ndarray | None = None
    v_max: float | None = None
    perception_time: float | None = None
    ttl_s: float | None = None
    reference: dict | None = None   # insertion reference for the safety layer (entry_point, direction)

    def to_json(self) -> dict:
        out: dict = {"kind": self.kind}
        if self.qdot is not None:
            out["qdot"] = [float(x) for x in self.qdot]
        if self.q_target is not None:
            out["q_target"] = [float(x) for x in self.q_target]
        if self.v_max is not None:
            out["v_max"] = float(self.v_max)
        if self.perception_time is not None:
            out["perception_time"] = float(self.perception_time)
        if self.reference is not None:
            out["reference"] = {k: [float(x) for x in v] for k, v in self.reference.items()}
        return out


@dataclass
class PlanStep:
    command: Command
    stage: Stage
    paused: bool
    finished: bool
    reason: str = ""
    telemetry: dict = field(default_factory=dict)


def adaptive_gain(x: float | np.ndarray, gain_zero: float, gain_inf: float, gain_slope: float):
    """ViSP's adaptive gain ``lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) + linf``:
    ``gain_zero`` at x = 0, ``gain_inf`` far away, slope ``-gain_slope`` at 0."""
    d = gain_zero - gain_inf
    if abs(d) < 1e-12:
        return gain_inf + 0.0 * np.asarray(x)
    return d * np.exp(-gain_slope * np.asarray(x) / d) + gain_inf


def rotate_towards(d: np.ndarray, d_target: np.ndarray, angle: float) -> np.ndarray:
    """Rotate unit ``d`` towards ``d_target`` by ``angle`` (rad) in their common plane."""
    k = np.cross(d, d_target)
    s = np.linalg.norm(k)
    if s < 1e-12 or angle <= 0:
        return d
    k /= s
    return d * np.cos(angle) + np.cross(k, d) * np.sin(angle) + k * (k @ d) * (1 - np.cos(angle))
