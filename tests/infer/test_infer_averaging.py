"""The streaming 7-frame axis filters on noisy sequences with outliers."""

from __future__ import annotations

import numpy as np
import pytest

from colibri_core.rotations import angle_between_axes, rotation_from_axis
from colibri_infer.averaging import MarkleyAxisFilter, RobustAxisFilter, filter_sequence, make_axis_filter


def _noisy_axes(true_axis: np.ndarray, n: int, noise_deg: float, rng: np.random.Generator) -> np.ndarray:
    R0 = rotation_from_axis(true_axis)
    out = []
    for _ in range(n):
        tilt = np.deg2rad(abs(rng.normal(0, noise_deg)))
        phi = rng.uniform(0, 2 * np.pi)
        out.append(R0 @ [np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)])
    return np.array(out)


def _err_deg(a, b) -> float:
    return float(np.degrees(angle_between_axes(a, b)))


def test_markley_filter_averages_noise_and_ignores_the_roll():
    rng = np.random.default_rng(0)
    true = np.array([0.3, -0.2, -0.93])
    true /= np.linalg.norm(true)
    axes = _noisy_axes(true, 200, 4.0, rng)
    f = MarkleyAxisFilter(window=7)
    single = np.mean([_err_deg(a, true) for a in axes[6:]])
    filtered = np.mean([_err_deg(f.update(a), true) for a in axes][6:])
    assert filtered < 0.6 * single  # about 1/sqrt(7) of the single-frame error, allowing for the tilt law
    # the average of the axis must not depend on the (unsupervised) roll the network reports:
    # full rotations with random rolls give the same mean as the canonical ones
    from colibri_core.rotations import markley_mean

    window = axes[:7]
    rolls = rng.uniform(-np.pi, np.pi, size=7)
    Rs = np.stack([rotation_from_axis(a, roll=r) for a, r in zip(window, rolls, strict=True)])
    naive = markley_mean(Rs)[:, 2]  # what averaging the raw rotations would give
    f2 = MarkleyAxisFilter(window=7)
    for a in Rs[:, :, 2]:
        streamed = f2.update(a)
    canon_mean = window.sum(0) / np.linalg.norm(window.sum(0))
    assert _err_deg(streamed, canon_mean) < 0.2
    assert _err_deg(naive, canon_mean) > _err_deg(streamed, canon_mean)


def test_markley_is_biased_by_an_outlier_the_robust_mean_rejects_it():
    rng = np.random.default_rng(1)
    true = np.array([0.0, 0.3, -1.0])
    true /= np.linalg.norm(true)
    axes = list(_noisy_axes(true, 60, 2.0, rng))
    outlier_at = list(range(10, 60, 9))
    for i in outlier_at:  # a flipped / wild estimate every 9 frames (at most one per window)
        axes[i] = _noisy_axes(np.array([0.8, -0.5, -0.3]), 1, 1.0, rng)[0]
    markley = filter_sequence(axes, "markley", 7)
    robust = filter_sequence(axes, "robust", 7)
    m_err = [_err_deg(markley[i], true) for i in outlier_at]
    r_err = [_err_deg(robust[i], true) for i in outlier_at]
    assert max(r_err) < 2.5
    assert min(m_err) > 3.0  # one of seven is enough to pull the quaternion mean off
    f = RobustAxisFilter(window=7)
    for a in axes[:11]:
        f.update(a)
    assert f.last_inliers == 6


def test_gaps_age_out_and_min_valid():
    f = MarkleyAxisFilter(window=3, min_valid=2)
    a = np.array([0.0, 0.0, -1.0])
    assert f.update(a) is None  # one estimate < min_valid
    assert f.update(None) is None
    got = f.update(a)
    assert got is not None and np.allclose(got, a)
    assert f.update(None) is None and f.update(None) is None  # the window now holds one estimate at most
    assert f.count == 1
    assert f.update(None) is None and f.count == 0
    # NaN, zero vectors and zero weights are gaps, not estimates
    g = RobustAxisFilter(window=4)
    assert g.update(np.array([np.nan, 0, 1])) is None
    assert g.update(np.zeros(3)) is None
    assert g.update(a, weight=0.0) is None
    b = np.array([0.0, 0.1, -1.0])
    assert np.allclose(g.update(b * 5), b / np.linalg.norm(b))
    g.reset()
    assert g.count == 0 and g.last is None


@pytest.mark.parametrize("centre", [[0, 0, 1.0], [0.3, -0.2, -0.93], [0, 0.05, -1.0], [0, 0, -1.0]])
def test_markley_mean_is_unbiased_for_axes_facing_the_camera(centre):
    """Canonicalising about a fixed +Z is singular at -Z (a trocar facing the camera); the core's
    canonicalisation about the mean direction keeps the Markley mean at the direction mean."""
    from colibri_core.rotations import markley_mean, markley_mean_axis, rotation_from_axis

    rng = np.random.default_rng(3)
    c = np.asarray(centre) / np.linalg.norm(centre)
    worst, worst_naive = 0.0, 0.0
    for _ in range(30):
        A = _noisy_axes(c, 7, 4.0, rng)
        v = A.sum(0) / np.linalg.norm(A.sum(0))
        worst = max(worst, _err_deg(markley_mean_axis(A), v))
        naive = markley_mean(np.stack([rotation_from_axis(a) for a in A]))[:, 2]
        worst_naive = max(worst_naive, _err_deg(naive, v))
    assert worst < 0.05
    if c[2] < -0.9:
        assert worst_naive > 0.3  # the bias a fixed-+Z canonicalisation would have


def test_weighted_markley_and_factory():
    f = make_axis_filter("markley", window=2)
    a, b = np.array([0.0, 0.0, -1.0]), np.array([np.sin(0.2), 0.0, -np.cos(0.2)])
    f.update(a, weight=1.0)
    m = f.update(b, weight=3.0)
    # closer to the heavier estimate
    assert _err_deg(m, b) < _err_deg(m, a)
    with pytest.raises(ValueError, match="unknown axis filter"):
        make_axis_filter("kalman")
    with pytest.raises(ValueError):
        MarkleyAxisFilter(window=0)
