"""Heatmap losses of the TEP detector, on logits (sigmoid applied inside, numerically stable).

- ``bce``: the paper's per-pixel binary cross entropy against the Gaussian target.
- ``focal``: CenterNet's penalty-reduced focal loss (Zhou et al. 2019, alpha 2, beta 4),
  normalised by the number of peaks. With a sub-pixel TEP no pixel of the target is exactly 1,
  so the positive of a map is its maximum pixel (the pixel nearest the TEP); empty maps
  contribute only the negative term.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812

LOSSES = ("bce", "focal")


def bce_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: float | None = None) -> torch.Tensor:
    """Mean binary cross entropy over all pixels."""
    pw = None if pos_weight is None else torch.tensor(pos_weight, device=logits.device, dtype=logits.dtype)
    return F.binary_cross_entropy_with_logits(logits.float(), target.float(), pos_weight=pw)


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0
                       ) -> torch.Tensor:
    """CenterNet focal loss: ``-sum[(1-p)^a log p]_pos - sum[(1-y)^b p^a log(1-p)]_neg / n_pos``."""
    logits, target = logits.float(), target.float()
    n = target.shape[0]
    peak = target.reshape(n, -1).amax(dim=1).view(n, 1, 1, 1)
    pos = (target >= peak) & (peak > 0)
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    p = log_p.exp()
    pos_term = ((1 - p) ** alpha * log_p)[pos].sum()
    neg_w = torch.where(pos, torch.zeros_like(target), (1 - target) ** beta)
    neg_term = (neg_w * p ** alpha * log_1mp).sum()
    n_pos = pos.sum().clamp(min=1)
    return -(pos_term + neg_term) / n_pos


def heatmap_loss(name: str, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    if name == "bce":
        return bce_heatmap_loss(logits, target)
    if name == "focal":
        return focal_heatmap_loss(logits, target)
    raise ValueError(f"loss '{name}': expected one of {', '.join(LOSSES)}")
