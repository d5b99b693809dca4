"""EMA of weights (optim.ema_decay) and the other training levers wired through asa-train."""

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from model.checkpoint import read_metadata
from model.cli.strip import main as strip_main
from model.config import TrainConfig
from model.ema import WeightEma
from model.train import ConfigError, train
from tests.support.u1652 import CLASSES, write_train_root


def test_ema_equals_the_hand_computed_average():
    live = nn.Sequential(nn.Linear(2, 1), nn.BatchNorm1d(1))
    with torch.no_grad():
        live[0].weight.fill_(1.0)
    ema = WeightEma(live, decay=0.9)
    values = [3.0, -1.0, 5.0]
    expected = 1.0
    for value in values:
        with torch.no_grad():
            live[0].weight.fill_(value)
            live[1].num_batches_tracked.fill_(int(value) + 10)
        ema.update(live)
        expected = 0.9 * expected + 0.1 * value
    assert torch.allclose(ema.model[0].weight, torch.full((1, 2), expected))  # 0.9^3 + ... by hand
    assert expected == pytest.approx(0.9**3 * 1 + 0.9**2 * 0.1 * 3 + 0.9 * 0.1 * -1 + 0.1 * 5)
    assert ema.model[1].num_batches_tracked.item() == 15  # integer buffers are copied
    assert ema.updates == 3 and not ema.model.training
    assert not any(p.requires_grad for p in ema.model.parameters())
    restored = WeightEma(live, decay=0.9)
    restored.load_state_dict(ema.state_dict())
    assert torch.equal(restored.model[0].weight, ema.model[0].weight) and restored.updates == 3
    with pytest.raises(ValueError, match="decay"):
        WeightEma(live, decay=0.5).load_state_dict(ema.state_dict())


@pytest.fixture(scope="module")
def train_root(tmp_path_factory) -> Path:
    return write_train_root(tmp_path_factory.mktemp("u1652"))


def config(root: Path, epochs: int, **sections) -> TrainConfig:
    tree = {
        "model": {"backbone": "vit_micro", "img_size": 32, "stem": "conv", "patch_size": 8},
        "data": {"root": str(root), "satellite_repeats": 2, "workers": 0},
        "optim": {
            "batch_size": 4,
            "epochs": epochs,
            "milestones": [2],
            "ema_decay": 0.8,
            "bn_recalibration_batches": 1,
        },
        "run": {"checkpoint_every": 5, "seed": 1},
    }
    for section, values in sections.items():
        tree.setdefault(section, {}).update(values)
    return TrainConfig.model_validate(tree)


def test_checkpoints_hold_the_ema_weights_and_resume_continues_identically(train_root, tmp_path, capsys):
    full = config(train_root, 3)
    train(full, tmp_path / "straight")
    train(config(train_root, 1), tmp_path / "split")
    train(full, tmp_path / "split", resume=True)
    runs = [tmp_path / "straight", tmp_path / "split"]
    weights = [load_file(str(run / "last.safetensors")) for run in runs]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    states = [torch.load(run / "last.state.pt", weights_only=False) for run in runs]
    assert all(torch.equal(states[0]["live_model"][k], v) for k, v in states[1]["live_model"].items())
    assert states[0]["ema"]["updates"] == states[1]["ema"]["updates"] == 6  # 2 steps x 3 epochs
    _, extra = read_metadata(runs[0] / "last.safetensors")
    assert extra == {
        "epoch": 3,
        "weights": "ema",
        "ema_decay": 0.8,
        "ema_updates": 6,
        "bn_recalibration_batches": 1,
    }
    live = states[0]["live_model"]
    assert any(not torch.equal(live[k], weights[0][k]) for k in live)  # the EMA is not the live model
    assert all(torch.equal(states[0]["ema"]["model"][k], weights[0][k]) for k in weights[0])
    with pytest.raises(ConfigError, match="ema_decay"):
        train(config(train_root, 4, optim={"ema_decay": None}), tmp_path / "split", resume=True)
    # `strip --live` writes the live weights of the EMA run, and refuses a run without an EMA
    live_file = tmp_path / "live.safetensors"
    assert strip_main([str(runs[0] / "last.safetensors"), str(live_file), "--live"]) == 0
    stripped = load_file(str(live_file))
    assert stripped and all(torch.equal(live[k], v) for k, v in stripped.items())
    assert read_metadata(live_file)[1] == {"epoch": 3, "weights": "live"}
    train(config(train_root, 1, optim={"ema_decay": None}), tmp_path / "plain")
    assert strip_main([str(tmp_path / "plain" / "last.safetensors"), str(live_file), "--live"]) == 2
    assert "without an EMA" in capsys.readouterr().err


def test_infonce_geo_negatives_and_augmentations_train_together(train_root, tmp_path):
    levers = {
        "data": {
            "geo_hard_negatives": True,
            "augment": {"drone_rotation": 30, "crop_scale": 0.6, "haze": 0.3},
        },
        "loss": {"infonce_weight": 0.5, "infonce_temperature": 0.1},
    }
    with pytest.raises(ConfigError, match=r"geotags\.csv"):  # University-1652 has none
        train(config(train_root, 1, **levers), tmp_path / "none")
    geotags = tmp_path / "geotags.csv"
    geotags.write_text(
        "id,split,lat,lon\n" + "".join(f"{c},train,47.{i},8.0\n" for i, c in enumerate(CLASSES[:3]))
    )
    levers["data"]["train_geotags"] = str(geotags)
    with pytest.raises(ConfigError, match=r"no row for training place\(s\) \['0004'\]"):
        train(config(train_root, 1, **levers), tmp_path / "partial")
    with geotags.open("a") as f:
        f.write(f"{CLASSES[3]},train,47.9,8.0\n")
    train(config(train_root, 2, **levers), tmp_path / "run")
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {"infonce", "triplet", "total"} <= set(log[0]["loss"]) and log[1]["loss"]["infonce"] > 0


def test_trainer_evaluates_and_saves_the_ema_copy_and_uses_the_geographic_sampler(train_root, tmp_path):
    from model.data import GeoNeighbourSampler, SatelliteRepeatSampler
    from model.runtime import start_processes
    from model.train import build_trainer

    geotags = tmp_path / "geotags.csv"
    geotags.write_text("id,lat,lon\n" + "".join(f"{c},47.{i},8.0\n" for i, c in enumerate(CLASSES)))
    processes = start_processes("cpu")
    plain = build_trainer(config(train_root, 1, optim={"ema_decay": None}), tmp_path / "a", processes)
    assert plain.saved_model is plain.model and type(plain.sampler) is SatelliteRepeatSampler
    data = {"geo_hard_negatives": True, "train_geotags": str(geotags)}
    trainer = build_trainer(config(train_root, 1, data=data), tmp_path / "b", processes)
    assert trainer.saved_model is trainer.ema.model and trainer.saved_model is not trainer.model
    assert isinstance(trainer.sampler, GeoNeighbourSampler) and trainer.sampler.group == 4 // 2
