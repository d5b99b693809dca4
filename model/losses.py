"""Training objective of the paper (eq. 13-15), with FSRA's conventions: L = CE + cross-view triplet."""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor

from model.network import ViewOutput


def head_cross_entropy(logits: Tensor, labels: Tensor) -> Tensor:
    """CE of every head against the labels, averaged over heads: logits [B, H, C], labels [B]."""
    b, h, c = logits.shape
    return F.cross_entropy(logits.reshape(b * h, c).float(), labels.repeat_interleave(h))


def cross_view_triplet(satellite: Tensor, drone: Tensor, labels: Tensor, margin: float = 0.3) -> Tensor:
    """Batch-hard triplet loss across views, per head: features [B, H, F] of both views, shared labels [B].

    Drone anchors are compared with satellite samples and satellite anchors with drone samples (positives and
    negatives always come from the other view), on L2-normalised features: hardest positive, hardest
    negative, hinge at `margin`. Mean over the anchors of both directions that have a negative, then over
    heads; 0 when no anchor has one.
    """
    s = F.normalize(satellite.float(), dim=-1).transpose(0, 1)  # [H, B, F]
    d = F.normalize(drone.float(), dim=-1).transpose(0, 1)
    # Unit vectors: ||d - s||^2 = 2 - 2 d.s (one batched product; cdist's backward is several times slower).
    dist = (2 - 2 * d @ s.transpose(1, 2)).clamp(min=1e-12).sqrt()  # [H, drone, satellite]
    same = labels.unsqueeze(1) == labels.unsqueeze(0)  # symmetric: both views carry the same labels
    positives = dist.masked_fill(~same, float("-inf"))
    negatives = dist.masked_fill(same, float("inf"))
    has_negative = (~same).any(dim=1)  # every anchor has a positive: its own pair
    total = dist.new_zeros(dist.shape[0])
    for other_view in (2, 1):  # drone anchors over satellite samples, then satellite anchors over drones
        hinge = F.relu(positives.amax(other_view) - negatives.amin(other_view) + margin)
        total = total + hinge.masked_fill(~has_negative, 0.0).sum(dim=1)
    return (total / (2 * has_negative.sum()).clamp(min=1)).mean()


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
