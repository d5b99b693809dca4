"""Two-branch network, ClassBlock, descriptor and losses."""

import math

import pytest
import torch
import torch.nn.functional as F

from model.config import ModelConfig
from model.losses import asa_loss, cross_view_triplet, head_cross_entropy
from model.network import ASANet, ClassBlock
from tests.support.models import give_trained_like_final_norm

TINY = ModelConfig(backbone="vit_micro", img_size=64, num_parts=2, num_classes=6)


@pytest.fixture(scope="module")
def net() -> ASANet:
    torch.manual_seed(0)
    return give_trained_like_final_norm(ASANet(TINY))


def test_config_validation():
    assert ModelConfig().descriptor_dim == 1536  # the paper's K = 2 at 512-d per head
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(img_size=250)
    with pytest.raises(ValueError, match="extra"):
        ModelConfig(num_part=3)
    with pytest.raises(ValueError):
        ModelConfig(strategy="median")
    with pytest.raises(ValueError, match="unknown backbone"):
        ModelConfig(backbone="resnet50")
    with pytest.raises(ValueError, match="exceeds"):
        ModelConfig(backbone="vit_micro", img_size=32, num_parts=8)


def test_classblock_init_and_modes():
    torch.manual_seed(0)
    block = ClassBlock(384, 701)
    linear, bn = block.add_block[0], block.add_block[1]
    assert linear.bias.abs().sum() == 0 and bn.weight.eq(1).all() and bn.bias.eq(0).all()
    assert linear.weight.std().item() == pytest.approx(math.sqrt(2 / 512), rel=0.05)  # kaiming fan_out
    assert block.classifier.weight.std().item() == pytest.approx(0.001, rel=0.05)
    x = torch.randn(16, 384)
    logits, train_feature = block(x)
    assert logits.shape == (16, 701) and train_feature.shape == (16, 512)
    assert (train_feature == 0).float().mean() > 0.3  # dropout 0.5 is active in training
    block.eval()
    _, eval_feature = block(x)
    expected = F.batch_norm(linear(x), bn.running_mean, bn.running_var, bn.weight, bn.bias, eps=bn.eps)
    torch.testing.assert_close(eval_feature, expected)


def test_training_forward_shapes_and_shared_weights(net):
    net.train()
    out = net(torch.randn(4, 3, 64, 64), torch.randn(4, 3, 64, 64))
    for view in ("satellite", "drone"):
        assert out[view].logits.shape == (4, 3, 6) and out[view].features.shape == (4, 3, 512)
    # One backbone and one set of heads serve both views.
    assert (
        len(net.heads) == 3 and sum(1 for _ in net.backbone.modules() if isinstance(_, torch.nn.Conv2d)) == 1
    )


def test_describe_is_unit_norm_and_flip_sums_both_images(net):
    net.eval()
    images = torch.randn(3, 3, 64, 64)
    d = net.describe(images)
    assert d.shape == (3, TINY.descriptor_dim) and not d.requires_grad
    torch.testing.assert_close(d.norm(dim=1), torch.ones(3))
    with torch.no_grad():
        heads = net.head_features(images) + net.head_features(images.flip(-1))
    expected = (F.normalize(heads, dim=-1) / math.sqrt(3)).flatten(1)
    torch.testing.assert_close(d, expected, rtol=1e-4, atol=1e-5)
    # Each head block has norm 1/sqrt(K+1): a dot product is the mean per-head cosine.
    torch.testing.assert_close(d.view(3, 3, 512).norm(dim=-1), torch.full((3, 3), 1 / math.sqrt(3)))
    no_flip = net.describe(images, flip=False)
    assert not torch.allclose(no_flip, d)
    # Batch size does not change a descriptor.
    more = torch.cat([images, torch.randn(5, 3, 64, 64)])
    for batch in (more[:1], more[:2], more):
        torch.testing.assert_close(net.describe(batch)[:1], d[:1], rtol=1e-4, atol=1e-5)


def test_describe_refuses_training_mode(net):
    net.train()
    with pytest.raises(RuntimeError, match="eval"):
        net.describe(torch.randn(1, 3, 64, 64))


def test_cross_entropy_averages_heads():
    logits = torch.randn(5, 3, 7)
    labels = torch.randint(0, 7, (5,))
    expected = sum(F.cross_entropy(logits[:, h], labels) for h in range(3)) / 3
    torch.testing.assert_close(head_cross_entropy(logits, labels), expected)


def manual_triplet(anchor, anchor_labels, other, other_labels, margin):
    """Loop formulation for one head."""
    a, o = F.normalize(anchor, dim=-1), F.normalize(other, dim=-1)
    losses = []
    for i in range(len(a)):
        d = (o - a[i]).norm(dim=-1)
        pos, neg = d[other_labels == anchor_labels[i]], d[other_labels != anchor_labels[i]]
        if len(pos) and len(neg):
            losses.append(F.relu(pos.max() - neg.min() + margin))
    return losses


def test_triplet_is_cross_view_batch_hard():
    torch.manual_seed(2)
    sat, drone = torch.randn(6, 2, 16), torch.randn(6, 2, 16)
    labels = torch.tensor([0, 0, 1, 1, 2, 3])
    per_head = []
    for h in range(2):
        terms = manual_triplet(drone[:, h], labels, sat[:, h], labels, 0.3)
        terms += manual_triplet(sat[:, h], labels, drone[:, h], labels, 0.3)
        per_head.append(torch.stack(terms).mean())
    torch.testing.assert_close(cross_view_triplet(sat, drone, labels, 0.3), torch.stack(per_head).mean())
    # Same-view samples never serve as negatives: two near-identical drones of different buildings change
    # nothing when satellites are far from both.
    far = torch.zeros(2, 2, 16)
    far[..., 0] = 1.0
    near = torch.zeros(2, 2, 16)
    near[..., 1] = 1.0
    near[1, :, 2] = 0.01
    assert cross_view_triplet(far, near, torch.tensor([0, 1]), 0.3).item() == pytest.approx(0.3, abs=1e-3)


def test_triplet_without_negatives_does_not_crash():
    labels = torch.tensor([4, 4, 4])
    feats = torch.randn(3, 3, 8, requires_grad=True)
    loss = cross_view_triplet(feats, torch.randn(3, 3, 8), labels)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(feats.grad).all()


def test_total_loss_backpropagates(net):
    net.train()
    torch.manual_seed(3)
    out = net(torch.randn(4, 3, 64, 64), torch.randn(4, 3, 64, 64))
    terms = asa_loss(out, torch.tensor([0, 1, 2, 3]))
    total = terms.total
    assert total.item() == pytest.approx(
        sum(v for k, v in terms.as_floats().items() if k != "total"), rel=1e-6
    )
    assert terms.ce_satellite.item() == pytest.approx(math.log(6), rel=0.05)  # near-uniform logits at init
    net.zero_grad()
    total.backward()
    assert net.backbone.patch_embed.proj.weight.grad.abs().sum() > 0
    assert all(h.classifier.weight.grad.abs().sum() > 0 for h in net.heads)


def test_few_sgd_steps_lower_the_loss():
    torch.manual_seed(4)
    model = ASANet(TINY)
    model.train()
    sat, drone = torch.randn(6, 3, 64, 64), torch.randn(6, 3, 64, 64)
    labels = torch.tensor([0, 1, 2, 3, 4, 5])
    opt = torch.optim.SGD(model.parameters(), lr=0.05, momentum=0.9)
    losses = []
    for _ in range(8):
        opt.zero_grad()
        loss = asa_loss(model(sat, drone), labels).total
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]
