"""The simulated instrument vs the eye and the trocar (colibri_dock.sim.contact): an insertion
through the lumen touches nothing, a tip beside it hits the hub or the sclera with the right
penetration depth, levering along a wrong axis is a lumen-push violation."""

import numpy as np
import pytest

from blender_assets.instrument_dims import SHAFT_DIAMETER_MM, TIP_DIAMETER_MM
from colibri_core.eye import T_eye_trocar
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import make_T
from colibri_dock.config import DockConfig
from colibri_dock.sim.contact import ContactMonitor, instrument_spheres
from colibri_dock.sim.trial import run_simulation

GEO = load_trocar_config()
T_ET = T_eye_trocar(GEO.eye, GEO.trocar, meridian=0.3)   # the axis along the scleral normal
DOWN = np.diag([1.0, -1.0, -1.0])                         # tool +Z = -trocar Z (into the eye)


def _pose(tip, direction=None):
    T = make_T(DOWN, np.asarray(tip, float))
    if direction is not None:
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        x = np.cross([0.0, 1.0, 0.0], d)
        x /= np.linalg.norm(x)
        T[:3, :3] = np.column_stack([x, np.cross(d, x), d])
    return T


def _descend(monitor, xy, z_from=1.0, z_to=-2.0, steps=60):
    for i, z in enumerate(np.linspace(z_from, z_to, steps)):
        monitor.update(i / 30, _pose([xy[0], xy[1], z]), "approach")
    return monitor.record


def test_instrument_spheres_cover_the_tip_and_the_shaft():
    s, r = instrument_spheres(shaft_mm=10.0)
    assert s[0] - r[0] == pytest.approx(0.0)                 # the first sphere's front is the tip apex
    assert r[0] == pytest.approx(TIP_DIAMETER_MM / 2) and r[-1] == pytest.approx(SHAFT_DIAMETER_MM / 2)
    assert np.all(np.diff(s) > 0) and np.max(np.diff(s)) <= 0.2 + 1e-9 and s[-1] == pytest.approx(10.0)


def test_straight_insertion_through_the_lumen_touches_nothing():
    rec = _descend(ContactMonitor(GEO, T_ET), (0.0, 0.0))
    assert rec.checks == [] and rec.body is None and rec.max_penetration_mm == 0.0
    assert rec.max_lumen_push_mm == 0.0   # at 2 mm deep the taper (0.55 mm there) is still inside the lumen


def test_entry_at_the_rim_inside_the_lumen_is_a_push_not_a_contact():
    rec = _descend(ContactMonitor(GEO, T_ET), (0.3, 0.0))
    assert rec.checks == []
    assert rec.max_lumen_push_mm == pytest.approx(0.3 + 0.275 - 0.325, abs=0.03)  # the taper at the entry plane


def test_tip_beside_the_lumen_hits_the_hub_with_its_depth():
    mon = ContactMonitor(GEO, T_ET)
    rec = _descend(mon, (0.6, 0.0), z_to=-0.2, steps=40)
    assert rec.checks == ["trocar_contact"] and rec.body == "hub" and rec.first_stage == "approach"
    assert rec.max_penetration_mm == pytest.approx(0.2, abs=0.01)    # the apex 0.2 mm below the top face
    assert not mon.entered


def test_tip_pressed_into_the_sclera_beside_the_trocar():
    rec = _descend(ContactMonitor(GEO, T_ET), (4.0, 0.0), z_from=0.5, z_to=-2.5, steps=80)
    R, h = GEO.eye.globe_radius_mm, GEO.trocar.height_above_sclera_mm
    expected = R - np.hypot(4.0, R + h - 2.5)   # the apex's depth inside the globe
    assert rec.checks == ["eye_contact"] and rec.body == "globe"
    assert rec.max_penetration_mm == pytest.approx(expected, abs=0.01)


def test_wrong_axis_insertion_levers_the_lumen_wall():
    mon = ContactMonitor(GEO, T_ET, max_lumen_push_mm=0.5)
    d = np.array([np.sin(np.radians(40)), 0.0, -np.cos(np.radians(40))])   # 40 deg off the trocar axis
    for i, depth in enumerate(np.linspace(-0.5, 2.0, 40)):
        mon.update(i / 30, _pose(d * depth, d), "insert")
    rec = mon.record
    assert mon.entered and rec.checks == ["lumen_push"] and rec.body is None
    rt = TIP_DIAMETER_MM / 2   # the tip's end sphere, centred rt behind the apex
    assert rec.max_lumen_push_mm == pytest.approx((2.0 - rt) * np.sin(np.radians(40)) + rt - 0.325, abs=0.01)


def test_clear_at_a_start_pose_and_not_at_a_touching_one():
    mon = ContactMonitor(GEO, T_ET)
    assert mon.clear_at(_pose([1.0, 2.0, 8.0]))
    assert not mon.clear_at(_pose([0.6, 0.0, -0.1]))


@pytest.mark.parametrize("index", [85, 152])
def test_eye_motion_pushes_the_lumen_wall_unless_the_rays_have_a_motion_floor(index):
    """Two trials of the 200-trial benchmark (seed 2024) whose eye motion made the triangulated
    depth ~1.5 mm wrong: the tip, on the camera ray at the wrong depth, went down the cannula 0.6 mm
    off its axis (lumen_push): the contact model sees it. The rays' motion floor
    (depth.point_motion_mm, off by default: it trusts a biased hub more, configs/dock/default.yaml)
    keeps the fused depth on the hub's, and the same trial docks."""
    cfg = DockConfig()
    pushed = run_simulation(cfg, trials=1, seed=2024, perception="noisy", first_index=index)[0]
    assert "lumen_push" in pushed.violations and pushed.contact["max_lumen_push_mm"] > 0.5
    cfg.depth.point_motion_mm = 0.05
    docked = run_simulation(cfg, trials=1, seed=2024, perception="noisy", first_index=index)[0]
    assert docked.success and not docked.violations and docked.inside_lateral_max_mm < 0.25
