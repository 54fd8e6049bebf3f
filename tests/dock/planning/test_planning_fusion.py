"""Depth: hub-size monocular depth, ray triangulation and fusion; the noisy perception model."""

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import make_T
from colibri_dock.config import NoisyPerceptionConfig
from colibri_dock.perception.base import FrameTruth
from colibri_dock.perception.geometry import hub_depth, hub_major_px
from colibri_dock.perception.noisy import NoisyPerception
from colibri_dock.planning.fusion import TepPointEstimator

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))


@pytest.mark.parametrize("p,axis", [((3.0, 2.0, 45.0), (0.2, -0.3, -0.9)), ((-8.0, 4.0, 30.0), (0.5, 0.1, -0.8)),
                                    ((0.0, 0.0, 70.0), (0.0, 0.0, -1.0))])
def test_hub_depth_inverts_the_projected_rim(p, axis):
    p, axis = np.array(p), np.array(axis) / np.linalg.norm(axis)
    major = hub_major_px(CAM, p, axis, 2.0)
    assert major == pytest.approx(2.0 * CAM.fx / np.linalg.norm(p), rel=0.1)  # ~ f D / distance (off-axis: larger)
    px = CAM.project(p[None])[0]
    assert hub_depth(CAM, px, axis, major, 2.0, iterations=2) == pytest.approx(np.linalg.norm(p), abs=0.01)


def test_ray_triangulation_needs_baseline_and_gates_outliers():
    rng = np.random.default_rng(0)
    tep = np.array([1.0, -2.0, 10.0])
    est = TepPointEstimator(mode="ray", ray_sigma_rad=1e-3)
    # camera centres spread over 8 mm: triangulation converges
    for i in range(40):
        c = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), -35.0])
        u = tep - c + rng.normal(0, 0.01, 3)
        est.add(i * 0.03, c, u)
    assert np.linalg.norm(est.estimate.point - tep) < 0.05
    assert est.estimate.along_std_mm < 0.1
    n_before = est.estimate.n
    assert not est.add(2.0, np.array([0.0, 0.0, -35.0]), tep + np.array([2.0, 0, 0]) - np.array([0, 0, -35.0]))
    assert est.rejected == 1 and est.estimate.n == n_before
    # parallel rays only: the depth stays unknown (large std) in ray mode ...
    par = TepPointEstimator(mode="ray")
    for i in range(20):
        par.add(i * 0.03, np.array([0.0, 0.0, -35.0]), tep - np.array([0.0, 0.0, -35.0]))
    assert par.estimate.along_std_mm > 1.0
    # ... and is fixed by the hub distance in fused mode
    fused = TepPointEstimator(mode="fused", hub_rel_sigma=0.01)
    c = np.array([0.0, 0.0, -35.0])
    for i in range(20):
        fused.add(i * 0.03, c, tep - c, distance=np.linalg.norm(tep - c) * (1 + rng.normal(0, 0.01)))
    assert np.linalg.norm(fused.estimate.point - tep) < 0.3 and fused.estimate.along_std_mm < 0.2


def test_a_depth_not_yet_known_gates_only_across_the_rays():
    """No hub size, rays from one direction: the estimate sits at the prior distance on the ray. A
    camera that turns sees the TEP from another angle; its ray misses that guess by millimetres yet
    is the measurement that fixes the depth (renders: every frame of a defocused start was rejected,
    5 at a time, and the planner paused). A ray off the point across the known direction is still
    an outlier."""
    tep = np.array([1.0, -2.0, 10.0])
    est = TepPointEstimator(mode="fused", ray_sigma_rad=1e-3, prior_distance_mm=40.0)
    c0 = np.array([0.0, 0.0, -35.0])
    for i in range(6):
        assert est.add(i * 0.1, c0, tep - c0)
    assert est.estimate.along_std_mm > 5.0
    # 10 deg around the TEP: the new ray passes ~1 mm from the prior-distance guess
    c1 = tep + 45.0 * np.array([np.sin(0.17), 0.0, -np.cos(0.17)])
    assert est.add(0.6, c1, tep - c1) and est.rejected == 0
    assert np.linalg.norm(est.estimate.point - tep) < 0.05
    # now known: a ray 1 mm beside the point is rejected
    assert not est.add(0.7, c1, tep + np.array([0.0, 1.0, 0.0]) - c1)
    assert est.rejected == 1


def test_window_forgets_old_rays_so_a_moved_trocar_is_followed():
    est = TepPointEstimator(mode="fused", window_s=1.0)
    c = np.array([0.0, 0.0, -35.0])
    for i in range(60):
        t = i * 0.05
        tep = np.array([0.0, 0.0, 10.0]) if t < 1.5 else np.array([0.5, 0.0, 10.0])
        est.add(t, c + np.array([np.sin(i), np.cos(i), 0.0]), tep - c - np.array([np.sin(i), np.cos(i), 0]),
                distance=float(np.linalg.norm(tep - c)))
    assert abs(est.estimate.point[0] - 0.5) < 0.05


def test_noisy_perception_latency_dropouts_and_noise():
    geo = load_trocar_config()
    cfg = NoisyPerceptionConfig(latency_s=0.1, latency_jitter_s=0.0, dropout_prob=0.2, occlusion_rate_hz=0.0,
                                outlier_prob=0.0, tep_sigma_px=2.0)
    p = NoisyPerception(CAM, geo.trocar, cfg, seed=1)
    T = make_T(np.eye(3), [1.0, 0.5, 45.0])
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # trocar +Z towards the camera
    true_px = CAM.project(T[:3, 3][None])[0]
    out, errs = [], []
    for i in range(600):
        now = i / 30
        e = p.process(truth=FrameTruth(now, T, frame_index=i), now=now)
        if e is not None:
            assert now - e.timestamp == pytest.approx(0.1, abs=1e-6)  # released after the latency
            out.append(e.found)
            if e.found:
                errs.append(e.tep_px - true_px)
    assert p.process(now=0.0) is None
    assert 0.12 < 1 - np.mean(out) < 0.28  # dropouts ~ 20 %
    assert np.std(np.asarray(errs), axis=0) == pytest.approx([2.0, 2.0], rel=0.2)


def test_depth_window_keeps_the_alignment_baseline_through_a_parallax_free_approach():
    """Round-1 failure of ray-only depth: the approach moves the camera along its own TEP ray (no
    parallax) and the 3 s window forgot the wide-baseline alignment rays. ``depth_window_s`` keeps
    their depth information (along the newest ray) while the lateral position follows new rays."""
    tep = np.array([0.0, 0.0, 10.0])

    def run(depth_window_s, shift):
        rng = np.random.default_rng(1)
        est = TepPointEstimator(mode="ray", window_s=1.0, ray_sigma_rad=1e-3, depth_window_s=depth_window_s)
        t = 0.0
        for _ in range(30):  # alignment: camera centres spread over 8 mm
            c = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), -35.0])
            est.add(t, c, tep - c + rng.normal(0, 0.01, 3))
            t += 0.03
        c0 = np.array([1.0, 0.5, -35.0])
        for k in range(90):  # approach: the camera slides along its ray towards the (moved) TEP
            c = c0 + (tep + shift - c0) * (0.5 * k / 90)
            est.add(t, c, tep + shift - c + rng.normal(0, 0.005, 3))
            t += 0.03
        return est.estimate, (tep + shift - c) / np.linalg.norm(tep + shift - c)

    (kept, _), (forgot, _) = run(20.0, np.zeros(3)), run(None, np.zeros(3))
    assert kept.along_std_mm < 0.2 and forgot.along_std_mm > 0.5  # 6x: the baseline is gone
    assert np.linalg.norm(forgot.point - tep) > 1.0
    assert np.linalg.norm(kept.point - tep) < 0.1
    # the trocar moved 0.1 mm sideways after the alignment: the lateral position follows the new rays
    moved, u = run(20.0, np.array([0.1, 0.0, 0.0]))
    err = moved.point - (tep + np.array([0.1, 0.0, 0.0]))
    assert np.linalg.norm(err - (err @ u) * u) < 0.02


def test_hub_bias_floor_keeps_the_fused_depth_honest():
    """A hub fit biased by +3 % on one view: per-frame independence claims a depth std far below
    the bias; the bias floor (hub_bias_rel_sigma) keeps the std at the bias level, so the planner's
    margins stay real."""
    tep = np.array([0.0, 0.0, 10.0])
    c = np.array([0.0, 0.0, -35.0])
    rho = float(np.linalg.norm(tep - c))
    rng = np.random.default_rng(3)
    results = {}
    for bias_sigma in (0.0, 0.03):
        est = TepPointEstimator(mode="fused", hub_rel_sigma=0.02, hub_bias_rel_sigma=bias_sigma, window_s=10.0)
        for i in range(300):
            est.add(i / 30, c, tep - c, distance=rho * 1.03 * (1 + rng.normal(0, 0.02)))
        results[bias_sigma] = est.estimate
    err = abs(results[0.0].point[2] - tep[2])
    assert err == pytest.approx(0.03 * rho, rel=0.15)             # the bias is not averaged away ...
    assert results[0.0].along_std_mm < 0.1 * err                 # ... but independence claims it was
    assert results[0.03].along_std_mm == pytest.approx(0.03 * rho, rel=0.05)  # the floor: the bias level
    assert abs(results[0.03].point[2] - tep[2]) < 2 * results[0.03].along_std_mm


@pytest.mark.parametrize("mean", [0.0, 0.011])
def test_noisy_hub_model_has_a_per_trial_bias(mean):
    geo = load_trocar_config()
    cfg = NoisyPerceptionConfig(latency_s=0.0, latency_jitter_s=0.0, dropout_prob=0.0, occlusion_rate_hz=0.0,
                                outlier_prob=0.0, hub_sigma_px=0.0, hub_rel_sigma=0.0, hub_bias_rel_sigma=0.01,
                                hub_bias_rel_mean=mean)
    T = make_T(np.eye(3), [1.0, 0.5, 45.0])
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    from colibri_dock.perception.oracle import OraclePerception

    truth = OraclePerception(CAM, geo.trocar).process(truth=FrameTruth(0.0, T, frame_index=0), now=0.0).hub_major_px
    ratios = []
    for seed in range(40):
        p = NoisyPerception(CAM, geo.trocar, cfg, seed=seed)
        es = [p.process(truth=FrameTruth(i / 30, T, frame_index=i), now=i / 30) for i in range(5)]
        r = [e.hub_major_px / truth for e in es if e is not None and e.found]
        assert np.ptp(r) < 1e-9          # one bias for the whole trial ...
        ratios.append(r[0] - 1.0)
    assert 0.005 < np.std(ratios) < 0.02  # ... drawn per trial with the configured spread ...
    assert abs(np.mean(ratios) - mean) < 0.005   # ... around the configured mean (a hub_scale that is off)


def _bundle(est, tep, hub_scale=1.0, n=40, seed=2, offset=np.zeros(3)):
    """Rays from camera centres spread over 8 mm at 35 mm, with hub distances scaled by ``hub_scale``;
    ``offset``: where the rays point instead of the TEP (varies per view)."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        c = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), -35.0])
        aim = tep + offset * (c[0] / 4.0)
        est.add(i * 0.03, c, aim - c + rng.normal(0, 0.005, 3), distance=float(np.linalg.norm(tep - c)) * hub_scale)
    return est


@pytest.mark.parametrize("mode", ["fused", "ray"])
def test_the_two_depth_cues_are_read_apart(mode):
    """ray_only ignores the hub depths, hub_only ignores the rays (kept in ray mode too, for the
    pre-insertion gate): with a hub reading 10 % near they disagree by ~4.5 mm."""
    tep = np.array([1.0, -2.0, 10.0])
    est = _bundle(TepPointEstimator(mode=mode, ray_sigma_rad=1e-3, hub_bias_rel_sigma=0.01, window_s=10.0), tep, 0.9)
    ray = est.ray_only()
    point, std, n = est.hub_only()
    assert np.linalg.norm(ray.point - tep) < 0.1 and ray.along_std_mm < 0.5
    u, rho = est.newest_ray, 0.9 * 45.0
    assert (point - ray.point) @ u == pytest.approx(-4.5, abs=0.3)     # the hub: 10 % of ~45 mm nearer
    assert n >= 35 and std == pytest.approx(rho * np.hypot(0.02 / np.sqrt(n), 0.01), rel=0.05)  # (outliers gated)
    if mode == "ray":
        assert np.linalg.norm(est.estimate.point - ray.point) < 1e-6   # the hub does not enter the estimate
    else:
        assert -4.0 < (est.estimate.point - ray.point) @ u < -0.05     # ... here it pulls it near


@pytest.mark.parametrize("mode", ["hub", "fused"])
def test_hub_mode_takes_the_depth_from_the_hub_alone(mode):
    """``depth.mode: hub`` is monocular: with a hub reading 2 % near (0.9 mm) its depth is the hub's
    and its std the hub's, the rays placing the TEP only across the ray; fused, the 8 mm baseline's
    triangulation outweighs the hub (before 2026-12-18 hub mode was the fused estimate)."""
    tep = np.array([1.0, -2.0, 10.0])
    est = _bundle(TepPointEstimator(mode=mode, ray_sigma_rad=1e-3, hub_bias_rel_sigma=0.01, window_s=10.0), tep, 0.98)
    point, std, _ = est.hub_only()
    u = est.newest_ray
    P = np.eye(3) - np.outer(u, u)
    e = est.estimate
    assert np.linalg.norm(P @ (e.point - tep)) < 0.05                  # across the ray: the rays'
    if mode == "hub":
        assert (e.point - point) @ u == pytest.approx(0.0, abs=1e-6) and (e.point - tep) @ u < -0.8
        assert e.along_std_mm == pytest.approx(std, rel=1e-6)
    else:
        assert abs((e.point - tep) @ u) < 0.3 and e.along_std_mm < std


def test_ray_spread_is_small_for_one_point_and_large_for_a_view_dependent_one():
    tep = np.array([0.0, 0.0, 10.0])
    good = _bundle(TepPointEstimator(mode="ray", ray_sigma_rad=1e-3, window_s=10.0, gate_min_mm=5.0), tep)
    bad = _bundle(TepPointEstimator(mode="ray", ray_sigma_rad=1e-3, window_s=10.0, gate_min_mm=5.0), tep,
                  offset=np.array([1.0, 0.0, 0.0]))
    spread_good, n = good.ray_spread_mm()
    spread_bad, _ = bad.ray_spread_mm()
    assert n == 40 and spread_good < 0.02 and spread_bad > 0.3


def _moving_point_run(point_motion_mm: float) -> tuple[float, float]:
    """A TEP moving 0.1 mm with the eye, in phase with a 3 mm camera sweep (the worst case for
    triangulation), hub depths 1 % biased on every 2nd frame: the fused depth error along the
    newest ray and its claimed std."""
    tep0, rng = np.array([0.0, 0.0, 10.0]), np.random.default_rng(5)
    est = TepPointEstimator(mode="fused", window_s=1.0, depth_window_s=20.0, ray_sigma_rad=1.5e-3,
                            hub_bias_rel_sigma=0.01, point_motion_mm=point_motion_mm)
    for i in range(90):
        t = i / 30
        c = np.array([-1.5 + 3.0 * i / 89, 0.0, -35.0])
        tep = tep0 + np.array([0.1 * np.sin(2 * np.pi * t / 6.0), 0.0, 0.0])
        hub = float(np.linalg.norm(tep - c)) * 1.01 * (1 + rng.normal(0, 0.02)) if i % 2 == 0 else None
        est.add(t, c, tep - c + rng.normal(0, 0.002, 3), distance=hub)
    return float((est.estimate.point - tep) @ est.newest_ray), est.estimate.along_std_mm


def test_point_motion_floor_keeps_eye_motion_out_of_the_fused_depth():
    """The rays assume a still TEP; 0.1 mm of eye motion on a 4 deg baseline moves the ray depth by
    ~1.5 mm (the 3 lumen pushes of the 200-trial run). With the floor the fusion leans on the hub
    depth: its error is the hub's bias (~0.45 mm here), inside the claimed std."""
    err_still, std_still = _moving_point_run(0.0)
    err_floor, std_floor = _moving_point_run(0.1)
    assert abs(err_still) > 2 * std_still            # without the floor: the motion shows up as depth, unclaimed
    assert abs(err_floor) < 0.7 * abs(err_still)     # with it: the hub's own error (bias 0.45 + noise) ...
    assert abs(err_floor) < 1.25 * std_floor         # ... and the std says so


def _noisy_quiet(**kw) -> NoisyPerceptionConfig:
    base = dict(latency_s=0.0, latency_jitter_s=0.0, dropout_prob=0.0, occlusion_rate_hz=0.0, outlier_prob=0.0,
                axis_outlier_prob=0.0, tip_detect_prob=0.0)
    return NoisyPerceptionConfig(**{**base, **kw})


def _start_pose() -> np.ndarray:
    T = make_T(np.eye(3), [1.0, 0.5, 45.0])
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    return T


def test_noisy_axis_bias_is_one_rotation_per_trial():
    """The learned axis errs per view, not per frame: ``axis_bias_sigma_rad`` turns every frame's
    axis of a trial by the same rotation, drawn per trial with the configured spread."""
    geo, T = load_trocar_config(), _start_pose()
    cfg = _noisy_quiet(axis_sigma_rad=0.0, axis_bias_sigma_rad=np.radians(3.0))
    from colibri_dock.perception.oracle import OraclePerception

    true_axis = OraclePerception(CAM, geo.trocar).process(truth=FrameTruth(0.0, T, frame_index=0), now=0.0).axis_cam
    errors = []
    for seed in range(60):
        p = NoisyPerception(CAM, geo.trocar, cfg, seed=seed)
        axes = np.stack([p.process(truth=FrameTruth(i / 30, T, frame_index=i), now=i / 30).axis_cam for i in range(5)])
        assert np.ptp(axes, axis=0).max() < 1e-12                   # the same error on every frame ...
        errors.append(np.degrees(np.arccos(np.clip(axes[0] @ true_axis, -1, 1))))
    assert 2.0 < np.median(errors) < 5.0                             # ... ~1.18 x 3 deg median over trials


def test_noisy_rate_gives_estimates_at_the_perception_rate():
    geo, T = load_trocar_config(), _start_pose()
    p = NoisyPerception(CAM, geo.trocar, _noisy_quiet(rate_hz=10.0), seed=1)
    got = [p.process(truth=FrameTruth(i / 30, T, frame_index=i), now=i / 30) for i in range(30)]
    frames = [e.frame_index for e in got if e is not None]
    assert frames == list(range(0, 30, 3))                           # every 3rd 30 Hz frame
    every = NoisyPerception(CAM, geo.trocar, _noisy_quiet(), seed=1)
    assert sum(every.process(truth=FrameTruth(i / 30, T, frame_index=i), now=i / 30) is not None
               for i in range(30)) == 30
