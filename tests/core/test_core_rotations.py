"""6D representation, angles, Markley averaging (vs scipy), robust axis mean."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from colibri_core.rotations import (
    angle_between_axes,
    axis_from_rot6d,
    markley_mean,
    markley_mean_axis,
    matrix_from_rot6d,
    robust_axis_mean,
    rot6d_from_matrix,
    rotation_angle,
    rotation_between,
    rotation_from_axis,
)


def test_rot6d_is_permuted_columns_and_round_trips():
    Rs = Rotation.random(100, random_state=0).as_matrix()
    r6 = rot6d_from_matrix(Rs)
    np.testing.assert_array_equal(r6[:, :3], Rs[:, :, 2])  # R_Z first
    np.testing.assert_array_equal(r6[:, 3:], Rs[:, :, 1])  # then R_Y
    np.testing.assert_allclose(matrix_from_rot6d(r6), Rs, atol=1e-12)


def test_gram_schmidt_gives_proper_rotations_from_arbitrary_vectors():
    rng = np.random.default_rng(1)
    r6 = rng.normal(size=(500, 6)) * rng.uniform(0.1, 10, size=(500, 1))
    R = matrix_from_rot6d(r6)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    # z = N(a1): the axis never depends on a2
    np.testing.assert_allclose(R[:, :, 2], r6[:, :3] / np.linalg.norm(r6[:, :3], axis=1, keepdims=True),
                               atol=1e-12)
    np.testing.assert_allclose(axis_from_rot6d(r6), R[:, :, 2], atol=1e-12)
    # x = N(a2 x z), y = z x x
    x_ref = np.cross(r6[:, 3:], R[:, :, 2])
    x_ref /= np.linalg.norm(x_ref, axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, :, 0], x_ref, atol=1e-12)


def test_torch_and_numpy_share_one_implementation():
    rng = np.random.default_rng(2)
    r6 = rng.normal(size=(4, 3, 6))
    t = torch.tensor(r6, requires_grad=True)
    R_t = matrix_from_rot6d(t)
    assert isinstance(R_t, torch.Tensor) and R_t.shape == (4, 3, 3, 3)
    np.testing.assert_allclose(R_t.detach().numpy(), matrix_from_rot6d(r6), atol=1e-12)
    R_t.sum().backward()  # differentiable for training
    assert t.grad is not None and torch.isfinite(t.grad).all()
    np.testing.assert_allclose(rot6d_from_matrix(R_t).detach().numpy(), rot6d_from_matrix(matrix_from_rot6d(r6)))


def test_angles():
    assert angle_between_axes([0, 0, 1], [0, 0, 1]) == pytest.approx(0.0)
    assert angle_between_axes([0, 0, 1], [0, 0, -1]) == pytest.approx(np.pi)
    assert angle_between_axes([1, 0, 0], [0, 2, 0]) == pytest.approx(np.pi / 2)
    tiny = 1e-7
    assert angle_between_axes([0, 0, 1], [np.sin(tiny), 0, np.cos(tiny)]) == pytest.approx(tiny, rel=1e-6)
    R1 = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    R2 = R1 @ Rotation.from_rotvec([0, 0.25, 0]).as_matrix()
    assert rotation_angle(R1, R2) == pytest.approx(0.25)


def test_rotation_from_axis_is_canonical():
    rng = np.random.default_rng(3)
    for axis in list(rng.normal(size=(50, 3))) + [np.array([0, 0, 1.0]), np.array([0, 0, -1.0])]:
        R = rotation_from_axis(axis)
        np.testing.assert_allclose(R[:, 2], axis / np.linalg.norm(axis), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        R_roll = rotation_from_axis(axis, roll=0.7)
        np.testing.assert_allclose(R_roll[:, 2], R[:, 2], atol=1e-12)
        assert rotation_angle(R, R_roll) == pytest.approx(0.7)


def test_rotation_between_is_minimal_and_maps_a_onto_b():
    rng = np.random.default_rng(5)
    pairs = [(rng.normal(size=3), rng.normal(size=3)) for _ in range(50)]
    pairs += [(np.array([0, 0, 2.0]), np.array([0, 0, 1.0])), (np.array([1.0, 0, 0]), np.array([-3.0, 0, 0])),
              (np.array([0, 0, 1.0]), np.array([1e-9, 0, 1.0]))]
    for a, b in pairs:
        R = rotation_between(a, b)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        # minimal: its angle is the angle between the vectors
        assert rotation_angle(np.eye(3), R) == pytest.approx(float(angle_between_axes(a, b)), abs=1e-9)


def test_markley_matches_scipy_mean():
    rng = np.random.default_rng(4)
    R0 = Rotation.random(random_state=4)
    noise = Rotation.from_rotvec(rng.normal(0, 0.15, size=(40, 3)))
    Rs = noise * R0
    w = rng.uniform(0.2, 2.0, 40)
    ours = markley_mean(Rs.as_matrix(), w)
    ref = Rs.mean(weights=w).as_matrix()
    assert rotation_angle(ours, ref) < 1e-9
    # quaternion sign flips do not matter
    q = Rs.as_quat()
    q[::2] *= -1
    assert rotation_angle(markley_mean(Rotation.from_quat(q).as_matrix(), w), ref) < 1e-9
    with pytest.raises(ValueError):
        markley_mean(np.zeros((0, 3, 3)))


def test_markley_axis_ignores_roll():
    rng = np.random.default_rng(5)
    axis = np.array([0.2, -0.3, 0.93])
    axis /= np.linalg.norm(axis)
    # same axis, wildly random unsupervised roll: a naive rotation average gets dragged
    Rs = np.stack([rotation_from_axis(axis, roll) for roll in rng.uniform(-np.pi, np.pi, 7)])
    assert angle_between_axes(markley_mean_axis(Rs[:, :, 2]), axis) < 1e-9


def test_robust_axis_mean_rejects_outliers():
    rng = np.random.default_rng(6)
    true = np.array([0.1, 0.2, -0.97])
    true /= np.linalg.norm(true)
    noisy = Rotation.from_rotvec(rng.normal(0, np.deg2rad(1.0), (40, 3))).apply(true)
    outliers = rng.normal(size=(12, 3))  # 23 % garbage
    axes = np.concatenate([noisy, outliers])
    mean, inliers = robust_axis_mean(axes)
    assert np.rad2deg(angle_between_axes(mean, true)) < 0.6
    assert inliers[:40].mean() > 0.9 and not inliers[40:].any()
    naive = axes.sum(0) / np.linalg.norm(axes.sum(0))
    assert angle_between_axes(naive, true) > angle_between_axes(mean, true)
    with pytest.raises(ValueError):
        robust_axis_mean(np.array([[np.nan, 0, 1]]))


def test_markley_axis_is_well_conditioned_facing_the_camera():
    rng = np.random.default_rng(7)
    for centre in ([0, 0, -1.0], [0, 0.03, -1.0], [0, 0, 1.0]):
        c = np.asarray(centre) / np.linalg.norm(centre)
        A = Rotation.from_rotvec(rng.normal(0, np.deg2rad(4.0), (7, 3))).apply(c)
        direction_mean = A.sum(0) / np.linalg.norm(A.sum(0))
        assert np.rad2deg(angle_between_axes(markley_mean_axis(A), direction_mean)) < 0.05
