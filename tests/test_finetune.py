"""Fine-tuning a large backbone (issue 17): LoRA adapters (frozen weights stay untouched, merge back exactly,
checkpoints round-trip), training only the last blocks, per-group learning rates, gradient checkpointing."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import pytest
import torch

from model.checkpoint import load_checkpoint, save_checkpoint
from model.config import ModelConfig, TrainConfig
from model.export import DescriptorGraph
from model.lora import LoRALinear, merge_lora
from model.losses import asa_loss
from model.network import ASANet
from model.train import (
    Trainer,
    build_optimizer,
    freeze_for_tuning,
    load_config,
    parameter_counts,
    uses_grad_scaler,
)
from model.vit import load_backbone_state
from tests.support import REPO
from tests.support.models import give_trained_like_final_norm

SMALL = {"backbone": "vit_micro", "img_size": 64, "num_classes": 4, "drop_path": 0.0}


def model_and_optimizer(**overrides):
    model_fields = {k: overrides.pop(k) for k in list(overrides) if k in ModelConfig.model_fields}
    config = TrainConfig(model=SMALL | model_fields, optim={"optimizer": "adamw", **overrides})
    torch.manual_seed(0)
    model = ASANet(config.model)
    freeze_for_tuning(model, config)
    return model, build_optimizer(model, config), config


def one_step(model: ASANet, optimizer: torch.optim.Optimizer) -> None:
    model.train()
    generator = torch.Generator().manual_seed(1)
    satellite, drone = (torch.randn(4, 3, 64, 64, generator=generator) for _ in range(2))
    terms = asa_loss(model(satellite, drone), torch.tensor([0, 1, 2, 3]), 0.3, 1.0, 0.0, 0.1)
    optimizer.zero_grad()
    terms.total.backward()
    optimizer.step()


def test_lora_trains_only_the_adapters_and_the_heads():
    model, optimizer, _ = model_and_optimizer(lora_rank=4, lr_adapters=0.01)
    frozen = {k: v.clone() for k, v in model.backbone.state_dict().items() if "lora_" not in k}
    heads = model.heads[0].add_block[0].weight.clone()
    b_before = model.backbone.blocks[0].attn.qkv.lora_B.clone()
    one_step(model, optimizer)
    after = model.backbone.state_dict()
    assert all(torch.equal(after[k], v) for k, v in frozen.items())  # weights, norms, tokens, positions
    assert not torch.equal(model.backbone.blocks[0].attn.qkv.lora_B, b_before)  # the update moved
    assert not torch.equal(model.heads[0].add_block[0].weight, heads)
    groups = {g["name"]: g for g in optimizer.param_groups}
    assert set(groups) == {"adapters", "heads"} and groups["adapters"]["lr"] == 0.01
    blocks = len(model.backbone.blocks)
    assert len(groups["adapters"]["params"]) == blocks * 4 * 2  # qkv, proj, fc1, fc2: A and B each
    total, trainable = parameter_counts(model)
    assert trainable < 0.5 * total


def test_a_fresh_adapter_is_the_identity_and_merges_back_exactly():
    base = torch.nn.Linear(32, 48)
    x = torch.randn(5, 7, 32)
    adapted = LoRALinear(base, rank=4, alpha=8)
    assert torch.equal(adapted(x), base(x))  # B = 0 at the start: the pretrained function
    with torch.no_grad():
        adapted.lora_B.normal_()
    merged = adapted.merged()
    assert type(merged) is torch.nn.Linear
    assert not torch.allclose(merged(x), base(x), atol=1e-3)
    assert torch.allclose(merged(x), adapted(x), atol=1e-5)


def test_an_adapted_checkpoint_reloads_and_describes_identically(tmp_path):
    model, optimizer, _ = model_and_optimizer(lora_rank=4)
    give_trained_like_final_norm(model, seed=3)
    one_step(model, optimizer)
    path = save_checkpoint(tmp_path / "adapted.safetensors", model.eval())
    reloaded = load_checkpoint(path).eval()
    images = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    assert torch.equal(reloaded.describe(images), model.describe(images))
    merged = DescriptorGraph(model, flip=True, kmeans_rounds=50, standard_ops=True).eval()
    assert not any(isinstance(m, LoRALinear) for m in merged.modules())  # export sees plain layers
    with torch.no_grad():
        assert torch.allclose(merged(images), model.describe(images), atol=1e-5)
    assert merge_lora(reloaded) == 4 * len(reloaded.backbone.blocks)


def test_pretrained_weights_load_into_an_adapted_model_without_missing_adapters():
    plain = ASANet(ModelConfig(**SMALL))
    adapted = ASANet(ModelConfig(**SMALL, lora_rank=2))
    report = load_backbone_state(adapted.backbone, plain.backbone.state_dict())
    assert report.missing == [] and report.unexpected == []
    assert torch.equal(adapted.backbone.blocks[1].mlp.fc1.weight, plain.backbone.blocks[1].mlp.fc1.weight)


@pytest.mark.parametrize("n", [0, 1])
def test_only_the_last_blocks_train(n):
    model, optimizer, _ = model_and_optimizer(trainable_blocks=n)
    backbone = model.backbone
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    one_step(model, optimizer)
    last = len(backbone.blocks) - 1
    for key, value in backbone.state_dict().items():
        trains = n and (key.startswith(f"blocks.{last}.") or key.startswith("norm."))
        assert torch.equal(value, before[key]) != bool(trains), key
    names = {g["name"] for g in optimizer.param_groups}
    assert names == ({"backbone", "heads"} if n else {"heads"})


def test_gradient_checkpointing_gives_the_same_gradients():
    grads = []
    for checkpointing in (False, True):
        model, optimizer, _ = model_and_optimizer()
        model.backbone.grad_checkpointing = checkpointing
        one_step(model, optimizer)
        grads.append(torch.cat([p.grad.flatten() for p in model.backbone.parameters()]))
    assert torch.allclose(grads[0], grads[1], atol=1e-6)


@pytest.mark.parametrize("config", [TrainConfig(), load_config(REPO / "configs" / "asa-u1652-vits-256.yaml")])
def test_the_defaults_and_the_paper_config_are_the_papers(config):
    assert config.model.lora_rank == 0 and config.optim.trainable_blocks is None
    assert not config.run.grad_checkpointing and config.run.amp_dtype == "float16"


def test_the_dinov2_recipe_builds_an_adapted_vit_b14_with_registers():
    config = load_config(REPO / "configs" / "asa-u1652-dinov2-vitb14.yaml")
    model = ASANet(config.model.model_copy(update={"num_classes": 701}))
    freeze_for_tuning(model, config)
    total, trainable = parameter_counts(model)
    assert model.backbone.spec.registers == 4 and model.backbone.num_patches == 400  # 280 px / 14
    assert 86e6 < total < 95e6 and trainable < 0.1 * total


@pytest.mark.parametrize("amp_dtype, scaled", [("float16", True), ("bfloat16", False)])
def test_cuda_autocast_runs_in_the_chosen_type_and_only_float16_scales_the_loss(amp_dtype, scaled):
    config = TrainConfig(run={"amp_dtype": amp_dtype})
    cuda = torch.device("cuda")
    fake = SimpleNamespace(processes=SimpleNamespace(device=cuda), config=config)
    with warnings.catch_warnings():  # this CPU build says CUDA is unavailable; the type is what is checked
        warnings.simplefilter("ignore")
        assert Trainer.autocast(fake).fast_dtype == getattr(torch, amp_dtype)
    assert uses_grad_scaler(config, cuda) == scaled
    assert not uses_grad_scaler(config, torch.device("cpu"))
