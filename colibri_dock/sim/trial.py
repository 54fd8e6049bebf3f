"""One closed-loop docking trial: world + robot (in-process or over a serial pty) + safety
layer + perception + planner, stepped at the control rate.

With the in-process robot and a :class:`~colibri_dock.clock.SimClock`, a trial runs much
faster than real time; with ``robot="serial"`` it runs in real time through the serial driver
against a ``sim-robot`` process on a pty.
"""

from __future__ import annotations

import contextlib
import functools
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import angle_between_axes
from colibri_core.schemas import RobotConfig, TrocarEyeConfig
from colibri_core.transforms import invert_T
from colibri_dock.config import DockConfig
from colibri_dock.loop import CommandExecutor, Cycle, DockingLoop
from colibri_dock.perception.base import FrameTruth, Perception
from colibri_dock.perception.geometry import calibrated_tip_px
from colibri_dock.planning import Stage, StagedPlanner
from colibri_dock.robot.base import RobotError
from colibri_dock.sim.contact import ContactMonitor
from colibri_dock.sim.faults import DockFaults
from colibri_dock.sim.render_loop import PerceptionDelay, exposure_motion, perception_seconds
from colibri_dock.sim.world import TrialSpec
from colibri_dock.stack import DockSetup, make_planner


@dataclass
class TrialResult:
    index: int
    success: bool
    outcome: str                      # docked | missed | aborted | violation | robot_fault | timeout
    reason: str = ""
    t_dock_s: float | None = None     # start -> tip crosses the entry plane
    t_total_s: float = 0.0            # start -> planner finished (insertion done / abort)
    t_min_s: float = 0.0              # time-optimal start -> docked pose under the robot limits
    t_min_capped_s: float = 0.0       # ... also under the planner's tip-speed cap (straight tip path)
    lateral_mm: float | None = None   # tip offset from the TEP where it crossed the entry plane
    axis_err_rad: float | None = None  # tool axis vs trocar axis at the crossing
    pauses: int = 0
    violations: list[str] = field(default_factory=list)
    stopped: bool = True              # ended at rest after a commanded stop
    stage: str = ""
    stage_times: dict = field(default_factory=dict)
    cycles: int = 0
    depth_err_mm: float | None = None  # final TEP estimate vs truth (along-ray error incl.)
    tep_err_mm: float | None = None
    rejected_frames: int = 0
    tip: dict = field(default_factory=dict)  # hand-eye correction from the seen tip: state, pixel errors
    inside_lateral_max_mm: float | None = None  # largest tip offset from the trocar axis below the entry plane
    contact: dict = field(default_factory=dict)  # the instrument vs the globe / trocar (sim.contact.ContactRecord)
    gate: dict = field(default_factory=dict)     # the planner's pre-insertion gate: failures, verdicts
    safety_events: dict = field(default_factory=dict)
    spec: dict = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        return None if self.t_dock_s is None or self.t_min_s <= 0 else self.t_dock_s / self.t_min_s

    @property
    def ratio_capped(self) -> float | None:
        return None if self.t_dock_s is None or self.t_min_capped_s <= 0 else self.t_dock_s / self.t_min_capped_s

    def to_json(self) -> dict:
        d = asdict(self)
        d["ratio"] = self.ratio
        d["ratio_capped"] = self.ratio_capped
        return d


def _tip_record(camera, planner: StagedPlanner, spec: TrialSpec) -> dict:
    """The planner's tip correction and how far its tip pixel (and the calibration's) is from the
    true one."""
    true_px = calibrated_tip_px(camera, spec.T_tool_cam_true)
    rec = planner.tip.status.to_json() if planner.tip is not None else {"state": "off"}
    rec["corrected_in"] = planner.hand_eye_stage
    rec["calibration_error_px"] = float(np.linalg.norm(calibrated_tip_px(camera, spec.T_tool_cam_calib) - true_px))
    rec["residual_px"] = float(np.linalg.norm(calibrated_tip_px(camera, planner.T_tool_cam) - true_px))
    return rec


class _RobotSession:
    """Owns the robot (+ its clock) of one trial."""

    def __init__(self, kind: str, robot_cfg: RobotConfig, faults: DockFaults, serial_url: str | None = None):
        from colibri_dock.clock import SimClock, WallClock

        self.kind = kind
        self.handle = None
        if kind == "inproc":
            from colibri_dock.robot.sim_robot import SimRobot

            self.clock = SimClock()
            self.robot = SimRobot(config=robot_cfg, clock=self.clock, faults=faults.robot_faults())
        elif kind == "serial":
            from colibri_dock.robot.serial_robot import SerialRobot

            self.clock = WallClock()
            if serial_url is None:
                from colibri_dock.robot.sim_server import start_sim_robot

                # the simulated robot as its own process (``colibri-dock sim-robot --pty``)
                self.handle = start_sim_robot(transport="pty", config=robot_cfg, faults=faults.robot_faults(),
                                              in_thread=False)
                serial_url = self.handle.url
            self.robot = SerialRobot(serial_url, config=robot_cfg, clock=self.clock)
        else:
            raise ValueError(f"unknown robot {kind!r} (inproc, serial)")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.robot.close()
        if self.handle is not None:
            with contextlib.suppress(Exception):
                self.handle.stop()


def make_safety(robot, config: DockConfig, clock):
    from colibri_dock.safety import SafetyLayer

    return SafetyLayer(robot, config.safety, clock)


def trial_outcome(entered: bool, crossed: bool, inserted: bool, violated: bool, outcome: str) -> tuple[bool, str]:
    """``(success, outcome)`` of a trial: docked = the planner finished its insertion (``inserted``)
    with the tip's last crossing of the entry plane inside the lumen and the axis within tolerance
    (``entered``) and no violation; a crossing the planner then retreated from (a check failed on the
    way in) is its abort, not a docking; ``outcome`` is the loop's so far (``timeout`` is kept)."""
    if entered and inserted and not violated:
        return True, "docked"
    if violated:
        return False, "violation"
    if crossed and inserted:
        return False, "missed"
    return False, outcome if outcome == "timeout" else "aborted"


def _load_look(path: str | None):
    """``sim.render.look``: the generator config and its background pool (every image checked
    before the first trial), None without one. The look is the appearance only: the renderer's
    settings (denoising, bounces, threads) stay the bundled config's, the samples the sim's."""
    if path is None:
        return None
    from colibri_gen.backgrounds import BackgroundPool
    from colibri_gen.config import load_gen_config, resolve_path

    bundled = load_gen_config()
    gen_cfg = load_gen_config(resolve_path(path)).model_copy(update={"render": bundled.render,
                                                                     "workers": bundled.workers})
    folder = gen_cfg.background.folder
    pool = BackgroundPool(None if folder is None else resolve_path(folder))
    pool.check_all()
    return gen_cfg, pool


def render_optics(config: DockConfig, perception_kind: str):
    """The camera file's lens (:class:`~colibri_core.camera.CameraOptics`) when the simulated
    frames are renders with its depth of field; None when they are sharp (or not rendered)."""
    if perception_kind != "render" or not config.sim.render.depth_of_field:
        return None
    from colibri_core.camera import read_camera_optics
    from colibri_core.config import default_config_path

    return read_camera_optics(config.files.camera or default_config_path("camera.yaml"))


class _TrialWorld:
    """The simulated world of one trial, updated at each cycle's robot state (:meth:`observe`): the
    trocar's pose (eye motion), the tool and tip, the tip in the trocar frame and its crossing of the
    entry plane (where success is measured), the contact monitor, the frame count."""

    def __init__(self, spec: TrialSpec, kin: Kinematics, contact: ContactMonitor, dt: float) -> None:
        self.spec, self.kin, self.contact, self.dt = spec, kin, contact, dt   # dt: the control period
        self.t = 0.0
        self.q: np.ndarray | None = None
        self.q_prev: np.ndarray | None = None   # the last cycle's joints (a render's exposure motion)
        self.frame_index = 0
        self.T_bt = self.T_base_tool = self.tip = self.tip_tr = None
        self._prev_tip_tr: np.ndarray | None = None

    def observe(self, t: float, q: np.ndarray, stage: str, result: TrialResult, logger) -> None:
        """The world at ``t`` with the robot at ``q``: the last crossing (``t_dock_s``, ``lateral_mm``,
        ``axis_err_rad``) and the deepest excursion inside the cannula go to ``result``, contacts
        to the log."""
        self.t = t
        self.q_prev, self.q = self.q, q
        self.T_bt = T_bt = self.spec.T_base_trocar(t)
        self.T_base_tool = T_base_tool = self.kin.forward(q)
        self.tip = T_base_tool[:3, 3]
        self.tip_tr = tip_tr = (invert_T(T_bt) @ np.append(self.tip, 1.0))[:3]
        prev = self._prev_tip_tr
        if prev is not None and prev[2] > 0 >= tip_tr[2]:   # the last crossing counts (a retreat may come back)
            w = prev[2] / (prev[2] - tip_tr[2])
            cross = prev + w * (tip_tr - prev)
            result.t_dock_s = float(t - self.dt * (1 - w))
            result.lateral_mm = float(np.linalg.norm(cross[:2]))
            result.axis_err_rad = float(angle_between_axes(T_base_tool[:3, 2], -T_bt[:3, 2]))
        if result.t_dock_s is not None and tip_tr[2] <= 0.0:
            result.inside_lateral_max_mm = max(result.inside_lateral_max_mm or 0.0, float(np.linalg.norm(tip_tr[:2])))
        self._prev_tip_tr = tip_tr
        for check in self.contact.update(t, invert_T(T_bt) @ T_base_tool, stage):
            if logger:
                logger.event(t, "contact", f"instrument contact: {check}", check=check,
                             depth_mm=dict(self.contact.record.by_body))


@dataclass(frozen=True)
class SimOptions:
    """One simulation setting beyond the config: ``perception`` (oracle | noisy | learned | render),
    ``robot`` (inproc | serial), ``faults`` (injected), ``models_dir`` (the learned perception's
    models; None: the shipped ones), ``log_dir`` (one JSONL log per trial), ``render_options``
    (:class:`~colibri_dock.cameras.foveated.FoveatedRenderCamera` keywords), ``serial_url``."""

    perception: str = "noisy"
    robot: str = "inproc"
    faults: DockFaults = field(default_factory=DockFaults)
    models_dir: str | None = None
    log_dir: Path | None = None
    render_options: dict = field(default_factory=dict)
    serial_url: str | None = None


class TrialRunner:
    """Runs trials for one setting (:class:`SimOptions`) on the rig ``setup`` describes (its camera,
    trocar / eye geometry and robot; each trial brings its own hand-eye)."""

    def __init__(self, config: DockConfig, setup: DockSetup, options: SimOptions | None = None,
                 observer=None) -> None:
        opts = options or SimOptions()
        self.cfg = config
        self.camera: CameraModel = setup.camera
        self.geometry: TrocarEyeConfig = setup.geometry
        self.robot_cfg: RobotConfig = setup.robot
        self.kin = Kinematics(setup.robot)
        self.perception_kind = opts.perception
        self.robot_kind = opts.robot
        self.faults = opts.faults
        self.models_dir = opts.models_dir
        self.log_dir = Path(opts.log_dir) if opts.log_dir else None
        self.render_options = opts.render_options
        self.serial_url = opts.serial_url
        self.observer = observer  # called once per cycle (colibri_dock.view: the live view, frame recording)
        self._learned: Perception | None = None
        self._render_camera = None
        self._look = _load_look(config.sim.render.look) if opts.perception == "render" else None

    # ------------------------------------------------------------------ parts
    def _perception(self, spec: TrialSpec) -> Perception:
        from colibri_dock.perception import make_perception

        if self.perception_kind in ("render", "learned"):
            if self.faults.wrong_perception(spec.seed, spec.index) is not None:
                raise ValueError("wrong-perception faults (tep_bias, phantom, axis_flip, hub_scale, fit_tilt) need "
                                 "the oracle or noisy perception")
            if self._learned is None:
                # every trial's calibrated hand-eye is the same nominal one (the truth differs)
                self._learned = make_perception("learned", self.camera, self.geometry.trocar, self.cfg.perception,
                                                models_dir=self.models_dir, T_tool_cam=spec.T_tool_cam_calib,
                                                optics=self._optics())
            self._learned.reset()
            return self._learned
        perception = make_perception(self.perception_kind, self.camera, self.geometry.trocar, self.cfg.perception,
                                     seed=int(spec.seed) * 100003 + spec.index)
        perception.inject(self.faults.wrong_perception(spec.seed, spec.index))
        return perception

    def _optics(self):
        """The camera file's lens when the renders have its depth of field (else None: sharp)."""
        return render_optics(self.cfg, self.perception_kind)

    def _renderer(self):
        if self._render_camera is None:
            from colibri_dock.cameras.foveated import FoveatedRenderCamera

            # render_options["fovea"]: a cameras.foveated.FoveaConfig (default: foveated frames)
            look = {} if self._look is None else {"gen_cfg": self._look[0], "backgrounds": self._look[1]}
            self._render_camera = FoveatedRenderCamera(self.camera, **look, **self.render_options)
            if self.cfg.sim.render.depth_of_field:
                self._render_camera.set_optics(self._optics())
        return self._render_camera

    def _render_perceive(self, perception, delay: PerceptionDelay, spec: TrialSpec, T_cam_trocar: np.ndarray,
                         t: float, now: float, index: int, stage: str, q: np.ndarray, q_prev: np.ndarray | None):
        """``--perception render``: when the perception is free, the frame (exposed while the camera
        moves at the last cycle's joint speeds) and its run; ``(frame or None, the estimate due now)``."""
        rc = self.cfg.sim.render
        frame = None
        if not delay.busy(now):
            cam = self._renderer()
            qdot = np.zeros(5) if q_prev is None else (q - q_prev) * self.cfg.control.rate_hz
            cam.set_motion(exposure_motion(self.kin, spec.T_tool_cam_true, q, qdot, rc.exposure_s)
                           if rc.exposure_s > 0 else None)
            wall = time.perf_counter()
            frame, est = cam.perceive(perception, T_cam_trocar, spec, t, timestamp=now, index=index, stage=stage,
                                      T_cam_tool=invert_T(spec.T_tool_cam_true) if rc.instrument else None)
            if frame is not None:
                delay.submit(est, now, perception_seconds(perception, time.perf_counter() - wall))
        return frame, delay.deliver(now)

    # ------------------------------------------------------------------ one trial
    def run(self, spec: TrialSpec) -> TrialResult:
        """One trial: the bring-up as on the rig (every motion through the safety layer: checked
        homing, a guarded move at its ``guarded_move_speed_mm_s`` to the start pose), then the
        docking cycles until the planner ended and the robot is at rest, then the scores."""
        self.faults.reset()
        session = _RobotSession(self.robot_kind, self.robot_cfg, self.faults, self.serial_url)
        result = TrialResult(index=spec.index, success=False, outcome="aborted", spec=spec.to_json(),
                             t_min_s=self.kin.min_time(spec.q_start, spec.q_docked))
        loop = None
        try:
            session.robot.connect()
            safety = make_safety(session.robot, self.cfg, session.clock)
            if not _bring_up(safety, spec.q_start, result):
                return result
            loop = self._start(spec, safety, result)
            contact = ContactMonitor(self.geometry, spec.T_eye_trocar, **self.cfg.sim.contact.model_dump())
            world = _TrialWorld(spec, self.kin, contact, 1.0 / self.cfg.control.rate_hz)
            t0 = self._drive(loop, world, spec, session, result)
            self._score(result, loop, world, spec, safety, session.clock.now() - t0)
        except RobotError as exc:
            result.outcome = "robot_fault"
            result.reason = str(exc)
            result.violations.append(f"robot:{exc.code}")
            with contextlib.suppress(Exception):
                session.robot.stop()
        finally:
            if loop is not None and loop.logger:
                loop.logger.close()
            session.close()
        return result

    def _start(self, spec: TrialSpec, safety, result: TrialResult) -> DockingLoop:
        """The perception, the planner inside the safety layer's limits, the trial's log."""
        cfg = self.cfg
        perception = self._perception(spec)
        if self._look is not None:
            from colibri_gen.sampling import sample_look

            self._renderer().set_look(sample_look(self._look[0], spec.seed, spec.index, len(self._look[1])))
        planner = make_planner(cfg, self.kin, self.camera, spec.T_tool_cam_calib, self.geometry.trocar, safety,
                               optics=self._optics(), perception=self.perception_kind)
        limits = planner.limits
        result.t_min_capped_s = capped_min_time(self.kin, spec.q_start, spec.q_docked,
                                                min(planner.v_tip_max, limits.tip_speed_max),
                                                float(np.min(limits.a_limit[:3])))
        if self.faults.deep_insertion:
            planner.pc.insertion_depth_mm = self.faults.deep_insertion_mm
        logger = None
        if self.log_dir is not None:
            from colibri_core.config import dump_config
            from colibri_dock.logging_jsonl import JsonlLogger

            logger = JsonlLogger(self.log_dir / f"trial_{spec.index:04d}.jsonl", mode="w")
            logger.header("sim", dump_config(cfg), trial=spec.to_json(), perception=self.perception_kind,
                          robot=self.robot_kind, faults=self.faults.names,
                          calibration={"T_tool_cam": spec.T_tool_cam_calib, "T_tool_cam_true": spec.T_tool_cam_true},
                          insertion_depth_mm=planner.pc.insertion_depth_mm)
        return DockingLoop(planner, CommandExecutor(safety, cfg.control.velocity_ttl_s), perception,
                           logger=logger, observer=self.observer, faults=self.faults)

    def _drive(self, loop: DockingLoop, world: _TrialWorld, spec: TrialSpec, session: _RobotSession,
               result: TrialResult) -> float:
        """The control cycles at ``control.rate_hz`` until the planner ended and the commanded stop
        took effect (or 2 s after), the time limit aborting; the start time."""
        cfg, clock, planner = self.cfg, session.clock, loop.planner
        dt = 1.0 / cfg.control.rate_hz
        delay = PerceptionDelay(cfg.sim.render.latency_s, cfg.sim.render.latency_scale)
        perceive = functools.partial(self._perceive, loop.perception, delay, spec, world, planner)
        t0 = next_t = clock.now()
        finished_at = None
        while True:
            now = clock.now()
            t = now - t0
            st = session.robot.state()
            world.observe(t, np.asarray(st.q, float), planner.stage.value, result, loop.logger)
            record = functools.partial(_cycle_record, planner=planner, world=world)
            loop.cycle(t, now, st, perceive, record=record, world=(world.T_bt, spec.T_tool_cam_true), trial=spec.index)
            result.cycles, result.violations = loop.cycles, list(loop.unlogged_violations)
            if loop.finished:
                if finished_at is None:
                    finished_at = t
                    result.t_total_s = float(t)
                # let the commanded stop take effect, then end
                if (not st.moving and t - finished_at > 2 * dt) or t - finished_at > 2.0:
                    result.stopped = not st.moving
                    return t0
            if t > cfg.sim.time_limit_s:
                planner.abort("time limit")
                result.outcome = "timeout"
                loop.stop()
                finished_at = finished_at or t
            next_t += dt
            wait_s = next_t - clock.now()
            if wait_s > 0:
                clock.sleep(wait_s)

    def _perceive(self, perception, delay: PerceptionDelay, spec: TrialSpec, world: _TrialWorld, planner,
                  now: float, q: np.ndarray):
        """The cycle's frame and estimate from the truth (oracle / noisy) or a render, while the
        perception is on (a ``stale`` fault turns it off)."""
        if not self.faults.perception_active(world.t):
            return None, None
        T_cam_trocar = invert_T(world.T_base_tool @ spec.T_tool_cam_true) @ world.T_bt
        if self.perception_kind == "render":
            # the frame (foveated: what the perception reads at full resolution), late estimates
            frame, est = self._render_perceive(perception, delay, spec, T_cam_trocar, world.t, now, world.frame_index,
                                               planner.stage.value, q, world.q_prev)
        else:
            truth = FrameTruth(now, T_cam_trocar, frame_index=world.frame_index,
                               T_cam_tool=invert_T(spec.T_tool_cam_true))
            frame, est = None, perception.process(truth=truth, now=now)
        world.frame_index += 1
        return frame, est

    def _score(self, result: TrialResult, loop: DockingLoop, world: _TrialWorld, spec: TrialSpec, safety,
               t_end: float) -> None:
        """The trial's result: violations (safety layer, loop, contact), the planner's account,
        the final TEP error, success (lateral within the lumen margin, axis, no violation)."""
        cfg, planner, contact = self.cfg, loop.planner, world.contact
        result.violations = [e.check for e in safety.violations] + result.violations + contact.record.checks
        result.contact = contact.record.to_json()
        result.safety_events = safety.counts()
        result.stage = planner.stage.value
        result.reason = planner.reason
        result.pauses = planner.pauses
        result.stage_times = {k: float(v) for k, v in planner.stage_times.items()}
        result.rejected_frames = planner.rejected_frames
        result.tip = _tip_record(self.camera, planner, spec)
        result.gate = {"failures": planner.gate_failures, "events": planner.gate_events}
        est_pt = planner.tep_base
        if est_pt is not None:
            result.tep_err_mm = float(np.linalg.norm(est_pt - spec.T_base_trocar(t_end)[:3, 3]))
        lumen_r = 0.5 * self.geometry.trocar.lumen_diameter_mm - cfg.success.lumen_margin_mm
        entered = bool(result.lateral_mm is not None and result.lateral_mm <= lumen_r
                       and result.axis_err_rad <= cfg.success.axis_tol_rad)
        result.success, result.outcome = trial_outcome(entered, result.lateral_mm is not None,
                                                       planner.stage == Stage.DONE, bool(result.violations),
                                                       result.outcome)
        if loop.logger:
            loop.logger.end(t_end, result.outcome, result.reason, result=result.to_json())

    def close(self) -> None:
        if self._learned is not None:
            self._learned.close()
        if self._render_camera is not None:
            self._render_camera.close()


def _bring_up(safety, q_start: np.ndarray, result: TrialResult) -> bool:
    """Enable, the checked homing and a guarded move to the start pose at the layer's speed cap
    (the simulation's bring-up is not what it measures); a violation on the way (a device fault,
    a stall) ends the trial as the rig would: stopped, the check recorded. False then."""
    from colibri_dock.safety import SafetyViolation

    try:
        safety.enable(True)
        safety.home()
        safety.guarded_move(q_start, v_max=safety.config.max_velocity_mm_s)
        return True
    except SafetyViolation as exc:
        result.outcome = "violation"
        result.reason = f"bring-up: {exc}"
        result.violations.append(exc.check)
        result.stage = "bring_up"
        return False


def capped_min_time(kin: Kinematics, q_from: np.ndarray, q_to: np.ndarray, v_tip: float, a_tip: float) -> float:
    """A lower bound closer to what the planner may do: the joint-space optimum
    (``Kinematics.min_time``) or a straight tip path at the tip-speed cap ``v_tip`` with a
    trapezoid of acceleration ``a_tip``, whichever is longer."""
    d = float(np.linalg.norm(kin.forward(q_to)[:3, 3] - kin.forward(q_from)[:3, 3]))
    t_tip = 2.0 * np.sqrt(d / a_tip) if d <= v_tip * v_tip / a_tip else d / v_tip + v_tip / a_tip
    return max(kin.min_time(q_from, q_to), float(t_tip))


def _cycle_record(cy: Cycle, planner: StagedPlanner, world: _TrialWorld) -> dict:
    st, est = cy.robot_state, cy.estimate
    return {
        "type": "cycle", "t": float(cy.t), "now": float(cy.now), "frame": world.frame_index,
        "frame_time": None if est is None else est.timestamp,
        "estimate": None if est is None else est.to_json(), "stage": planner.stage.value, "paused": planner.paused,
        "command": cy.command.to_json(),
        **({"planned": cy.step.command.to_json()} if cy.command is not cy.step.command else {}),  # a fault's
        "q": [float(x) for x in cy.q], "tip_base": [float(x) for x in world.tip],
        "robot": {"enabled": st.enabled, "moving": st.moving, "fault": st.fault, "estop": st.estop,
                  "fault_reason": st.fault_reason},
        "plan": cy.step.telemetry,
        "truth": {"tep_base": [float(x) for x in world.T_bt[:3, 3]], "axis_base": [float(x) for x in world.T_bt[:3, 2]],
                  "tip_trocar": [float(x) for x in world.tip_tr]},
    }


def load_sim_setup(config: DockConfig):
    """``(camera, geometry, robot config, nominal hand-eye)`` of :func:`colibri_dock.stack.load_setup`."""
    from colibri_dock.stack import load_setup

    s = load_setup(config)
    return s.camera, s.geometry, s.robot, s.T_tool_cam


def run_simulation(config: DockConfig, trials: int, seed: int, perception: str = "noisy", robot: str = "inproc",
                   faults: str | None = None, models_dir: str | None = None, log_dir: str | Path | None = None,
                   render_options: dict | None = None, progress=None, first_index: int = 0,
                   observer=None) -> list[TrialResult]:
    """Run ``trials`` randomized trials (indices ``first_index ..``) and return their results.
    ``progress(i, result)`` is called after each trial, ``observer`` once per cycle
    (:mod:`colibri_dock.view`)."""
    from colibri_dock.sim.world import sample_trial
    from colibri_dock.stack import load_setup

    setup = load_setup(config)
    camera, geometry, T_tool_cam = setup.camera, setup.geometry, setup.T_tool_cam
    kin = Kinematics(setup.robot)
    options = SimOptions(perception=perception, robot=robot, faults=DockFaults.parse(faults), models_dir=models_dir,
                         log_dir=Path(log_dir) if log_dir else None, render_options=render_options or {})
    runner = TrialRunner(config, setup, options, observer=observer)
    results = []
    try:
        for i in range(first_index, first_index + trials):
            spec = sample_trial(config.sim, kin, camera, geometry, T_tool_cam, seed=seed, index=i)
            res = runner.run(spec)
            res.spec["lumen_radius_mm"] = 0.5 * geometry.trocar.lumen_diameter_mm
            results.append(res)
            if progress is not None:
                progress(i, res)
    finally:
        runner.close()
    return results
