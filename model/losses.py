"""Training objective of the paper (eq. 13-15), with FSRA's conventions: L = CE + cross-view triplet."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from model.network import ViewOutput


def head_cross_entropy(logits: Tensor, labels: Tensor) -> Tensor:
    """CE of every head against the labels, averaged over heads: logits [B, H, C], labels [B]."""
    b, h, c = logits.shape
    return F.cross_entropy(logits.reshape(b * h, c).float(), labels.repeat_interleave(h))


def batch_hard_triplet(
    anchors: Tensor, anchor_labels: Tensor, others: Tensor, other_labels: Tensor, margin: float
) -> Tensor:
    """Batch-hard triplet terms for anchors of one view against samples of the other view, per head.

    anchors [B, H, F], others [M, H, F] (L2-normalised here); returns (loss per anchor and head [B, H],
    valid mask [B, 1]). An anchor without a positive or without a negative in the other view is invalid.
    """
    a = F.normalize(anchors.float(), dim=-1).transpose(0, 1)  # [H, B, F]
    o = F.normalize(others.float(), dim=-1).transpose(0, 1)  # [H, M, F]
    dist = torch.cdist(a, o)  # [H, B, M]
    same = (anchor_labels.unsqueeze(1) == other_labels.unsqueeze(0)).unsqueeze(0)  # [1, B, M]
    hardest_pos = dist.masked_fill(~same, float("-inf")).max(dim=2).values
    hardest_neg = dist.masked_fill(same, float("inf")).min(dim=2).values
    valid = same.any(dim=2) & (~same).any(dim=2)  # [1, B]
    losses = F.relu(hardest_pos - hardest_neg + margin).masked_fill(~valid, 0.0)
    return losses.transpose(0, 1), valid.transpose(0, 1)


def cross_view_triplet(satellite: Tensor, drone: Tensor, labels: Tensor, margin: float = 0.3) -> Tensor:
    """Drone anchors against satellite samples and the reverse (positives and negatives always come from the
    other view); mean over valid anchors of both directions, averaged over heads. 0 when nothing is valid."""
    loss_d, valid_d = batch_hard_triplet(drone, labels, satellite, labels, margin)
    loss_s, valid_s = batch_hard_triplet(satellite, labels, drone, labels, margin)
    total = loss_d.sum(dim=0) + loss_s.sum(dim=0)  # [H]
    count = (valid_d.sum() + valid_s.sum()).clamp(min=1)
    return (total / count).mean()


@dataclass
class LossTerms:
    ce_satellite: Tensor
    ce_drone: Tensor
    triplet: Tensor
    triplet_weight: float = 1.0

    @property
    def total(self) -> Tensor:
        return self.ce_satellite + self.ce_drone + self.triplet_weight * self.triplet

    def as_floats(self) -> dict[str, float]:
        return {
            "ce_satellite": self.ce_satellite.item(),
            "ce_drone": self.ce_drone.item(),
            "triplet": self.triplet.item(),
            "total": self.total.item(),
        }


def asa_loss(
    outputs: dict[str, ViewOutput], labels: Tensor, margin: float = 0.3, triplet_weight: float = 1.0
) -> LossTerms:
    """CE averaged over heads per view, summed over the two views, plus the cross-view triplet loss on the
    training features (after dropout)."""
    sat, drone = outputs["satellite"], outputs["drone"]
    return LossTerms(
        ce_satellite=head_cross_entropy(sat.logits, labels),
        ce_drone=head_cross_entropy(drone.logits, labels),
        triplet=cross_view_triplet(sat.features, drone.features, labels, margin),
        triplet_weight=triplet_weight,
    )
