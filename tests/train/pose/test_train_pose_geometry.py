"""6D -> matrix through the core, the symmetric losses, crops and the allocentric conversion."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from colibri_core.camera import CameraModel
from colibri_core.rotations import angle_between_axes, matrix_from_rot6d, rot6d_from_matrix, rotation_from_axis
from colibri_core.transforms import rot_z
from colibri_infer.crops import (
    CropJitter,
    CropSpec,
    allocentric_from_egocentric,
    crop_to_image_px,
    crop_to_input,
    egocentric_from_allocentric,
    extract_crop,
    image_to_crop_px,
    mirror_rotation,
    view_rotation,
)
from colibri_train.pose.losses import angle_error_rad, axis_loss, rz_cosine_loss, rz_mse_loss

torch.set_num_threads(1)


def _random_rotations(n: int, seed: int = 0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=seed).as_matrix()


def test_rot6d_torch_gives_proper_rotations_with_the_first_column_as_axis():
    raw = torch.randn(64, 6, dtype=torch.float64)
    R = matrix_from_rot6d(raw)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=torch.float64), atol=1e-10)
    z = raw[:, :3] / raw[:, :3].norm(dim=-1, keepdim=True)
    assert torch.allclose(R[:, :, 2], z, atol=1e-12)
    # the 6D of a rotation maps back to itself
    Rs = torch.from_numpy(_random_rotations(16))
    assert torch.allclose(matrix_from_rot6d(rot6d_from_matrix(Rs)), Rs, atol=1e-10)


@pytest.mark.parametrize("loss", ["mse", "cosine", "angle"])
def test_symmetric_loss_is_zero_for_any_roll_about_z_and_positive_otherwise(loss):
    R_gt = _random_rotations(8, seed=1)
    rolls = np.random.default_rng(2).uniform(-np.pi, np.pi, size=8)
    R_pred = np.stack([R @ rot_z(r) for R, r in zip(R_gt, rolls, strict=True)])
    raw = torch.from_numpy(rot6d_from_matrix(R_pred)) * 3.0  # any scale of the raw output
    gt = torch.from_numpy(R_gt)
    assert float(axis_loss(loss, raw, gt)) == pytest.approx(0.0, abs=1e-6)
    tilted = np.stack([R @ rotation_from_axis([np.sin(0.2), 0.0, np.cos(0.2)]) for R in R_gt])
    val = float(axis_loss(loss, torch.from_numpy(rot6d_from_matrix(tilted)), gt))
    assert val > 1e-3
    errs = angle_error_rad(torch.from_numpy(rot6d_from_matrix(tilted)), gt)
    assert torch.allclose(errs, torch.full((8,), 0.2, dtype=torch.float64), atol=1e-9)


def test_mse_is_the_paper_form_and_cosine_its_scaled_copy():
    R_gt = torch.from_numpy(_random_rotations(5, 3))
    raw = torch.randn(5, 6, dtype=torch.float64)
    z = raw[:, :3] / raw[:, :3].norm(dim=-1, keepdim=True)
    expected = torch.mean((z - R_gt[:, :, 2]) ** 2)
    assert torch.allclose(rz_mse_loss(raw, R_gt), expected)
    assert torch.allclose(rz_cosine_loss(raw, R_gt), 1.5 * expected)
    with pytest.raises(ValueError, match="unknown pose loss"):
        axis_loss("l1", raw, R_gt)


def test_loss_has_gradient_and_it_reduces_the_error():
    R_gt = torch.from_numpy(_random_rotations(4, 5)).float()
    raw = torch.randn(4, 6, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=0.05)
    first = float(angle_error_rad(raw.detach(), R_gt).mean())
    for _ in range(300):
        opt.zero_grad()
        axis_loss("mse", raw, R_gt).backward()
        opt.step()
    assert float(angle_error_rad(raw.detach(), R_gt).mean()) < 0.1 * first


def _camera() -> CameraModel:
    K = np.array([[800.0, 0, 330.0], [0, 790.0, 235.0], [0, 0, 1]])
    return CameraModel(K, 640, 480, np.array([-0.1, 0.05, 0.001, -0.002, 0.0]))


def test_view_rotation_takes_the_optical_axis_to_the_crop_ray():
    cam = _camera()
    for centre in ([330.0, 235.0], [10.0, 20.0], [600.0, 460.0]):
        R = view_rotation(cam, np.array(centre))
        ray = cam.unproject(np.array([centre]))[0]
        assert np.allclose(R @ [0, 0, 1], ray, atol=1e-12)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    # at the principal point (no distortion effect there) the view rotation is the identity
    assert np.allclose(view_rotation(cam, np.array([330.0, 235.0])), np.eye(3), atol=1e-9)


def test_allocentric_egocentric_round_trip_and_meaning():
    cam = _camera()
    rng = np.random.default_rng(4)
    Rs = _random_rotations(20, 6)
    centres = rng.uniform([0, 0], [639, 479], size=(20, 2))
    Rv = view_rotation(cam, centres)
    allo = allocentric_from_egocentric(Rs, Rv)
    assert np.allclose(egocentric_from_allocentric(allo, Rv), Rs, atol=1e-12)
    # an object seen along its own viewing ray the same way has the same allocentric rotation:
    # the axis pointing back to the camera is allocentric -Z wherever the crop is
    for c in centres[:5]:
        ray = cam.unproject(c.reshape(1, 2))[0]
        R = rotation_from_axis(-ray)
        allo_axis = allocentric_from_egocentric(R, view_rotation(cam, c))[:, 2]
        assert np.allclose(allo_axis, [0, 0, -1], atol=1e-9)
    # off-centre, plain and allocentric targets differ (the correction is not a no-op)
    corner = view_rotation(cam, np.array([5.0, 5.0]))
    assert np.degrees(angle_between_axes(Rs[0][:, 2], allocentric_from_egocentric(Rs[0], corner)[:, 2])) > 10


def test_mirror_rotation_mirrors_the_axis_and_stays_proper():
    R = _random_rotations(1, 7)[0]
    M = mirror_rotation(R)
    assert np.isclose(np.linalg.det(M), 1.0)
    assert np.allclose(M[:, 2], R[:, 2] * [-1, 1, 1])


def test_crop_is_centred_on_a_subpixel_tep_and_maps_back():
    img = np.zeros((90, 160, 3), np.uint8)
    tep = np.array([70.3, 40.7])
    # a bright Gaussian blob centred on the TEP
    u, v = np.meshgrid(np.arange(160), np.arange(90))
    blob = np.exp(-((u - tep[0]) ** 2 + (v - tep[1]) ** 2) / (2 * 3.0**2))
    img[..., 1] = np.round(255 * blob).astype(np.uint8)
    for size, n in ((32.0, 64), (48.0, 48), (120.0, 24)):  # upsampling, 1:1, 5x area shrink
        crop = extract_crop(img, tep, size, n)[..., 1].astype(float)
        cu, cv = np.meshgrid(np.arange(n), np.arange(n))
        centroid = np.array([(crop * cu).sum(), (crop * cv).sum()]) / crop.sum()
        assert np.allclose(centroid, [(n - 1) / 2, (n - 1) / 2], atol=0.05 * n / size + 0.05), (size, n, centroid)
    c = crop_to_image_px(np.array([[0.0, 0.0], [63.0, 63.0]]), tep, 32.0, 64)
    assert np.allclose(image_to_crop_px(c, tep, 32.0, 64), [[0, 0], [63, 63]])
    assert np.allclose((c[0] + c[1]) / 2, tep)
    # outside the image is black, and a crop far outside is all zero
    assert extract_crop(img, np.array([-500.0, -500.0]), 32, 16).max() == 0


def test_normalize_crop_and_jitter():
    crop = np.full((8, 8, 3), 255, np.uint8)
    crop[0, 1] = (0, 51, 102)
    x = crop_to_input(crop)
    assert x.shape == (3, 8, 8) and x.dtype == np.float32
    assert np.allclose(x[:, 0, 0], 1.0) and np.allclose(x[:, 0, 1], [0.0, 0.2, 0.4])
    spec = CropSpec(64.0, 32)
    rng = np.random.default_rng(0)
    jit = CropJitter(shift_frac=0.1, log_scale=0.2)
    samples = [jit.sample(rng, spec) for _ in range(500)]
    shifts = np.array([np.linalg.norm(s) for s, _ in samples])
    sizes = np.array([z for _, z in samples])
    assert shifts.max() <= 6.4 + 1e-9 and shifts.max() > 5.0
    assert sizes.min() >= 64 * np.exp(-0.2) - 1e-9 and sizes.max() <= 64 * np.exp(0.2) + 1e-9
    with pytest.raises(ValueError):
        CropSpec(0.5, 32)
