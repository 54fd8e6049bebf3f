"""The trocar model fit (colibri_dock/perception/trocar_fit.py): recovers the pose from a seed on
images whose truth is known, refuses what it cannot see, and is what the learned perception
reports when it holds."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.rotations import rotation_from_axis
from colibri_core.schemas import TrocarGeometry
from colibri_dock.perception.trocar_fit import TrocarFitConfig, fit_trocar, mirror_axis

K = np.array([[1812.4, 0.0, 646.2], [0.0, 1809.7, 357.9], [0.0, 0.0, 1.0]])
CAMERA = CameraModel(K, 1280, 720, np.array([-0.085, 0.21, 0.0004, -0.0006, 0.0]))


def _tilted(axis: np.ndarray, deg: float, towards: np.ndarray) -> np.ndarray:
    """``axis`` tilted by ``deg`` in the plane spanned with ``towards``."""
    t = towards - (towards @ axis) * axis
    t /= np.linalg.norm(t)
    a = np.cos(np.radians(deg)) * axis + np.sin(np.radians(deg)) * t
    return a / np.linalg.norm(a)


def _circle(R, t, r, z, n=180):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    p = np.stack([r * np.cos(phi), r * np.sin(phi), np.full(n, z)], 1)
    return CAMERA.project(p @ R.T + t)


def _draw_trocar(R: np.ndarray, t: np.ndarray, seed: int = 0, collar: int = 95) -> np.ndarray:
    """A synthetic frame: sclera-like background, the collar, the hub wall, the top face and the dark
    lumen painted back to front (exact projections, 4x supersampled), plus sensor noise. ``collar``:
    its shade (150: the background's, no collar edge)."""
    S = 4
    img = np.full((720 * S, 1280 * S), 150, np.uint8)

    def poly(uv, value):
        pts = np.round((uv + 0.5) * S - 0.5).astype(np.int32)
        cv2.fillPoly(img, [cv2.convexHull(pts)], int(value))

    poly(_circle(R, t, 1.3, -1.1), collar)                                   # collar top
    wall = np.concatenate([_circle(R, t, 1.0, -1.1), _circle(R, t, 1.0, -0.08)])
    poly(wall, 60)                                                          # the hub wall (its hull)
    poly(_circle(R, t, 0.96, -0.04), 215)                                   # the top face
    poly(_circle(R, t, 0.325, 0.0), 20)                                     # the dark lumen
    small = cv2.resize(img, (1280, 720), interpolation=cv2.INTER_AREA).astype(np.float32)
    small += np.random.default_rng(seed).normal(0, 3.0, small.shape)
    g = np.clip(small, 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def _pose(view_deg: float, azimuth: float, distance: float = 48.0, tep_px=(700.0, 330.0)):
    ray = CAMERA.unproject(np.array([tep_px]))[0]
    t = ray * distance
    # the axis makes view_deg with the line of sight (towards the camera)
    up = -ray
    side = np.cross(up, [0.0, 1.0, 0.0])
    side = np.cos(azimuth) * side + np.sin(azimuth) * np.cross(up, side)
    axis = _tilted(up, view_deg, side)
    return rotation_from_axis(axis), t


@pytest.mark.parametrize("view_deg,azimuth", [(25.0, 0.3), (15.0, 2.0), (35.0, 4.0)])
def test_fit_recovers_the_pose_from_a_seed_10_deg_and_2_px_off(view_deg, azimuth):
    R, t = _pose(view_deg, azimuth)
    rgb = _draw_trocar(R, t)
    axis = R[:, 2]
    seed_axis = _tilted(axis, 10.0, np.cross(axis, [0.3, 0.5, 0.8]))
    tep_px = CAMERA.project(t[None])[0]
    r = fit_trocar(rgb, CAMERA, tep_px + [1.5, -1.2], seed_axis, float(np.linalg.norm(t)) * 1.03)
    assert r.ok, r.reason
    err = np.degrees(np.arccos(np.clip(r.axis_cam @ axis, -1, 1)))
    assert err < 1.0
    assert np.linalg.norm(r.tep_px - tep_px) < 0.3
    assert abs(np.linalg.norm(r.tep_cam_mm) - np.linalg.norm(t)) < 0.02 * np.linalg.norm(t)
    assert r.axis_std_deg < 0.4 and r.confidence > 0.3
    assert r.hub_major_px == pytest.approx(2.0 * CAMERA.fx / np.linalg.norm(t), rel=0.05)


def test_fit_refuses_an_image_without_a_trocar():
    R, t = _pose(25.0, 0.3)
    rgb = np.random.default_rng(1).integers(100, 160, (720, 1280, 3), dtype=np.uint8)
    r = fit_trocar(rgb, CAMERA, CAMERA.project(t[None])[0], R[:, 2], float(np.linalg.norm(t)))
    assert not r.ok and r.reason


def test_fit_refuses_degenerate_seeds():
    R, t = _pose(25.0, 0.3)
    rgb = _draw_trocar(R, t)
    tep = CAMERA.project(t[None])[0]
    assert not fit_trocar(rgb, CAMERA, tep, R[:, 2], float("nan")).ok
    assert not fit_trocar(rgb, CAMERA, tep, np.array([np.nan, 0, 1.0]), 48.0).ok
    # a hub too small to trust (far away in a quarter-size image)
    small = cv2.resize(rgb, (320, 180), interpolation=cv2.INTER_AREA)
    r = fit_trocar(small, CAMERA, (tep + 0.5) / 4 - 0.5, R[:, 2], float(np.linalg.norm(t)),
                   cfg=TrocarFitConfig(min_major_px=30.0))
    assert not r.ok


def test_mirror_axis_is_the_reflection_about_the_line_of_sight():
    t = np.array([1.0, -2.0, 50.0])
    a = _tilted(-t / np.linalg.norm(t), 20.0, np.array([1.0, 0.0, 0.0]))
    m = mirror_axis(a, t)
    v = t / np.linalg.norm(t)
    assert m @ v == pytest.approx(a @ v)           # same angle to the line of sight
    assert np.linalg.norm(m) == pytest.approx(1.0)
    assert np.degrees(np.arccos(m @ a)) == pytest.approx(40.0, abs=1e-6)


def test_fit_handles_another_trocar_geometry():
    g = TrocarGeometry().model_copy(update={"hub_diameter_mm": 2.0})
    R, t = _pose(25.0, 1.0)
    rgb = _draw_trocar(R, t)
    r = fit_trocar(rgb, CAMERA, CAMERA.project(t[None])[0], R[:, 2], float(np.linalg.norm(t)), trocar=g)
    assert r.ok, r.reason


def test_refine_only_tracks_a_moved_trocar_from_the_last_fit():
    R, t = _pose(25.0, 0.3)
    first = fit_trocar(_draw_trocar(R, t), CAMERA, CAMERA.project(t[None])[0], R[:, 2], float(np.linalg.norm(t)))
    assert first.ok
    t2 = t + [0.05, -0.03, 0.4]                      # the next frame: moved a little
    rgb2 = _draw_trocar(R, t2, seed=3)
    tep2 = CAMERA.project(t2[None])[0]
    r = fit_trocar(rgb2, CAMERA, tep2 + [0.8, 0.5], first.axis_cam, float(np.linalg.norm(first.tep_cam_mm)),
                   refine_only=True)
    assert r.ok, r.reason
    assert np.linalg.norm(r.tep_px - tep2) < 0.3
    assert np.degrees(np.arccos(np.clip(r.axis_cam @ R[:, 2], -1, 1))) < 1.0


class _TrueDetector:
    """The TEP detector's interface, answering the true TEP (confidence 0.9)."""

    expected_size = None

    def __init__(self, tep_px):
        self.tep_px = np.asarray(tep_px, float)

    def __call__(self, rgb):
        from colibri_infer.tep_detector import TepResult

        return TepResult(self.tep_px.copy(), 0.9, None, True)


class _OffAxisRegressor:
    """The axis regressor's interface, answering the true axis tilted by 8 deg; counts its calls."""

    def __init__(self, axis):
        self.axis = _tilted(np.asarray(axis, float), 8.0, np.array([0.2, 0.9, 0.1]))
        self.calls = 0

    def __call__(self, rgb, tep_px, camera):
        from colibri_infer.axis_regressor import AxisResult

        self.calls += 1
        return AxisResult(self.axis.copy(), rotation_from_axis(self.axis), 0.8)


def test_learned_perception_reports_the_fit_and_seeds_it_from_the_network_every_nth_frame():
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception

    R, t = _pose(25.0, 0.3)
    rgb = _draw_trocar(R, t)
    tep = CAMERA.project(t[None])[0]
    reg = _OffAxisRegressor(R[:, 2])
    cfg = LearnedPerceptionConfig(filter_frames=1, tracking=False, measure_tip=False, fit={"net_every": 3})
    p = LearnedPerception(CAMERA, TrocarGeometry(), _TrueDetector(tep), reg, cfg)
    ests = [p.process(frame=Frame(rgb, i / 30, i), now=i / 30) for i in range(4)]
    assert all(e.found and e.extra["axis_source"] == "fit" for e in ests)
    for e in ests:
        assert np.degrees(np.arccos(np.clip(e.axis_cam @ R[:, 2], -1, 1))) < 1.0     # not the network's 8 deg
        assert e.hub_major_px == pytest.approx(2.0 * CAMERA.fx / np.linalg.norm(t), rel=0.05)
    assert reg.calls == 2            # frames 0 and 3 seed from the network, 1 and 2 from the last fit
    assert p.fit_counts == {"fit": 4, "fit_weak": 0, "net": 0}
    # the fit off: the network's axis is what comes out
    p2 = LearnedPerception(CAMERA, TrocarGeometry(), _TrueDetector(tep), _OffAxisRegressor(R[:, 2]),
                           LearnedPerceptionConfig(filter_frames=1, tracking=False, measure_tip=False,
                                                   measure_hub=False, fit={"enabled": False}))
    e = p2.process(frame=Frame(rgb, 0.0, 0), now=0.0)
    assert e.extra["axis_source"] == "net"
    assert np.degrees(np.arccos(np.clip(e.axis_cam @ R[:, 2], -1, 1))) == pytest.approx(8.0, abs=0.01)


def test_a_held_fit_outranks_the_network_in_the_axis_filter():
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception

    R, t = _pose(25.0, 0.3)
    rgb = _draw_trocar(R, t)
    blank = np.full_like(rgb, 150)              # the fit finds nothing there; the (fake) detector still does
    tep = CAMERA.project(t[None])[0]
    reg = _OffAxisRegressor(R[:, 2])
    cfg = LearnedPerceptionConfig(filter_frames=3, tracking=False, measure_tip=False, measure_hub=False)
    p = LearnedPerception(CAMERA, TrocarGeometry(), _TrueDetector(tep), reg, cfg)
    out = [p.process(frame=Frame(img, i / 30, i), now=i / 30) for i, img in enumerate([rgb, blank, blank, blank,
                                                                                          blank])]
    src = [e.extra["axis_source"] for e in out]
    assert src == ["fit", "net", "net", "net", "net"]
    err = [np.degrees(np.arccos(np.clip(e.axis_cam @ R[:, 2], -1, 1))) for e in out]
    assert max(err[:3]) < 1.0           # within the window the held fit is what comes out ...
    assert err[3] == pytest.approx(8.0, abs=0.05)   # ... after it, the network's axis


def test_a_fit_without_the_tilts_evidence_is_weak_and_gives_the_axis_in_place_of_the_network():
    from colibri_dock.cameras.base import Frame
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception

    R, t = _pose(25.0, 0.3)
    rgb = _draw_trocar(R, t, collar=150)          # the collar in the sclera's shade: no tilt cue there
    tep = CAMERA.project(t[None])[0]
    seed = _OffAxisRegressor(R[:, 2]).axis
    r = fit_trocar(rgb, CAMERA, tep, seed, float(np.linalg.norm(t)))
    assert not r.ok and r.weak and r.reason.startswith("weak collar edge"), r.reason

    def run(weak_axis: bool):
        cfg = LearnedPerceptionConfig(filter_frames=1, tracking=False, measure_tip=False,
                                      fit={"weak_axis": weak_axis})
        p = LearnedPerception(CAMERA, TrocarGeometry(), _TrueDetector(tep), _OffAxisRegressor(R[:, 2]), cfg)
        e = p.process(frame=Frame(rgb, 0.0, 0), now=0.0)
        return e, p.fit_counts, np.degrees(np.arccos(np.clip(e.axis_cam @ R[:, 2], -1, 1)))

    e, counts, err = run(True)
    assert e.extra["axis_source"] == "fit_weak" and counts == {"fit": 0, "fit_weak": 1, "net": 0}
    assert e.extra["fit"]["weak"] and not e.extra["fit"]["ok"]
    assert err < 4.0                                              # the network's seed: 8 deg
    assert np.allclose(e.tep_px, tep)                             # the TEP stays the detector's
    assert e.confidence == pytest.approx(0.8)                     # at the network's confidence
    e, counts, err = run(False)
    assert e.extra["axis_source"] == "net" and err == pytest.approx(8.0, abs=0.01)


def test_a_fit_off_the_trocar_is_not_weak():
    R, t = _pose(25.0, 0.3)
    rgb = _draw_trocar(R, t)
    tep = CAMERA.project(t[None])[0]
    small = cv2.resize(rgb, (320, 180), interpolation=cv2.INTER_AREA)     # the hub too small to trust at all
    r = fit_trocar(small, CAMERA, (tep + 0.5) / 4 - 0.5, R[:, 2], float(np.linalg.norm(t)),
                   cfg=TrocarFitConfig(min_major_px=30.0))
    assert not r.ok and not r.weak and "too small" in r.reason, r.reason
