"""The TEP heatmap network: segmentation-models-pytorch ``Unet(encoder, classes=1)`` (the paper's
ResNet34 U-Net), ImageNet normalisation inside the model, sigmoid output.

Input: float RGB in [0, 1], (N, 3, H, W) at any H, W: :meth:`TepNet.forward` pads to a multiple
of 32 by edge replication (720 is not a multiple of 32) and crops the logits back. The runtime
pads in numpy the same way and runs :meth:`TepNet.forward_padded` (what the ONNX export holds).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

from colibri_train.checkpoint import load_pretrained_weights

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STRIDE = 32


def pad_amounts(h: int, w: int, stride: int = STRIDE) -> tuple[int, int]:
    """(bottom, right) padding that makes (h, w) multiples of ``stride``."""
    return (-h) % stride, (-w) % stride


class TepNet(torch.nn.Module):
    """U-Net heatmap model; ``forward`` returns logits (N, 1, H, W)."""

    def __init__(self, encoder: str = "resnet34", decoder_channels: tuple[int, ...] = (256, 128, 64, 32, 16),
                 encoder_weights: str | Path | None = None) -> None:
        super().__init__()
        import segmentation_models_pytorch as smp

        self.encoder_name = encoder
        try:
            self.unet = smp.Unet(encoder, encoder_weights=None, classes=1, activation=None,
                                 decoder_channels=tuple(decoder_channels))
        except (KeyError, ValueError) as exc:
            raise ValueError(f"encoder '{encoder}': not a segmentation-models-pytorch encoder ({exc})") from None
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if encoder_weights is not None:
            load_encoder_weights(self, encoder_weights)

    def forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        """Logits for an input whose H, W are already multiples of 32."""
        return self.unet((x - self.mean) / self.std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        pb, pr = pad_amounts(h, w)
        if pb or pr:
            x = F.pad(x, (0, pr, 0, pb), mode="replicate")
        return self.forward_padded(x)[..., :h, :w]


class TepProbabilities(torch.nn.Module):
    """Export wrapper: padded [0, 1] RGB -> sigmoid heatmap (what ``tep.onnx`` computes)."""

    def __init__(self, net: TepNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net.forward_padded(x))


def load_encoder_weights(model: TepNet, path: str | Path) -> None:
    """Load a local encoder state dict (e.g. torchvision ``resnet34`` ImageNet weights saved with
    ``torch.save(model.state_dict())``); classifier keys (``fc.*``) are ignored."""
    load_pretrained_weights(model.unet.encoder, path, what=f"{model.encoder_name} encoder",
                            strip_prefixes=("module.", "encoder."))


def build_tep_model(cfg: dict) -> TepNet:
    """The model described by a TEP config's ``model`` section (``encoder``, ``decoder_channels``,
    ``encoder_weights``)."""
    m = cfg.get("model", cfg)
    return TepNet(encoder=m.get("encoder", "resnet34"),
                  decoder_channels=tuple(m.get("decoder_channels", (256, 128, 64, 32, 16))),
                  encoder_weights=m.get("encoder_weights"))
