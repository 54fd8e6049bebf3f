"""The shared 5-DoF kinematic model and the eye/trocar placement geometry."""

import numpy as np
import pytest

from colibri_core.eye import T_eye_trocar, limbus_polar_angle, scleral_point
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import angle_between_axes
from colibri_core.schemas import RobotConfig, load_trocar_config


def test_forward_inverse_round_trip_and_conventions():
    k = Kinematics(RobotConfig(tool_tip_offset_mm=(0.3, -0.2, 12.0)))
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(k.q_min, k.q_max)
        np.testing.assert_allclose(k.inverse(k.forward(q)), q, atol=1e-9)
    k0 = Kinematics(RobotConfig())
    T = k0.forward([0, 0, 5.0, 0, 0])
    np.testing.assert_allclose(T[:3, 3], [0, 0, 5.0])  # +z moves the tip along base +Z at zero tilt
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    T_tilt = k0.forward([0, 0, 2.0, 0.2, 0])
    np.testing.assert_allclose(T_tilt[:3, 3], 2.0 * T_tilt[:3, 2])  # insertion is along tool +Z


def test_limits_quantize_and_min_time():
    k = Kinematics(RobotConfig())
    assert k.within_limits(k.q_min).all() and not k.within_limits(k.q_max + 1e-3).any()
    q = np.array([1.23456789, 0, 0, 0.0123456789, 0])
    qq = k.quantize(q)
    assert abs(qq[0] - q[0]) <= 25e-6 and abs(qq[3] - q[3]) <= 2.5e-6
    v, a = k.v_max[0], k.a_max[0]
    long_move = 10.0  # mm: cruise phase reached
    assert k.min_time(np.zeros(5), [long_move, 0, 0, 0, 0]) == pytest.approx(long_move / v + v / a)
    short = 0.1
    assert k.min_time(np.zeros(5), [short, 0, 0, 0, 0]) == pytest.approx(2 * np.sqrt(short / a))


def test_trocar_placement_on_eye():
    te = load_trocar_config()
    eye, trocar = te.eye, te.trocar
    p, n = scleral_point(eye, meridian=0.4)
    assert np.linalg.norm(p) == pytest.approx(eye.globe_radius_mm)
    arc = (np.arccos(n[2]) - limbus_polar_angle(eye)) * eye.globe_radius_mm
    assert arc == pytest.approx(3.5)  # 3.5 mm posterior to the limbus along the sclera
    T = T_eye_trocar(eye, trocar, meridian=0.4)
    np.testing.assert_allclose(T[:3, 2], n, atol=1e-12)  # untilted: axis = outward normal
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(eye.globe_radius_mm + trocar.height_above_sclera_mm)
    T_t = T_eye_trocar(eye, trocar, meridian=0.4, axis_tilt=0.2, tilt_direction=1.0)
    assert angle_between_axes(T_t[:3, 2], n) == pytest.approx(0.2)
    assert np.linalg.det(T_t[:3, :3]) == pytest.approx(1.0)
