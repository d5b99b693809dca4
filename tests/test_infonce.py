"""The optional symmetric InfoNCE term (loss.infonce_weight): value, symmetry, several samples per place."""

import math

import pytest
import torch
import torch.nn.functional as F

from model.config import ModelConfig
from model.losses import asa_loss, symmetric_infonce
from model.network import ASANet


def by_hand(satellite: torch.Tensor, drone: torch.Tensor, labels: list[int], t: float) -> float:
    """The definition, one pair at a time: -log(e^l_ij / (e^l_ij + sum over other-label n of e^l_in)),
    averaged over each anchor's positives, the anchors, both directions and the heads."""
    heads = []
    for h in range(satellite.shape[1]):
        s, d = F.normalize(satellite[:, h], dim=-1), F.normalize(drone[:, h], dim=-1)
        directions = []
        for anchors, others in ((d, s), (s, d)):
            per_anchor = []
            for i in range(len(labels)):
                losses = []
                for j in range(len(labels)):
                    if labels[j] != labels[i]:
                        continue
                    positive = math.exp(float(anchors[i] @ others[j]) / t)
                    negatives = sum(math.exp(float(anchors[i] @ others[n]) / t)
                                    for n in range(len(labels)) if labels[n] != labels[i])  # fmt: skip
                    losses.append(-math.log(positive / (positive + negatives)))
                per_anchor.append(sum(losses) / len(losses))
            directions.append(sum(per_anchor) / len(per_anchor))
        heads.append(sum(directions) / 2)
    return sum(heads) / len(heads)


def features(seed: int, b: int = 6, h: int = 2, f: int = 5) -> torch.Tensor:
    return torch.randn(b, h, f, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("labels", [[0, 1, 2, 3, 4, 5], [3, 3, 3, 7, 7, 9], [1, 1, 2, 2, 2, 2]])
def test_equals_the_hand_computed_value(labels):
    satellite, drone = features(0), features(1)
    value = symmetric_infonce(satellite, drone, torch.tensor(labels), temperature=0.2)
    assert value.item() == pytest.approx(by_hand(satellite, drone, labels, 0.2), rel=1e-5)


def test_one_sample_per_place_is_the_clip_loss():
    satellite, drone, labels = features(2), features(3), torch.arange(6)
    logits = F.normalize(drone, dim=-1).transpose(0, 1) @ F.normalize(satellite, dim=-1).permute(1, 2, 0)
    clip = torch.stack([(F.cross_entropy(x / 0.1, labels) + F.cross_entropy(x.T / 0.1, labels)) / 2
                        for x in logits]).mean()  # fmt: skip
    assert symmetric_infonce(satellite, drone, labels, 0.1).item() == pytest.approx(clip.item(), rel=1e-6)


def test_is_symmetric_in_the_two_views():
    satellite, drone, labels = features(4), features(5), torch.tensor([0, 0, 1, 1, 2, 3])
    forward = symmetric_infonce(satellite, drone, labels)
    assert torch.allclose(forward, symmetric_infonce(drone, satellite, labels))
    assert not torch.allclose(forward, symmetric_infonce(satellite, drone, torch.arange(6)))


def test_is_near_zero_for_separated_embeddings_and_large_for_swapped_ones():
    labels = torch.tensor([0, 0, 0, 1, 1, 2])  # k copies of a place, as the sampler gives them
    places = torch.eye(3)[labels].unsqueeze(1)  # [B, 1, 3]: one orthogonal direction per place
    assert symmetric_infonce(places, places, labels, temperature=0.05).item() < 1e-6
    swapped = torch.eye(3)[labels.roll(3)].unsqueeze(1)
    assert symmetric_infonce(places, swapped, labels, temperature=0.05).item() > 10


def test_gradients_flow_to_both_views_and_a_batch_without_negatives_is_zero():
    satellite = features(6).requires_grad_()
    drone = features(7).requires_grad_()
    symmetric_infonce(satellite, drone, torch.tensor([0, 0, 1, 1, 2, 2])).backward()
    assert satellite.grad.abs().sum() > 0 and drone.grad.abs().sum() > 0
    satellite.grad = None
    lone = symmetric_infonce(satellite, drone, torch.zeros(6, dtype=torch.long))
    lone.backward()
    assert lone.item() == 0.0 and torch.isfinite(satellite.grad).all()


def test_asa_loss_adds_the_weighted_term_only_when_on():
    torch.manual_seed(0)
    net = ASANet(ModelConfig(backbone="vit_micro", img_size=32, num_classes=3)).train()
    outputs = net(torch.randn(4, 3, 32, 32), torch.randn(4, 3, 32, 32))
    labels = torch.tensor([0, 0, 1, 2])
    off = asa_loss(outputs, labels)
    assert off.infonce is None and "infonce" not in off.as_floats()
    on = asa_loss(outputs, labels, infonce_weight=0.5, infonce_temperature=0.1)
    expected = symmetric_infonce(outputs["satellite"].features, outputs["drone"].features, labels, 0.1)
    assert on.as_floats()["infonce"] == pytest.approx(expected.item())
    assert on.total.item() == pytest.approx(off.total.item() + 0.5 * expected.item(), rel=1e-6)
