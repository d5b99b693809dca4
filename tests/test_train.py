"""asa-train: configuration, the training loop, resume and DDP on a tiny generated set."""

import json
import os
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file

from model.config import TrainConfig
from model.network import ASANet
from model.runtime import Processes, yield_to_the_model
from model.train import ConfigError, build_trainer, load_config, train
from tests.support import REPO
from tests.support.servers import free_port
from tests.support.u1652 import CLASSES, write_train_root


@pytest.fixture(scope="module")
def train_root(tmp_path_factory) -> Path:
    return write_train_root(tmp_path_factory.mktemp("u1652"))


def tiny_config(root: Path, epochs: int = 3, **sections) -> TrainConfig:
    tree = {
        "model": {"backbone": "vit_micro", "img_size": 32, "num_parts": 2},
        "data": {"root": str(root), "satellite_repeats": 2, "workers": 0},
        "optim": {
            "batch_size": 4,
            "epochs": epochs,
            "lr_heads": 0.01,
            "lr_backbone": 0.003,
            "milestones": [2],
        },
        "run": {"checkpoint_every": 2, "seed": 3},
    }
    for section, values in sections.items():
        tree.setdefault(section, {}).update(values)
    return TrainConfig.model_validate(tree)


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_paper_config_builds_the_paper_model():
    config = load_config(REPO / "configs" / "asa-u1652-vits-256.yaml")
    assert (
        config.optim.batch_size == 8 and config.optim.epochs == 120 and config.optim.milestones == [70, 110]
    )
    assert (config.optim.lr_heads, config.optim.lr_backbone) == (0.01, 0.003) and config.optim.nesterov
    assert config.data.satellite_repeats == 3 and config.loss.triplet_margin == 0.3
    model = ASANet(config.model.model_copy(update={"num_classes": 701}))
    assert model.backbone.embed_dim == 768 and len(model.backbone.blocks) == 8 and model.backbone.grid == 16
    assert config.model.num_parts == 2 and config.model.descriptor_dim == 1536


def test_config_errors_name_the_key(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("optim:\n  batch_sise: 8\n")
    with pytest.raises(ConfigError, match=r"optim\.batch_sise"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"optim\.lr_heads"):
        load_config(None, ["optim.lr_heads=-1"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(None, ["optim.epochs"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "absent.yaml")
    assert load_config(None, ["optim.milestones=[5, 9]", "model.strategy=uniform"]).optim.milestones == [5, 9]
    with pytest.raises(ConfigError, match="test_root"):
        load_config(None, ["run.eval_every=5"])


def test_training_lowers_the_loss_and_writes_the_run_folder(train_root, tmp_path):
    run = tmp_path / "run"
    model = train(tiny_config(train_root, epochs=6, optim={"milestones": [5]}), run)
    log = read_log(run)
    assert [r["epoch"] for r in log] == [1, 2, 3, 4, 5, 6]
    assert log[-1]["loss"]["total"] < 0.7 * log[0]["loss"]["total"]
    assert set(log[0]["loss"]) == {"ce_satellite", "ce_drone", "triplet", "total"}
    assert log[0]["lr"] == {"backbone": 0.003, "heads": 0.01} and log[-1]["lr"]["heads"] == pytest.approx(
        0.001
    )
    assert log[0]["steps"] == 2 and log[0]["images_per_s"] > 0
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "epoch_0002.safetensors", "epoch_0004.safetensors", "epoch_0006.safetensors",
    ]  # fmt: skip
    saved = load_config(run / "config.yaml")
    assert saved.model.num_classes == 4 and model.config.num_classes == 4
    weights = load_file(str(run / "last.safetensors"))
    assert torch.equal(weights["heads.0.classifier.weight"], model.state_dict()["heads.0.classifier.weight"])


def test_resume_equals_uninterrupted_run(train_root, tmp_path):
    config = tiny_config(train_root, epochs=3, data={"pad": 4, "color_jitter": 0.2})
    train(config, tmp_path / "straight")
    train(
        config.model_copy(update={"optim": config.optim.model_copy(update={"epochs": 1})}), tmp_path / "split"
    )
    with pytest.raises(ConfigError, match="--resume"):
        train(config, tmp_path / "split")  # a started run is not overwritten by accident
    with pytest.raises(ConfigError, match="differs"):
        train(tiny_config(train_root, epochs=3, optim={"lr_heads": 0.1}), tmp_path / "split", resume=True)
    train(config, tmp_path / "split", resume=True)
    straight = load_file(str(tmp_path / "straight" / "last.safetensors"))
    split = load_file(str(tmp_path / "split" / "last.safetensors"))
    assert straight.keys() == split.keys()
    assert all(torch.equal(straight[k], split[k]) for k in straight)
    assert [r["loss"] for r in read_log(tmp_path / "straight")] == [
        r["loss"] for r in read_log(tmp_path / "split")
    ]


def test_the_training_loader_yields_to_the_model_on_the_cpu(train_root, tmp_path):
    config = tiny_config(train_root, data={"workers": 1})
    trainer = build_trainer(config, tmp_path, Processes(0, 1, torch.device("cpu")))
    assert trainer.loader.worker_init_fn is yield_to_the_model  # tests/test_runtime.py: what it does


def test_evaluation_during_training(train_root, tmp_path):
    # The training images double as a test set: only the plumbing is under test here.
    test_root = tmp_path / "test_root"
    for split, source in (("query_drone", "drone"), ("gallery_satellite", "satellite"),
                          ("query_satellite", "satellite"), ("gallery_drone", "drone")):  # fmt: skip
        (test_root / "test" / split).mkdir(parents=True)
        for name in CLASSES:
            (test_root / "test" / split / name).symlink_to(train_root / "train" / source / name)
    config = tiny_config(train_root, epochs=2, data={"test_root": str(test_root)}, run={"eval_every": 2})
    train(config, tmp_path / "run")
    log = read_log(tmp_path / "run")
    assert "eval" not in log[0]
    assert set(log[1]["eval"]) == {"drone->satellite", "satellite->drone"}
    assert 0 <= log[1]["eval"]["drone->satellite"]["R@1"] <= 100


def ddp_worker(rank: int, world_size: int, port: int, root: str, out: str, dumps: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    model = train(tiny_config(Path(root), epochs=2, optim={"batch_size": 2}), out)
    torch.save({k: v for k, v in model.named_parameters()}, Path(dumps) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_two_process_ddp_ends_with_identical_weights(train_root, tmp_path):
    dumps = tmp_path / "dumps"
    dumps.mkdir()
    mp.spawn(ddp_worker, args=(2, free_port(), str(train_root), str(tmp_path / "run"), str(dumps)), nprocs=2)
    rank0, rank1 = torch.load(dumps / "rank0.pt"), torch.load(dumps / "rank1.pt")
    assert all(torch.equal(rank0[k], rank1[k]) for k in rank0)
    log = read_log(tmp_path / "run")  # only rank 0 writes
    assert [r["epoch"] for r in log] == [1, 2]
    # Each rank took half of the 8-item epoch: 4 items = 2 steps of 2, and both views of both ranks count.
    assert log[0]["steps"] == 2
    initial = ASANet(load_config(tmp_path / "run" / "config.yaml").model)
    assert not torch.equal(
        initial.state_dict()["heads.0.classifier.weight"], rank0["heads.0.classifier.weight"]
    )


def test_schedule_warmup_and_milestones_and_adamw():
    from model.train import build_optimizer, build_scheduler

    config = load_config(None, ["model.backbone=vit_micro", "model.img_size=32", "optim.milestones=[3,5]",
                                "optim.warmup_epochs=2", "optim.optimizer=adamw"])  # fmt: skip
    optimizer = build_optimizer(ASANet(config.model), config)
    assert isinstance(optimizer, torch.optim.AdamW)
    assert [g["name"] for g in optimizer.param_groups] == ["backbone", "heads"]
    scheduler = build_scheduler(optimizer, config)
    rates = []
    for _ in range(6):
        rates.append(optimizer.param_groups[1]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates == pytest.approx([0.005, 0.01, 0.01, 0.001, 0.001, 0.0001])


def test_paper_config_keeps_every_lever_off_and_the_levers_config_turns_them_on():
    from model.transforms import Augment

    paper = load_config(REPO / "configs" / "asa-u1652-vits-256.yaml")
    assert (paper.model.stem, paper.model.patch) == ("patchify", 16)
    assert paper.loss.infonce_weight == 0 and paper.optim.ema_decay is None
    assert not paper.data.geo_hard_negatives and paper.data.augment == Augment()
    levers = load_config(REPO / "configs" / "demo-synth-levers.yaml")
    assert (levers.model.stem, levers.model.patch) == ("conv", 8) and levers.loss.infonce_weight > 0
    assert levers.optim.ema_decay and levers.data.geo_hard_negatives and levers.data.augment != Augment()
    assert paper.optim.bn_recalibration_batches == 0 and levers.optim.bn_recalibration_batches > 0


@pytest.mark.parametrize("cpu_bf16", [False, True])
def test_cpu_bf16_runs_the_forward_in_bfloat16_only_when_asked(train_root, tmp_path, monkeypatch, cpu_bf16):
    seen: set[torch.dtype] = set()
    original = ASANet.forward_view

    def recording(self, images):
        out = original(self, images)
        seen.add(out.features.dtype)
        return out

    monkeypatch.setattr(ASANet, "forward_view", recording)
    config = tiny_config(train_root, epochs=2, run={"cpu_bf16": cpu_bf16, "device": "cpu"})
    model = train(config, tmp_path / "run")
    assert seen == ({torch.bfloat16} if cpu_bf16 else {torch.float32})
    assert next(model.parameters()).dtype == torch.float32  # the weights stay float32 either way
    losses = [r["loss"]["total"] for r in read_log(tmp_path / "run")]
    assert all(torch.isfinite(torch.tensor(losses)))


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_validates(path):
    config = load_config(path)  # strict: an unknown or misspelt key, or a bad value, fails here
    assert config.optim.epochs >= 1 and config.model.backbone
