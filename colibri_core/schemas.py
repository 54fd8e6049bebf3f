"""Typed schemas of the shared configs: ``configs/trocar_23g.yaml`` and ``configs/robot.yaml``.

Per-command configs (``configs/gen``, ``configs/train``, ``configs/dock``) have their schemas
in their own packages; they all load through :mod:`colibri_core.config`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, model_validator

from colibri_core.config import StrictModel, default_config_path, load_config

PosMM = Annotated[float, Field(gt=0, le=100)]


class TrocarGeometry(StrictModel):
    """A valved trocar cannula; TEP = centre of the entry opening on top of the hub."""

    name: str = "23G valved trocar"
    gauge: int = Field(23, ge=18, le=30)
    hub_diameter_mm: PosMM = 2.0
    hub_height_mm: PosMM = 1.1
    collar_diameter_mm: PosMM = 2.6
    collar_height_mm: PosMM = 0.25
    cannula_outer_diameter_mm: PosMM = 0.75
    cannula_inner_diameter_mm: PosMM = 0.65
    cannula_length_mm: PosMM = 3.6
    lumen_diameter_mm: PosMM = 0.65

    @model_validator(mode="after")
    def _consistent(self) -> TrocarGeometry:
        if self.cannula_inner_diameter_mm >= self.cannula_outer_diameter_mm:
            raise ValueError("cannula_inner_diameter_mm must be < cannula_outer_diameter_mm")
        if self.lumen_diameter_mm >= self.hub_diameter_mm:
            raise ValueError("lumen_diameter_mm must be < hub_diameter_mm")
        if self.collar_diameter_mm < self.hub_diameter_mm:
            raise ValueError("collar_diameter_mm must be >= hub_diameter_mm")
        return self

    @property
    def height_above_sclera_mm(self) -> float:
        """Distance from the scleral surface (collar bottom) to the TEP."""
        return self.collar_height_mm + self.hub_height_mm


class EyeGeometry(StrictModel):
    """A human eye globe, the cornea and the trocar placement rule of the paper."""

    globe_diameter_mm: float = Field(24.0, ge=15, le=35)
    limbus_radius_mm: float = Field(5.75, gt=2, le=8)
    cornea_radius_of_curvature_mm: float = Field(7.8, gt=5, le=12)
    iris_radius_mm: float = Field(5.6, gt=2, le=8)
    pupil_radius_mm: float = Field(1.8, gt=0.5, le=5)
    trocar_posterior_to_limbus_mm: float = Field(3.5, ge=0, le=8)

    @property
    def globe_radius_mm(self) -> float:
        return self.globe_diameter_mm / 2.0


class TrocarEyeConfig(StrictModel):
    trocar: TrocarGeometry = TrocarGeometry()
    eye: EyeGeometry = EyeGeometry()


def load_trocar_config(path: str | Path | None = None) -> TrocarEyeConfig:
    return load_config(path or default_config_path("trocar_23g.yaml"), TrocarEyeConfig)


Interval = tuple[float, float]


class AxisLimits(StrictModel):
    x_mm: Interval = (-15.0, 15.0)
    y_mm: Interval = (-15.0, 15.0)
    z_mm: Interval = (-10.0, 25.0)
    a_rad: Interval = (-0.5, 0.5)
    b_rad: Interval = (-0.5, 0.5)

    @model_validator(mode="after")
    def _ordered(self) -> AxisLimits:
        for name in ("x_mm", "y_mm", "z_mm", "a_rad", "b_rad"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name}: lower limit must be < upper limit")
        return self

    def as_arrays(self):
        import numpy as np

        lims = np.array([self.x_mm, self.y_mm, self.z_mm, self.a_rad, self.b_rad], dtype=float)
        return lims[:, 0], lims[:, 1]


class AxisRates(StrictModel):
    translation: float = Field(gt=0, le=1000)
    tilt: float = Field(gt=0, le=100)


class RobotConfig(StrictModel):
    """The 5-DoF micromanipulator: X, Y, Z (prismatic, insertion) translations in mm and two
    tilts A (about base X) and B (about the tilted Y) in rad. See :mod:`colibri_core.kinematics`."""

    model: str = "colibri-sim-5dof"
    limits: AxisLimits = AxisLimits()
    max_velocity: AxisRates = AxisRates(translation=4.0, tilt=0.35)  # mm/s, rad/s
    max_acceleration: AxisRates = AxisRates(translation=40.0, tilt=4.0)  # mm/s^2, rad/s^2
    encoder_resolution_nm: float = Field(50.0, gt=0, le=10000)
    encoder_resolution_urad: float = Field(5.0, gt=0, le=10000)
    settling_time_s: float = Field(0.05, ge=0, le=5)
    position_tolerance_mm: float = Field(0.002, gt=0, le=1)
    tilt_tolerance_rad: float = Field(2e-5, gt=0, le=0.1)
    tool_tip_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home_position: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


def load_robot_config(path: str | Path | None = None) -> RobotConfig:
    return load_config(path or default_config_path("robot.yaml"), RobotConfig)
