"""PointGroup / PBNet training losses of the closed-set pipeline the paper builds on."""

from __future__ import annotations

import torch
import torch.nn.functional as F

# ScoreNet target (PointGroup): IoU below LOW is a negative, above HIGH a positive.
SCORE_IOU_LOW = 0.25
SCORE_IOU_HIGH = 0.75


def semantic_loss(logits: torch.Tensor, labels: torch.Tensor, ignore_index: int) -> torch.Tensor:
    """Cross-entropy of the semantic branch over all points; `ignore_index` points (objects
    of no training class) do not count."""
    return F.cross_entropy(logits, labels, ignore_index=ignore_index)


def offset_losses(pred_m: torch.Tensor, true_m: torch.Tensor, foreground: torch.Tensor,
                  unit_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PointGroup offset losses over foreground points: L1 of the offset error (per point,
    summed over x, y, z, in `unit_m` so it is O(1)), and the direction loss −cos between
    predicted and true offsets. Both 0 when there is no foreground point."""
    if not bool(foreground.any()):
        zero = pred_m.sum() * 0.0  # keeps the graph, so backward() still works
        return zero, zero
    p, t = pred_m[foreground], true_m[foreground]
    l1 = (p - t).abs().sum(dim=1).mean() / unit_m
    direction = -F.cosine_similarity(p, t, dim=1, eps=1e-8).mean()
    return l1, direction


def soft_iou_target(iou: torch.Tensor, low: float = SCORE_IOU_LOW,
                    high: float = SCORE_IOU_HIGH) -> torch.Tensor:
    """PointGroup's soft ScoreNet target: 0 below `low`, 1 above `high`, linear between."""
    return ((iou - low) / (high - low)).clamp(0.0, 1.0)


def score_loss(logits: torch.Tensor, iou: torch.Tensor) -> torch.Tensor:
    """BCE of the ScoreNet logits against the soft IoU target."""
    return F.binary_cross_entropy_with_logits(logits, soft_iou_target(iou))
