"""The control loop's side of the view: a one-slot buffer and the observer that fills it.

The loop calls its observer once per cycle (``observer(t=..., now=..., q=..., ...)``, see
:class:`ViewPublisher`). The publisher counts perception results every cycle (a few
attribute reads) and, at most ``max_rate_hz`` times per wall-clock second, copies what the view
shows into a :class:`LatestSlot`: it overwrites the one item there, it never queues. The camera
frame goes in by reference (cameras hand out a new array per frame). Projection, drawing and
JPEG encoding happen in the server thread, only when a viewer asks.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Snapshot:
    """One published cycle: the state (JSON-ready, plus numpy arrays under ``arrays``), the
    camera image (RGB, by reference, or None) and the simulated world (for a drawn image)."""

    state: dict
    arrays: dict = field(default_factory=dict)
    image: np.ndarray | None = None
    world: object = None        # (T_base_trocar, T_tool_cam_true) of a simulated world, or a function giving it
    camera: object = None       # the planner's CameraModel
    trocar: object = None       # the planner's TrocarGeometry
    kinematics: object = None   # the planner's Kinematics
    derived: dict | None = None  # filled by derive() in the server thread


class LatestSlot:
    """A one-item buffer: ``put`` overwrites (never blocks on a reader), ``get`` returns the
    newest ``(seq, item)``; ``wait_newer`` lets a reader sleep until there is a newer item."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._seq = 0
        self._item = None

    def put(self, item) -> int:
        with self._cond:
            self._seq += 1
            self._item = item
            self._cond.notify_all()
            return self._seq

    def get(self) -> tuple[int, object]:
        with self._cond:
            return self._seq, self._item

    def wait_newer(self, seq: int, timeout_s: float) -> tuple[int, object]:
        with self._cond:
            self._cond.wait_for(lambda: self._seq > seq, timeout=timeout_s)
            return self._seq, self._item


def _robot_json(st) -> dict:
    keys = ("enabled", "homed", "moving", "fault", "estop", "watchdog")
    out = {k: bool(getattr(st, k, False)) for k in keys}
    out["fault_reason"] = str(getattr(st, "fault_reason", "") or "")
    return out


class ViewPublisher:
    """The loop's observer for the live view. ``max_rate_hz``: snapshots per wall-clock second
    at most (the loop may run faster, e.g. the in-process simulation). ``pace``: > 0 keeps a
    simulated loop at ``pace`` x real time so a person can watch it (sleeps only when the loop's
    clock runs ahead of the wall clock: a real-time loop never waits here); 0 leaves it alone."""

    def __init__(self, slot: LatestSlot | None = None, max_rate_hz: float = 30.0, pace: float = 0.0,
                 scene=None, label: str = "") -> None:
        self.slot = slot if slot is not None else LatestSlot()
        self.min_interval_s = 1.0 / max_rate_hz if max_rate_hz > 0 else 0.0
        self.pace = float(pace)
        self.scene = scene  # a SimScene on the live robot (``run --camera sim``): its world for a drawn image
        self.label = label
        self._planner = None
        self._last_wall = -np.inf
        self.calls = 0
        self.published = 0
        self.error: str | None = None

    def _reset(self, planner) -> None:
        self._planner = planner
        self._estimates: deque[float] = deque(maxlen=512)
        self._last_est: dict | None = None
        self._latency_s: float | None = None
        self._last_good_t: float | None = None
        self._events_seen = 0
        self._refusal: dict | None = None
        self._prev_q: tuple[float, np.ndarray] | None = None
        self._stage_start: dict[str, float] = {}
        self._pace_origin: tuple[float, float] | None = None
        self._published_stage = None

    def __call__(self, **cycle) -> None:
        """Once per control cycle (keywords: see :meth:`_cycle`). A failure here ends the view (it
        goes stale, :attr:`error` says why), never the loop: the view is not part of the control."""
        if self.error is not None:
            return
        try:
            self._cycle(**cycle)
        except Exception as exc:  # noqa: BLE001 - the view must not stop the docking
            self.error = f"{type(exc).__name__}: {exc}"

    def _cycle(self, *, t: float, now: float, q, estimate, step, robot_state, planner, safety, frame=None,
               enabled: bool = True, world=None, trial: int | None = None) -> None:
        """``frame``: the camera frame (``.rgb``) or None; ``world``: ``(T_base_trocar,
        T_tool_cam_true)`` of a simulated world (for a drawn image)."""
        self.calls += 1
        if planner is not self._planner:
            self._reset(planner)
        if estimate is not None:
            self._estimates.append(now)
            self._latency_s = now - estimate.timestamp
            self._last_est = estimate
            if (estimate.found and estimate.tep_px is not None
                    and estimate.confidence >= planner.pc.min_confidence):
                self._last_good_t = estimate.timestamp
        if self.pace > 0:
            self._keep_pace(t)
        wall = time.monotonic()
        if wall - self._last_wall < self.min_interval_s and step.stage == self._published_stage:
            return  # a stage change (e.g. the last cycle's DONE) is always shown
        self._last_wall = wall
        self._published_stage = step.stage
        self.slot.put(self._snapshot(t, now, q, step, robot_state, planner, safety, frame, enabled, world, trial))
        self.published += 1

    def _keep_pace(self, t: float) -> None:
        wall = time.monotonic()
        if self._pace_origin is None or t < self._pace_origin[0]:
            self._pace_origin = (t, wall)
        ahead = (t - self._pace_origin[0]) / self.pace - (wall - self._pace_origin[1])
        if ahead > 0:
            time.sleep(min(ahead, 0.5))

    def _safety_json(self, safety) -> dict:
        events = getattr(safety, "events", [])
        for ev in events[self._events_seen:]:
            if ev.kind == "violation":
                self._refusal = {"t": float(ev.t), "check": ev.check, "message": ev.message}
        self._events_seen = len(events)
        return {"fault": getattr(safety, "fault", None), "estop_latched": bool(getattr(safety, "estop_latched", False)),
                "last_refusal": self._refusal, "events": len(events)}

    def _snapshot(self, t, now, q, step, robot_state, planner, safety, frame, enabled, world, trial) -> Snapshot:
        """Copies only: the kinematics (tip, camera pose, the drawn world) are the server's work
        (:func:`derive`)."""
        q = np.array(q, float)
        prev, self._prev_q = self._prev_q, (float(t), q)
        tel = dict(step.telemetry)
        stage = step.stage.value
        for key in ("remaining_mm", "insert_remaining_mm"):
            if key in tel and (stage, key) not in self._stage_start:
                self._stage_start[(stage, key)] = float(tel[key])
        point = planner.points.estimate
        est = self._last_est
        window = [x for x in self._estimates if x > now - 1.0]
        state = {
            "t": float(t), "label": self.label, "trial": trial, "stage": stage, "paused": bool(step.paused),
            "reason": step.reason or planner.reason, "enabled": bool(enabled), "robot": _robot_json(robot_state),
            "safety": self._safety_json(safety), "plan": tel, "q": q.tolist(),
            "perception": {"rate_hz": len(window) / min(1.0, max(t, 1e-3)) if window else 0.0,
                           "latency_ms": None if self._latency_s is None else 1000.0 * self._latency_s,
                           "since_good_s": None if self._last_good_t is None else float(now - self._last_good_t),
                           "stale_after_s": float(planner.cfg.perception.stale_after_s)},
            "stage_start": {f"{s}:{k}": v for (s, k), v in self._stage_start.items()},
            "limits": _limits(planner), "wall": time.time(),
        }
        arrays = {"q": q, "prev": prev, "T_tool_cam": np.array(planner.T_tool_cam), "estimate": est,
                  "tep_base": None if point is None else np.array(point.point, float),
                  "tep_cov": None if point is None else np.array(point.cov, float),
                  "axis_base": None if planner.axis_base is None else np.array(planner.axis_base, float)}
        image = getattr(frame, "rgb", frame if isinstance(frame, np.ndarray) else None)
        if world is None and self.scene is not None:
            spec, t_scene = self.scene.spec, now - self.scene.t0
            world = lambda: (spec.T_base_trocar(t_scene), spec.T_tool_cam_true)  # noqa: E731 - evaluated later
        return Snapshot(state, arrays, image, world, camera=planner.camera, trocar=planner.trocar,
                        kinematics=planner.kin)


def derive(snap: Snapshot) -> dict:
    """What the snapshot's joints imply (server thread, once per snapshot): ``T_base_cam``,
    ``tip_base``, ``speed_mm_s`` (since the previous published cycle), ``distance_mm`` (tip to the
    TEP estimate) and ``world`` (``T_cam_trocar, T_cam_tool`` of a simulated world, or None)."""
    if snap.derived is not None:
        return snap.derived
    from colibri_dock.view.scene import world_pose

    a, kin = snap.arrays, snap.kinematics
    T_base_tool = kin.forward(a["q"])
    tip = T_base_tool[:3, 3]
    speed = None
    if a.get("prev") is not None and snap.state["t"] > a["prev"][0]:
        tip0 = kin.forward(a["prev"][1])[:3, 3]
        speed = float(np.linalg.norm(tip - tip0) / (snap.state["t"] - a["prev"][0]))
    world = snap.world() if callable(snap.world) else snap.world
    tep = a.get("tep_base")
    snap.derived = {"T_base_cam": T_base_tool @ a["T_tool_cam"], "tip_base": tip.tolist(), "speed_mm_s": speed,
                    "distance_mm": None if tep is None else float(np.linalg.norm(tep - tip)),
                    "world": None if world is None else world_pose(kin, a["q"], world[0], world[1])}
    return snap.derived


def _limits(planner) -> dict:
    pc = planner.pc
    return {"axis_tol_rad": float(pc.axis_tol_rad), "xy_tol_mm": float(pc.xy_tol_mm),
            "approach_tol_mm": float(pc.approach_tol_mm), "insertion_depth_mm": float(pc.insertion_depth_mm),
            "acquire_frames": int(pc.acquire_frames)}
