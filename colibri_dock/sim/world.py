"""The simulated world of a docking trial: the eye and its trocar in the robot base frame,
the true and the calibrated hand-eye transform, the start pose, and small trocar motion.

Every trial is drawn from ``(seed, index)`` only, so trial i can be rerun alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from colibri_core.camera import CameraModel
from colibri_core.eye import T_eye_trocar
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import perpendicular_basis, rotation_from_axis
from colibri_core.schemas import TrocarEyeConfig
from colibri_core.transforms import invert_T, make_T
from colibri_dock.config import SimConfig
from colibri_dock.sim.contact import ContactMonitor, instrument_spheres, segment_sphere_distance


@dataclass
class TrialSpec:
    index: int
    seed: int
    T_base_trocar0: np.ndarray       # trocar frame in the base at t = 0
    T_eye_trocar: np.ndarray
    eye_params: dict                 # meridian, axis_tilt, tilt_direction, roll (rad)
    q_start: np.ndarray
    q_docked: np.ndarray             # tip at the true TEP, tool +Z = -trocar +Z
    T_tool_cam_true: np.ndarray
    T_tool_cam_calib: np.ndarray
    motion_dir: np.ndarray
    motion_amplitude_mm: float
    motion_period_s: float
    motion_phase: float
    start_distance_mm: float
    start_axis_error_rad: float

    def T_base_trocar(self, t: float) -> np.ndarray:
        """The trocar (with the whole eye) moves rigidly, sinusoidally, by a fraction of a mm."""
        s = self.motion_amplitude_mm * np.sin(2 * np.pi * t / self.motion_period_s + self.motion_phase)
        return make_T(np.eye(3), self.motion_dir * s) @ self.T_base_trocar0

    def T_base_eye(self, t: float) -> np.ndarray:
        return self.T_base_trocar(t) @ invert_T(self.T_eye_trocar)

    def hand_eye_error(self) -> tuple[float, float]:
        """(translation mm, rotation rad) between the true and the calibrated ``T_tool_cam``."""
        E = invert_T(self.T_tool_cam_true) @ self.T_tool_cam_calib
        return float(np.linalg.norm(E[:3, 3])), float(Rotation.from_matrix(E[:3, :3]).magnitude())

    def to_json(self) -> dict:
        te, re = self.hand_eye_error()
        return {"index": self.index, "seed": self.seed, "q_start": self.q_start.tolist(),
                "q_docked": self.q_docked.tolist(), "eye": self.eye_params,
                "T_base_trocar0": self.T_base_trocar0.tolist(),
                "start_distance_mm": self.start_distance_mm, "start_axis_error_rad": self.start_axis_error_rad,
                "hand_eye_error_mm": te, "hand_eye_error_rad": re,
                "motion_amplitude_mm": self.motion_amplitude_mm, "motion_period_s": self.motion_period_s}


def _random_unit_perp(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    t1, t2 = perpendicular_basis(axis)
    phi = rng.uniform(0, 2 * np.pi)
    return np.cos(phi) * t1 + np.sin(phi) * t2


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def tilt(axis: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """``axis`` rotated by ``angle`` about a random perpendicular direction."""
    k = _random_unit_perp(axis, rng)
    return Rotation.from_rotvec(k * angle).apply(axis)


def perturb_transform(T: np.ndarray, t_sigma_mm: float, r_sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    E = make_T(Rotation.from_rotvec(rng.normal(0, r_sigma_rad, 3)).as_matrix(), rng.normal(0, t_sigma_mm, 3))
    return T @ E


def view_clearance(T_cam_tool: np.ndarray, tep_cam: np.ndarray, hub_radius_mm: float,
                   shaft_mm: float = 30.0) -> float:
    """How far the instrument (tip, taper, ``shaft_mm`` of shaft) stays from the camera's line of
    sight to the TEP, in hub radii at the TEP's depth: < 0 where it hides the TEP, < 1 where it
    covers part of the hub around it; inf where no part of it is between the camera and the TEP."""
    s, r = instrument_spheres(shaft_mm)
    P = (np.asarray(T_cam_tool, float) @ np.c_[np.zeros((len(s), 2)), -s, np.ones(len(s))].T).T[:, :3]
    depth = float(np.linalg.norm(tep_cam))
    u = np.asarray(tep_cam, float) / depth
    along = P @ u
    front = (along > 0) & (along < depth)
    if not front.any():
        return float("inf")
    perp = np.linalg.norm(P[front] - along[front, None] * u, axis=1)
    return float(np.min((perp - r[front]) * depth / along[front]) / hub_radius_mm)


def sample_trial(sim: SimConfig, kin: Kinematics, camera: CameraModel, geometry: TrocarEyeConfig,
                 T_tool_cam: np.ndarray, seed: int, index: int, max_tries: int = 500) -> TrialSpec:
    """Draw trial ``index``: a trocar on the eye placed in the robot's workspace, a start pose
    ``start_distance_mm`` from the TEP with the tool axis up to ``start_axis_error_rad`` off,
    the TEP in the image and not behind the instrument (``start_view_clearance``), the
    instrument clear of the globe and the trocar, all joints inside the limits; a hand-eye error
    (the true ``T_tool_cam`` is the nominal one perturbed; the planner gets the nominal)."""
    rng = np.random.default_rng([int(seed), int(index), 7])
    eye, trocar = geometry.eye, geometry.trocar
    R_eye = eye.globe_radius_mm
    margin = np.array([1.0, 1.0, 1.0, 0.04, 0.04])
    for _ in range(max_tries):
        params = {"meridian": float(rng.uniform(0, 2 * np.pi)),
                  "axis_tilt": float(rng.uniform(0, sim.trocar_axis_tilt_rad)),
                  "tilt_direction": float(rng.uniform(0, 2 * np.pi)),
                  "roll": float(rng.uniform(0, 2 * np.pi))}
        T_et = T_eye_trocar(eye, trocar, **params)
        axis = tilt(np.array([0.0, 0.0, -1.0]), rng.uniform(0, sim.trocar_tilt_rad), rng)
        tep = np.array([rng.uniform(-sim.tep_base_xy_mm, sim.tep_base_xy_mm),
                        rng.uniform(-sim.tep_base_xy_mm, sim.tep_base_xy_mm),
                        rng.uniform(*sim.tep_base_z_mm)])
        T_bt = make_T(rotation_from_axis(axis, rng.uniform(0, 2 * np.pi)), tep)
        eye_centre = (T_bt @ invert_T(T_et))[:3, 3]
        T_docked = make_T(np.eye(3), tep)
        T_docked[:3, 2] = -axis
        q_docked = kin.inverse(T_docked)
        q_inserted = q_docked + np.array([0, 0, 3.0, 0, 0])
        if not (kin.within_limits(q_docked, margin).all() and kin.within_limits(q_inserted, margin).all()):
            continue
        T_true = perturb_transform(T_tool_cam, sim.hand_eye_translation_sigma_mm, sim.hand_eye_rotation_sigma_rad, rng)
        dist = rng.uniform(*sim.start_distance_mm)
        lateral = rng.uniform(0, min(sim.start_lateral_max_mm, 0.8 * dist))
        along = np.sqrt(dist ** 2 - lateral ** 2)
        tip = tep + axis * along + _random_unit_perp(axis, rng) * lateral
        ang = rng.uniform(0, sim.start_axis_error_rad)
        d = tilt(-axis, ang, rng)
        T_start = make_T(np.eye(3), tip)
        T_start[:3, 2] = d
        q_start = kin.inverse(T_start)
        if not kin.within_limits(q_start, margin).all():
            continue
        T_base_tool = kin.forward(q_start)
        T_base_cam = T_base_tool @ T_true
        tep_cam = (invert_T(T_base_cam) @ np.append(tep, 1.0))[:3]
        if tep_cam[2] < 10.0:
            continue
        uv = camera.project(tep_cam[None])
        if not camera.in_image(uv, sim.image_margin_px)[0]:
            continue
        if view_clearance(invert_T(T_true), tep_cam, 0.5 * trocar.hub_diameter_mm,
                          sim.contact.shaft_mm) < sim.start_view_clearance:
            continue  # the instrument hides the TEP (or most of the hub around it) from the camera
        clearance = R_eye + sim.min_start_clearance_mm
        if (np.linalg.norm(tip - eye_centre) < clearance or np.linalg.norm(T_base_cam[:3, 3] - eye_centre) < clearance
                or segment_sphere_distance(tip, tep, eye_centre) < R_eye + 0.5 * trocar.height_above_sclera_mm):
            continue
        if np.linalg.norm(tip - tep) < trocar.hub_diameter_mm:
            continue
        if not ContactMonitor(geometry, T_et, shaft_mm=sim.contact.shaft_mm).clear_at(invert_T(T_bt) @ T_base_tool):
            continue  # the instrument's shaft already touches the eye or the trocar
        return TrialSpec(
            index=index, seed=seed, T_base_trocar0=T_bt, T_eye_trocar=T_et, eye_params=params,
            q_start=q_start, q_docked=q_docked, T_tool_cam_true=T_true, T_tool_cam_calib=np.asarray(T_tool_cam, float),
            motion_dir=_random_direction(rng),
            motion_amplitude_mm=float(rng.uniform(0, sim.trocar_motion_amplitude_mm)),
            motion_period_s=float(rng.uniform(*sim.trocar_motion_period_s)),
            motion_phase=float(rng.uniform(0, 2 * np.pi)),
            start_distance_mm=float(dist), start_axis_error_rad=float(ang))
    raise RuntimeError(f"trial {index}: no valid start pose in {max_tries} draws (check the sim ranges)")
