"""Symmetric rotation losses for the rotationally symmetric trocar.

Only the axis ``R_Z`` is observable, so the losses compare the Z column of the predicted
rotation (Gram-Schmidt of the raw 6D output, i.e. the normalised first three values) with the
ground truth's Z column; any roll about Z costs nothing.
"""

from __future__ import annotations

import torch

from colibri_core.rotations import matrix_from_rot6d

LOSSES = ("mse", "cosine", "angle")


def predicted_axis(raw6: torch.Tensor) -> torch.Tensor:
    """(B, 6) raw output -> (B, 3) unit axis, the Z column of the shared Gram-Schmidt."""
    return matrix_from_rot6d(raw6)[..., :, 2]


def rz_mse_loss(raw6: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """The paper's loss: ``MSE(R_Z^gt, R_Z^pred)`` (mean over batch and the 3 components)."""
    return torch.mean((predicted_axis(raw6) - R_gt[..., :, 2]) ** 2)


def rz_cosine_loss(raw6: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """``1 - cos(angle)`` between the predicted and true axes, averaged over the batch.

    For unit vectors this equals ``1.5 * MSE`` exactly (``|a - b|^2 = 2 - 2 cos``), so it is the
    paper's loss with a 1.5x larger effective learning rate; ``angle`` is the one with a
    different per-sample weighting."""
    return torch.mean(1.0 - (predicted_axis(raw6) * R_gt[..., :, 2]).sum(-1))


def rz_angle_loss(raw6: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Mean angle (rad) between the axes, ``2 asin(|a - b| / 2)``: unlike MSE / cosine its
    gradient does not vanish as the error gets small, and outliers weigh less."""
    chord = torch.sqrt(((predicted_axis(raw6) - R_gt[..., :, 2]) ** 2).sum(-1) + 1e-16)
    return torch.mean(2.0 * torch.asin(torch.clamp(chord / 2.0, max=1.0)))


def axis_loss(name: str, raw6: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Dispatch by name (``mse`` | ``cosine`` | ``angle``)."""
    if name == "mse":
        return rz_mse_loss(raw6, R_gt)
    if name == "cosine":
        return rz_cosine_loss(raw6, R_gt)
    if name == "angle":
        return rz_angle_loss(raw6, R_gt)
    raise ValueError(f"unknown pose loss '{name}' (expected one of {', '.join(LOSSES)})")


def angle_error_rad(raw6: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Per-sample angle (rad) between predicted and true axes, (B,)."""
    a = predicted_axis(raw6)
    b = R_gt[..., :, 2]
    return torch.atan2(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1))
