"""The motion envelope the planner keeps inside, and where the docked pose must lie.

:class:`PlannerLimits` holds the joint velocity and acceleration caps, the tip-speed cap and the
joint range, derived from the safety layer (:meth:`PlannerLimits.from_safety`: its caps scaled
down, so that the planner's commands pass its checks) or from the kinematics alone
(:meth:`PlannerLimits.from_kinematics`). :func:`range_scale` keeps a velocity command's rest position
inside that range (:func:`range_clip` per joint, after the acceleration caps); :func:`docked_q` and
:func:`unreachable_reason` say whether the docked and the inserted pose lie inside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colibri_core.kinematics import Kinematics
from colibri_core.transforms import make_T
from colibri_dock.config import PlannerConfig


@dataclass(frozen=True)
class PlannerLimits:
    """Joint velocity / acceleration caps (mm/s, rad/s; /s^2), the time over which the safety
    layer counts a start from rest, the tip-speed cap (mm/s; None: the planner's own) and the
    joint range the docked + inserted pose must lie in (the safety layer's soft limits)."""

    v_limit: np.ndarray
    a_limit: np.ndarray
    q_lo: np.ndarray
    q_hi: np.ndarray
    rest_dt_s: float = 0.02
    tip_speed_max: float | None = None

    @classmethod
    def from_kinematics(cls, kin: Kinematics) -> PlannerLimits:
        """The kinematics' caps x 0.9 and its joint range (no safety layer: tests, offline use)."""
        return cls(v_limit=np.asarray(kin.v_max * 0.9, float), a_limit=np.asarray(kin.a_max * 0.9, float),
                   q_lo=np.asarray(kin.q_min, float), q_hi=np.asarray(kin.q_max, float))

    @classmethod
    def from_safety(cls, safety, kin: Kinematics, ttl_s: float, planner: PlannerConfig | None = None) -> PlannerLimits:
        """Inside what the safety layer accepts: its speed caps and its per-command step cap over the
        TTL (x ``planner.limit_fraction``), its acceleration caps (x ``planner.accel_fraction``) and
        its tip-speed cap (x ``limit_fraction``)."""
        pc = planner if planner is not None else PlannerConfig()
        v = np.minimum(kin.v_max, safety.v_cap)
        v = np.minimum(v, safety.step_cap / ttl_s) * pc.limit_fraction
        a = np.minimum(kin.a_max, safety.a_cap) * pc.accel_fraction
        return cls(v_limit=v, a_limit=a, rest_dt_s=float(safety.config.accel_min_dt_s),
                   tip_speed_max=pc.limit_fraction * float(safety.config.max_tip_speed_mm_s),
                   q_lo=np.asarray(safety.q_lo, float), q_hi=np.asarray(safety.q_hi, float))


def range_scale(limits: PlannerLimits, q: np.ndarray, qdot: np.ndarray, ttl_s: float) -> float:
    """The largest ``s`` in [0, 1] for which ``s * qdot`` held for ``ttl_s`` and then braked at the
    planner's acceleration caps comes to rest inside the joint range (the safety layer predicts the
    same with its larger deceleration and refuses a command whose rest position is outside)."""
    q, v = np.asarray(q, float), np.asarray(qdot, float)
    room = np.where(v > 0, limits.q_hi - q, np.where(v < 0, q - limits.q_lo, np.inf))
    speed = np.abs(v)
    s = 1.0
    for i in np.nonzero(speed > 0)[0]:
        A, B, C = speed[i] ** 2 / (2.0 * limits.a_limit[i]), speed[i] * ttl_s, room[i]
        if A + B <= C:
            continue
        s = min(s, 0.0 if C <= 0 else (2.0 * C / (B + np.sqrt(B * B + 4.0 * A * C))))
    return float(s)


def range_clip(limits: PlannerLimits, q: np.ndarray, qdot: np.ndarray, ttl_s: float) -> np.ndarray:
    """``qdot`` with each joint's speed towards its limit at most the speed from which holding it for
    ``ttl_s`` and braking at the acceleration cap still ends inside the range (per joint: where the
    uniform :func:`range_scale` was undone by the acceleration caps)."""
    q, v = np.asarray(q, float), np.asarray(qdot, float)
    room = np.maximum(np.where(v > 0, limits.q_hi - q, q - limits.q_lo), 0.0)
    a = limits.a_limit
    bound = a * (np.sqrt(ttl_s * ttl_s + 2.0 * room / a) - ttl_s)
    return np.sign(v) * np.minimum(np.abs(v), bound)


def docked_q(kin: Kinematics, tep: np.ndarray, axis: np.ndarray, depth_mm: float = 0.0) -> np.ndarray:
    """Joints with the tip ``depth_mm`` past the TEP along the insertion direction ``-axis``."""
    d = -np.asarray(axis, float) / np.linalg.norm(axis)
    T = make_T(np.eye(3), np.asarray(tep, float) + d * depth_mm)
    T[:3, 2] = d
    return kin.inverse(T)


def unreachable_reason(kin: Kinematics, limits: PlannerLimits, tep: np.ndarray, axis: np.ndarray,
                       insertion_depth_mm: float) -> str | None:
    """Why the docked pose (tip at the TEP, tool along the trocar) or the end of the insertion
    lies outside the joint range; None when both are inside."""
    for what, depth in (("docked pose", 0.0), ("inserted pose", insertion_depth_mm)):
        q = docked_q(kin, tep, axis, depth)
        bad = (q < limits.q_lo) | (q > limits.q_hi) | ~np.isfinite(q)
        if bad.any():
            i = int(np.argmax(bad))
            return (f"trocar out of reach: the {what} needs axis {'xyzab'[i]} = {q[i]:.4f}, outside "
                    f"[{limits.q_lo[i]:.4f}, {limits.q_hi[i]:.4f}]")
    return None
