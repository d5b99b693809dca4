"""Training objective of the paper (eq. 13-15), with FSRA's conventions: L = CE + cross-view triplet; plus an
optional symmetric InfoNCE term (off by default: the paper has none)."""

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


def symmetric_infonce(satellite: Tensor, drone: Tensor, labels: Tensor, temperature: float = 0.1) -> Tensor:
    """Symmetric InfoNCE across views with in-batch negatives, per head: features [B, H, F], labels [B].

    Logits are cosine similarities / `temperature` between every drone and every satellite sample. A batch
    holds several samples of a place (k x satellite sampling repeats each place k times in a row), so every
    same-label pair is a positive and no positive is another's negative: the loss of a positive pair (i, j)
    is -log(e^l_ij / (e^l_ij + sum over the other-label samples n of e^l_in)) = softplus(lse_n l_in - l_ij).
    Averaged over each anchor's positives, over the anchors, over the two directions (drone anchors against
    satellite samples, then the reverse) and over heads. With one sample per label this is the CLIP /
    Sample4Geo loss; an anchor without negatives contributes 0.
    """
    s = F.normalize(satellite.float(), dim=-1).transpose(0, 1)  # [H, B, F]
    d = F.normalize(drone.float(), dim=-1).transpose(0, 1)
    logits = d @ s.transpose(1, 2) / temperature  # [H, drone, satellite]
    same = labels.unsqueeze(1) == labels.unsqueeze(0)
    total = logits.new_zeros(logits.shape[0])
    for rows in (logits, logits.transpose(1, 2)):  # drone anchors, then satellite anchors
        # The finite minimum, not -inf: an anchor without negatives then gets ~0 loss and a zero gradient
        # (logsumexp over -inf only has a NaN gradient).
        masked = rows.masked_fill(same, torch.finfo(rows.dtype).min)
        negatives = masked.logsumexp(dim=2, keepdim=True)  # [H, B, 1]
        pair_loss = F.softplus(negatives - rows).masked_fill(~same, 0.0)
        total = total + (pair_loss.sum(dim=2) / same.sum(dim=1)).mean(dim=1)
    return (total / 2).mean()


@dataclass
class LossTerms:
    ce_satellite: Tensor
    ce_drone: Tensor
    triplet: Tensor
    triplet_weight: float = 1.0
    infonce: Tensor | None = None  # computed only when its weight is > 0
    infonce_weight: float = 0.0

    @property
    def total(self) -> Tensor:
        total = self.ce_satellite + self.ce_drone + self.triplet_weight * self.triplet
        return total if self.infonce is None else total + self.infonce_weight * self.infonce

    def as_floats(self) -> dict[str, float]:
        terms = {"ce_satellite": self.ce_satellite, "ce_drone": self.ce_drone, "triplet": self.triplet}
        if self.infonce is not None:
            terms["infonce"] = self.infonce
        return {k: v.item() for k, v in terms.items()} | {"total": self.total.item()}


def asa_loss(
    outputs: dict[str, ViewOutput],
    labels: Tensor,
    margin: float = 0.3,
    triplet_weight: float = 1.0,
    infonce_weight: float = 0.0,
    infonce_temperature: float = 0.1,
) -> LossTerms:
    """CE averaged over heads per view, summed over the two views, plus the cross-view triplet loss on the
    training features (after dropout), plus `infonce_weight` x symmetric InfoNCE on the same features."""
    sat, drone = outputs["satellite"], outputs["drone"]
    infonce = None
    if infonce_weight > 0:
        infonce = symmetric_infonce(sat.features, drone.features, labels, infonce_temperature)
    return LossTerms(
        ce_satellite=head_cross_entropy(sat.logits, labels),
        ce_drone=head_cross_entropy(drone.logits, labels),
        triplet=cross_view_triplet(sat.features, drone.features, labels, margin),
        triplet_weight=triplet_weight,
        infonce=infonce,
        infonce_weight=infonce_weight,
    )
