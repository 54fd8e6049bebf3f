"""The axis regressor of the paper's second stage: ResNet34 features -> FC head -> 6D rotation.

The six outputs are the paper's permuted representation ``[R_Z | R_Y]``; the rotation is
:func:`colibri_core.rotations.matrix_from_rot6d` (the one shared Gram-Schmidt).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from colibri_core.rotations import matrix_from_rot6d
from colibri_infer.crops import IMAGENET_MEAN, IMAGENET_STD


class BackboneWeightsError(ValueError):
    """A ``--backbone-weights`` file is missing or does not fit a ResNet34."""


class AxisNet(nn.Module):
    """ResNet34 (``weights=None``) + ``Linear(512, hidden) - ReLU - Dropout - Linear(hidden, 6)``.

    ``forward`` takes (B, 3, N, N) RGB crops in [0, 1] (ImageNet mean / std are applied inside)
    and returns the raw (B, 6) vector; use
    :meth:`rotation` for matrices. The last layer starts at ``[0, 0, -1, 0, 1, 0]`` (the axis
    towards the camera, the typical view of a trocar), which speeds up the first steps.
    """

    def __init__(self, hidden: int = 256, dropout: float = 0.0) -> None:
        super().__init__()
        from torchvision.models import resnet34

        backbone = resnet34(weights=None)
        backbone.fc = nn.Identity()
        self.backbone = backbone
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.head = nn.Sequential(nn.Linear(512, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                  nn.Linear(hidden, 6))
        last = self.head[-1]
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([0.0, 0.0, -1.0, 0.0, 1.0, 0.0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone((x - self.mean) / self.std))

    @staticmethod
    def rotation(raw6: torch.Tensor) -> torch.Tensor:
        """(B, 6) -> (B, 3, 3) through the shared Gram-Schmidt."""
        return matrix_from_rot6d(raw6)


def load_backbone_weights(model: AxisNet, path: str | Path) -> None:
    """Load a local torchvision ResNet34 state dict into the backbone (its ``fc.*`` is ignored;
    a ``backbone.`` prefix, e.g. from an AxisNet checkpoint, is accepted)."""
    from colibri_train.checkpoint import load_pretrained_weights

    load_pretrained_weights(model.backbone, path, what="ResNet34 backbone",
                            strip_prefixes=("module.", "backbone."), error=BackboneWeightsError)


def build_pose_model(hidden: int = 256, dropout: float = 0.0, backbone_weights: str | Path | None = None) -> AxisNet:
    """A fresh AxisNet, optionally with a local backbone state dict."""
    model = AxisNet(hidden=hidden, dropout=dropout)
    if backbone_weights:
        load_backbone_weights(model, backbone_weights)
    return model
