"""BatchNorm statistics re-estimated for the saved weights (model/batchnorm.py and its command)."""

from pathlib import Path

import pytest
import torch
from pydantic import ValidationError
from safetensors.torch import load_file

from model.batchnorm import batchnorm_layers, recalibrate_batchnorm, training_batches
from model.config import ModelConfig, OptimConfig, TrainConfig
from model.data import University1652Train
from model.network import ASANet
from model.train import train
from tests.support.u1652 import write_train_root

SMALL = {"backbone": "vit_micro", "img_size": 32, "stem": "conv", "patch_size": 8, "num_classes": 4}


@pytest.fixture(scope="module")
def train_root(tmp_path_factory) -> Path:
    return write_train_root(tmp_path_factory.mktemp("u1652"))


def recorded_inputs(model: ASANet, batches: list[torch.Tensor]) -> dict[torch.nn.Module, list[torch.Tensor]]:
    """Each BN layer's input for each batch, recorded during a recalibration."""
    seen: dict[torch.nn.Module, list[torch.Tensor]] = {layer: [] for layer in batchnorm_layers(model)}
    hooks = [
        layer.register_forward_pre_hook(lambda m, args: seen[m].append(args[0].detach().clone()))
        for layer in seen
    ]
    recalibrate_batchnorm(model, batches)
    for hook in hooks:
        hook.remove()
    return seen


def test_statistics_are_the_equal_weight_average_over_the_batches():
    torch.manual_seed(0)
    model = ASANet(ModelConfig(**SMALL)).train()
    layers = batchnorm_layers(model)
    assert len(layers) == 3 + 3  # one per head, three in the conv stem (stride 8)
    for layer in layers:  # statistics that belong to other weights
        layer.running_mean.fill_(5.0)
        layer.running_var.fill_(1e3)
    parameters = {k: v.clone() for k, v in model.named_parameters()}
    batches = [torch.randn(6, 3, 32, 32) for _ in range(3)]
    seen = recorded_inputs(model, batches)
    for layer, inputs in seen.items():
        dims = [0, 2, 3] if inputs[0].dim() == 4 else [0]
        mean = torch.stack([x.mean(dims) for x in inputs]).mean(0)
        var = torch.stack([x.var(dims, unbiased=True) for x in inputs]).mean(0)
        assert len(inputs) == 3
        assert torch.allclose(layer.running_mean, mean, atol=1e-6)
        assert torch.allclose(layer.running_var, var, rtol=1e-5, atol=1e-9)
        assert layer.momentum == 0.1  # restored
    assert model.training and all(m.training for m in model.modules())  # the mode is restored
    assert all(torch.equal(v, parameters[k]) for k, v in model.named_parameters())
    before = [layer.running_var.clone() for layer in layers]
    recalibrate_batchnorm(model.eval(), batches)  # no dropout or drop-path: the same statistics again
    assert not model.training
    assert all(torch.equal(a, layer.running_var) for a, layer in zip(before, layers, strict=True))


def test_no_batches_is_an_error():
    with pytest.raises(ValueError, match="no batches"):
        recalibrate_batchnorm(ASANet(ModelConfig(**SMALL)), [])


def test_training_batches_are_fixed_by_the_seed_and_leave_the_global_rng_alone(train_root):
    dataset = University1652Train(train_root, size=32)
    rng = torch.get_rng_state()
    first = list(training_batches(dataset, 2, 3, seed=7))
    assert torch.equal(rng, torch.get_rng_state())
    assert [x.shape for x in first] == [(3, 3, 32, 32)] * 4  # satellite, drone, satellite, drone
    again = list(training_batches(dataset, 2, 3, seed=7, workers=1))
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    other = list(training_batches(dataset, 2, 3, seed=8))
    assert not all(torch.equal(a, b) for a, b in zip(first, other, strict=True))


def test_an_ema_without_statistics_of_its_own_is_refused():
    with pytest.raises(ValidationError, match="bn_recalibration_batches"):
        OptimConfig(ema_decay=0.99)
    assert OptimConfig(ema_decay=0.99, bn_recalibration_batches=2).bn_recalibration_batches == 2


def config(root: Path, **optim) -> TrainConfig:
    return TrainConfig.model_validate({
        "model": {k: v for k, v in SMALL.items() if k != "num_classes"},
        "data": {"root": str(root), "satellite_repeats": 2, "workers": 0},
        "optim": {"batch_size": 4, "epochs": 2, "milestones": [1], **optim},
        "run": {"seed": 3},
    })  # fmt: skip


def test_saved_ema_weights_carry_statistics_of_their_own_and_the_live_weights_are_untouched(
    train_root, tmp_path
):
    train(config(train_root, ema_decay=0.9, bn_recalibration_batches=2), tmp_path / "ema")
    train(config(train_root), tmp_path / "plain")
    saved = load_file(str(tmp_path / "ema" / "last.safetensors"))
    state = torch.load(tmp_path / "ema" / "last.state.pt", weights_only=False)
    # the EMA never feeds back into training: its run's live weights are those of a run without it
    plain = load_file(str(tmp_path / "plain" / "last.safetensors"))
    assert all(torch.equal(state["live_model"][k], v) for k, v in plain.items())
    # the saved statistics are those of the EMA weights on the fixed batches of the last epoch
    model = ASANet(ModelConfig(**SMALL))
    model.load_state_dict(saved)
    dataset = University1652Train(train_root, size=32)
    recalibrate_batchnorm(model, training_batches(dataset, 2, 4, seed=3 * 10_007 + 2))
    for key, value in model.state_dict().items():
        if "running_" in key:
            assert torch.allclose(saved[key], value, rtol=1e-5, atol=1e-7), key
            assert not torch.allclose(saved[key], state["live_model"][key], rtol=1e-3), key


def test_the_trainer_and_the_command_give_the_same_statistics_and_training_is_unchanged(
    train_root, tmp_path, capsys
):
    from model.checkpoint import read_metadata, save_checkpoint
    from model.cli.recalibrate import main as recalibrate_main

    train(config(train_root), tmp_path / "plain")
    train(config(train_root, bn_recalibration_batches=2), tmp_path / "recal")
    plain = load_file(str(tmp_path / "plain" / "last.safetensors"))
    recal = load_file(str(tmp_path / "recal" / "last.safetensors"))
    stats = [k for k in plain if "running_" in k or "num_batches_tracked" in k]
    assert stats and all(torch.equal(plain[k], recal[k]) for k in plain if k not in stats)
    assert not any(torch.allclose(plain[k], recal[k]) for k in stats if "running_" in k)
    assert read_metadata(tmp_path / "recal" / "last.safetensors")[1]["bn_recalibration_batches"] == 2
    cfg = tmp_path / "recal" / "config.yaml"  # the run's resolved config
    out = tmp_path / "again.safetensors"
    assert (
        recalibrate_main([str(tmp_path / "plain" / "last.safetensors"), str(out), "--config", str(cfg)]) == 0
    )
    again = load_file(str(out))
    assert all(torch.equal(again[k], recal[k]) for k in recal)
    assert read_metadata(out)[1] == {"epoch": 2, "bn_recalibration_batches": 2}
    argv = [
        str(tmp_path / "plain" / "last.safetensors"),
        str(out),
        "--config",
        str(tmp_path / "plain" / "config.yaml"),
    ]
    assert recalibrate_main(argv) == 2 and "bn_recalibration_batches is 0" in capsys.readouterr().err
    model = ASANet(ModelConfig(**SMALL))
    save_checkpoint(tmp_path / "no-epoch.safetensors", model)
    argv = [str(tmp_path / "no-epoch.safetensors"), str(out), "--config", str(cfg)]
    assert recalibrate_main(argv) == 2 and "records no epoch" in capsys.readouterr().err
