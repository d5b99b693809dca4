"""Training: the paper's recipe (FSRA's conventions); the `asa-train` command is model/cli/train.py.

One process, or several under `torchrun` (DistributedDataParallel: nccl on GPUs, gloo on CPU). Only rank 0
writes logs and checkpoints. A run folder holds:

    config.yaml                 the resolved configuration
    log.jsonl                   one line per epoch: loss terms, lr per group, images/s, epoch time, eval
    last.safetensors            the latest weights (the core checkpoint format; the EMA weights with
                                optim.ema_decay) ...
    last.state.pt               ... and the optimiser / scheduler / scaler / sampler / RNG (/ EMA and live
                                weights) state to resume
    checkpoints/epoch_NNNN.safetensors   every `run.checkpoint_every` epochs and at the end

`--resume` continues from `last.*` and gives the same weights as an uninterrupted run.
"""

from __future__ import annotations

import bisect
import json
import random
import sys
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from pydantic import ValidationError
from safetensors.torch import load_file
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel

from model.batchnorm import recalibrate_batchnorm, recalibration_seed, training_batches
from model.checkpoint import read_header, save_checkpoint
from model.config import TrainConfig
from model.data import GeoNeighbourSampler, SatelliteRepeatSampler, University1652Train
from model.ema import WeightEma
from model.errors import CheckpointError, ConfigError, GeotagError
from model.geotags import read_geotags
from model.lora import is_adapter
from model.losses import LossTerms, asa_loss
from model.network import ASANet
from model.runtime import Processes, start_processes, worker_init_for
from model.vit import load_pretrained

STATE_FILE = "last.state.pt"
LAST_CHECKPOINT = "last.safetensors"
# Settings that may differ when resuming a run (extending or shortening it, moving its lr steps); anything
# else must match the saved config.
RESUMABLE_CHANGES = {
    ("optim", "epochs"),
    ("optim", "milestones"),
    ("run", "eval_every"),
    ("run", "checkpoint_every"),
    ("optim", "bn_recalibration_batches"),  # touches only the saved statistics, never the training
}


# --- configuration ------------------------------------------------------------------------------------------


def apply_override(tree: dict[str, Any], assignment: str) -> None:
    """Apply `a.b.c=value` to a nested dict; the value is parsed as YAML (numbers, lists, null, ...)."""
    key, sep, raw = assignment.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set expects key=value, got {assignment!r}")
    *parents, leaf = key.strip().split(".")
    node = tree
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {key}: {part!r} is not a section")
    node[leaf] = yaml.safe_load(raw)


def load_config(path: str | Path | None, overrides: list[str] = ()) -> TrainConfig:
    """Read a YAML config (or the defaults when `path` is None), apply `--set` overrides, validate."""
    tree: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            tree = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
        if not isinstance(tree, dict):
            raise ConfigError(f"{path}: expected a mapping of sections (model, data, optim, loss, run)")
    for assignment in overrides:
        apply_override(tree, assignment)
    try:
        return TrainConfig.model_validate(tree)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"invalid config{f' {path}' if path else ''}: {problems}") from exc


def config_differences(saved: TrainConfig, current: TrainConfig) -> list[str]:
    """Dotted keys whose values differ, ignoring those a resumed run may change."""
    a, b = saved.model_dump(), current.model_dump()
    return [
        f"{section}.{key}"
        for section in a
        for key in a[section]
        if a[section][key] != b[section][key] and (section, key) not in RESUMABLE_CHANGES
    ]


# --- reproducibility ----------------------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --- optimisation -------------------------------------------------------------------------------------------


def freeze_for_tuning(model: ASANet, config: TrainConfig) -> None:
    """What of the backbone trains: with LoRA (`model.lora_rank`) only the adapters; with
    `optim.trainable_blocks` = N only the last N blocks and the final norm (both: the adapters of those
    blocks). Heads always train. Frozen parameters get no gradient and no optimizer state."""
    backbone, n = model.backbone, config.optim.trainable_blocks
    trainable = {id(p) for p in backbone.parameters()}
    if model.config.lora_rank:
        trainable = {id(p) for name, p in backbone.named_parameters() if is_adapter(name)}
    if n is not None:
        tail = [*backbone.blocks[len(backbone.blocks) - n :], backbone.norm] if n else []
        trainable &= {id(p) for module in tail for p in module.parameters()}
    for p in backbone.parameters():
        p.requires_grad_(id(p) in trainable)


def uses_grad_scaler(config: TrainConfig, device: torch.device) -> bool:
    """float16 autocast on CUDA needs loss scaling; bfloat16 has float32's range and needs none."""
    return config.run.amp and config.run.amp_dtype == "float16" and device.type == "cuda"


def parameter_counts(model: ASANet) -> tuple[int, int]:
    """(all, trainable) parameters."""
    params = list(model.parameters())
    return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)


def build_optimizer(model: ASANet, config: TrainConfig) -> torch.optim.Optimizer:
    """Up to three groups of trainable parameters: the backbone at lr_backbone, its LoRA adapters at
    lr_adapters (default lr_backbone), everything else (heads, ASA) at lr_heads. SGD (momentum, Nesterov)
    is the paper's; AdamW trains small backbones from scratch far more reliably."""
    o = config.optim
    backbone_ids = {id(p) for p in model.backbone.parameters()}
    named = [(name, p) for name, p in model.backbone.named_parameters() if p.requires_grad]
    backbone = [p for name, p in named if not is_adapter(name)]
    adapters = [p for name, p in named if is_adapter(name)]
    heads = [p for p in model.parameters() if id(p) not in backbone_ids and p.requires_grad]
    groups = [
        {"params": params, "lr": lr, "name": name}
        for name, params, lr in (
            ("backbone", backbone, o.lr_backbone),
            ("adapters", adapters, o.lr_adapters or o.lr_backbone),
            ("heads", heads, o.lr_heads),
        )
        if params
    ]
    if o.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=o.lr_heads, weight_decay=o.weight_decay)
    return torch.optim.SGD(
        groups, lr=o.lr_heads, momentum=o.momentum, nesterov=o.nesterov, weight_decay=o.weight_decay
    )


def build_scheduler(
    optimizer: torch.optim.Optimizer, config: TrainConfig
) -> torch.optim.lr_scheduler.LambdaLR:
    """Per epoch: x gamma at each milestone (MultiStep), after an optional linear warm-up."""
    o = config.optim

    def factor(epoch: int) -> float:
        warmup = min(1.0, (epoch + 1) / o.warmup_epochs) if o.warmup_epochs else 1.0
        return warmup * o.gamma ** bisect.bisect_right(o.milestones, epoch)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


@dataclass
class Trainer:
    """The objects one training run evolves, with their save / restore."""

    config: TrainConfig
    model: ASANet
    wrapped: torch.nn.Module  # DDP around `model`, or `model` itself
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    sampler: SatelliteRepeatSampler
    loader: torch.utils.data.DataLoader
    processes: Processes
    out_dir: Path
    ema: WeightEma | None = None
    epoch: int = 0  # epochs completed

    def autocast(self) -> AbstractContextManager:
        """float16 autocast on CUDA (`run.amp`, with the grad scaler), bfloat16 on the CPU (`run.cpu_bf16`:
        bfloat16 has float32's range, so no scaler), else none."""
        device, run = self.processes.device.type, self.config.run
        if device == "cuda" and run.amp:
            return torch.autocast("cuda", dtype=getattr(torch, run.amp_dtype))
        if device == "cpu" and run.cpu_bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return nullcontext()

    @property
    def saved_model(self) -> ASANet:
        """The weights evaluation and checkpoints use: the EMA copy when there is one."""
        return self.model if self.ema is None else self.ema.model

    def recalibrate_batchnorm(self) -> None:
        """Re-estimate the saved weights' BatchNorm statistics (`optim.bn_recalibration_batches`) on
        training pairs fixed by the run's seed and epoch, on every process alike."""
        if self.config.optim.bn_recalibration_batches:
            recalibrate_for_epoch(
                self.saved_model, self.loader.dataset, self.config, self.epoch, self.processes.device
            )

    def save(self, numbered: bool) -> None:
        """Write `last.*` (and a numbered checkpoint); weights first, then the state that points at them."""
        extra: dict[str, Any] = {"epoch": self.epoch}
        if self.config.optim.bn_recalibration_batches:
            extra["bn_recalibration_batches"] = self.config.optim.bn_recalibration_batches
        if self.ema is not None:
            extra |= {"weights": "ema", "ema_decay": self.ema.decay, "ema_updates": self.ema.updates}
        if numbered:
            save_checkpoint(
                self.out_dir / "checkpoints" / f"epoch_{self.epoch:04d}.safetensors", self.saved_model, extra
            )
        save_checkpoint(self.out_dir / LAST_CHECKPOINT, self.saved_model, extra)
        state = {
            "epoch": self.epoch,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "sampler": self.sampler.state_dict(),
            "rng": rng_state(),
        }
        if self.ema is not None:  # the checkpoint holds the EMA weights: keep the live ones here
            state |= {"ema": self.ema.state_dict(), "live_model": self.model.state_dict()}
        tmp = self.out_dir / (STATE_FILE + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.out_dir / STATE_FILE)

    def restore(self) -> None:
        """Continue from `last.*` of the run folder."""
        state_path, weights = self.out_dir / STATE_FILE, self.out_dir / LAST_CHECKPOINT
        if not state_path.is_file() or not weights.is_file():
            raise ConfigError(
                f"--resume: {self.out_dir} has no {LAST_CHECKPOINT} + {STATE_FILE} to resume from"
            )
        _, extra, inference_only = read_header(weights)
        if inference_only:
            raise CheckpointError(
                f"{weights} is an inference checkpoint (no classifier heads): training cannot resume from it"
            )
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        if extra.get("epoch") != state["epoch"]:
            raise CheckpointError(f"{weights} (epoch {extra.get('epoch')}) and {state_path} disagree")
        if (self.ema is None) != ("ema" not in state):
            raise ConfigError(f"--resume: optim.ema_decay must match the run's ({extra.get('ema_decay')})")
        if self.ema is None:
            self.model.load_state_dict(load_file(str(weights), device=str(self.processes.device)))
        else:
            self.model.load_state_dict(state["live_model"])
            self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.sampler.load_state_dict(state["sampler"])
        set_rng_state(state["rng"])
        self.epoch = state["epoch"]

    def learning_rates(self) -> dict[str, float]:
        return {g["name"]: g["lr"] for g in self.optimizer.param_groups}

    def step(
        self, satellite: Tensor, drone: Tensor, labels: Tensor, autocast: AbstractContextManager
    ) -> LossTerms:
        """One optimisation step on a batch (and the EMA's update); returns the loss terms."""
        device, loss_cfg = self.processes.device, self.config.loss
        satellite, drone = satellite.to(device, non_blocking=True), drone.to(device, non_blocking=True)
        labels = labels.to(device, non_blocking=True)
        with autocast:
            terms = asa_loss(self.wrapped(satellite, drone), labels, loss_cfg.triplet_margin,
                             loss_cfg.triplet_weight, loss_cfg.infonce_weight,
                             loss_cfg.infonce_temperature)  # fmt: skip
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(terms.total).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        if self.ema is not None:
            self.ema.update(self.model)
        return terms

    def train_epoch(self) -> dict[str, Any]:
        """One pass over the sampler's epoch; returns mean loss terms and throughput."""
        from tqdm import tqdm

        self.wrapped.train()
        self.sampler.set_epoch(self.epoch)
        autocast = self.autocast()
        sums: dict[str, float] = {}
        steps, images, start = 0, 0, time.perf_counter()
        progress = tqdm(
            self.loader, desc=f"epoch {self.epoch + 1}/{self.config.optim.epochs}", unit="batch",
            leave=False, file=sys.stderr, disable=not self.processes.is_main,
        )  # fmt: skip
        for satellite, drone, labels in progress:
            terms = self.step(satellite, drone, labels, autocast)
            for key, value in terms.as_floats().items():
                sums[key] = sums.get(key, 0.0) + value
            steps += 1
            images += 2 * len(labels) * self.processes.world_size
            progress.set_postfix(loss=f"{sums['total'] / steps:.3f}")
        seconds = time.perf_counter() - start
        return {
            "loss": {k: v / max(steps, 1) for k, v in sums.items()},
            "steps": steps,
            "images_per_s": images / seconds if seconds > 0 else 0.0,
            "epoch_seconds": seconds,
        }


def training_dataset(config: TrainConfig) -> University1652Train:
    """The training pairs of `config.data`, with its augmentations, at the model's size."""
    data = config.data
    if data.root is None:
        raise ConfigError("no training data: set data.root in the config or pass --data ROOT")
    return University1652Train(
        data.root,
        size=config.model.img_size,
        pad=data.pad,
        color_jitter=data.color_jitter,
        mean=config.model.mean,  # the normalisation the checkpoint will record
        std=config.model.std,
        augment=data.augment,
    )


def recalibrate_for_epoch(
    model: ASANet,
    dataset: University1652Train,
    config: TrainConfig,
    epoch: int,
    device: torch.device | str = "cpu",
) -> None:
    """Re-estimate `model`'s BatchNorm statistics on the `optim.bn_recalibration_batches` batches a run of
    `config` draws after `epoch` completed epochs (model/batchnorm.py); float32, without autocast."""
    seed = recalibration_seed(config.run.seed, epoch)
    o = config.optim
    images = training_batches(
        dataset, o.bn_recalibration_batches, o.batch_size, seed, config.data.workers, device
    )
    recalibrate_batchnorm(model, (x.to(device) for x in images))


def build_trainer(config: TrainConfig, out_dir: Path, processes: Processes) -> Trainer:
    data = config.data
    dataset = training_dataset(config)
    config = config.model_copy(
        update={"model": config.model.model_copy(update={"num_classes": dataset.num_classes})}
    )
    seed_everything(config.run.seed)
    model = ASANet(config.model).to(processes.device)
    if config.run.pretrained:
        report = load_pretrained(model.backbone, config.run.pretrained)
        if processes.is_main:
            print(f"asa-train: loaded {config.run.pretrained}: {report}", file=sys.stderr)
    freeze_for_tuning(model, config)
    model.backbone.grad_checkpointing = config.run.grad_checkpointing
    if processes.is_main:
        total, trainable = parameter_counts(model)
        print(f"asa-train: {trainable / 1e6:.2f}M of {total / 1e6:.2f}M parameters train", file=sys.stderr)
    wrapped = DistributedDataParallel(model) if processes.distributed else model
    sampler = build_sampler(config, dataset, processes)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=config.optim.batch_size, sampler=sampler, num_workers=data.workers,
        drop_last=True, pin_memory=processes.device.type == "cuda", persistent_workers=data.workers > 0,
        # Its own generator: worker seeds must not draw from the global RNG, or a resumed run (which
        # creates its iterator at another epoch) would get other dropout masks than an uninterrupted one.
        generator=torch.Generator().manual_seed(config.run.seed),
        worker_init_fn=worker_init_for(processes.device),
    )  # fmt: skip
    if len(loader) == 0:
        raise ConfigError(
            f"an epoch of {len(sampler)} items per process is less than one batch "
            f"of {config.optim.batch_size}"
        )
    optimizer = build_optimizer(model, config)
    scheduler = build_scheduler(optimizer, config)
    scaler = torch.amp.GradScaler(processes.device.type, enabled=uses_grad_scaler(config, processes.device))
    ema = WeightEma(model, config.optim.ema_decay) if config.optim.ema_decay else None
    return Trainer(
        config, model, wrapped, optimizer, scheduler, scaler, sampler, loader, processes, out_dir, ema
    )


def build_sampler(
    config: TrainConfig, dataset: University1652Train, processes: Processes
) -> SatelliteRepeatSampler:
    """k x satellite sampling; with data.geo_hard_negatives, in neighbourhoods of one global batch."""
    data, shards = config.data, {"num_replicas": processes.world_size, "rank": processes.rank}
    if not data.geo_hard_negatives:
        return SatelliteRepeatSampler(dataset.num_classes, data.satellite_repeats, config.run.seed, **shards)
    group = max(1, config.optim.batch_size * processes.world_size // data.satellite_repeats)
    positions = training_positions(data.train_geotags or Path(data.root) / "geotags.csv", dataset.classes)
    return GeoNeighbourSampler(positions, group, data.satellite_repeats, config.run.seed, **shards)


def training_positions(path: str | Path, classes: list[str]) -> np.ndarray:
    """(lat, lon) of every training place from a geotags.csv; a clear ConfigError when there is none."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"data.geo_hard_negatives needs the training set's geotags.csv, and {path} does not exist "
            "(asa-synth writes one at the data root; University-1652 has none): set data.train_geotags "
            "or turn the option off"
        )
    try:
        tags = read_geotags(path)
        missing = [c for c in classes if not c.isdigit() or int(c) not in tags]
    except GeotagError as exc:
        raise ConfigError(f"data.geo_hard_negatives: {exc}") from exc
    if missing:
        raise ConfigError(f"data.geo_hard_negatives: {path} has no row for training place(s) {missing[:10]}")
    return np.array([(tags[int(c)].lat, tags[int(c)].lon) for c in classes])


def prepare_run_folder(config: TrainConfig, out_dir: Path, resume: bool) -> None:
    """Check a resumed run's saved config; refuse to overwrite a finished or started run by accident."""
    saved_path = out_dir / "config.yaml"
    if resume:
        if saved_path.is_file():
            saved = load_config(saved_path)
            changed = [k for k in config_differences(saved, config) if k != "model.num_classes"]
            if changed:
                raise ConfigError(f"--resume: the config differs from the run's saved config in {changed}")
    elif (out_dir / STATE_FILE).exists():
        raise ConfigError(
            f"{out_dir} already holds a run: pass --resume to continue it or choose another --out"
        )


def train(config: TrainConfig, out_dir: str | Path, resume: bool = False) -> ASANet:
    """Train (or continue) a run into `out_dir`; returns the trained model (unwrapped)."""
    out_dir = Path(out_dir)
    processes = start_processes(config.run.device)
    prepare_run_folder(config, out_dir, resume)
    trainer = build_trainer(config, out_dir, processes)
    config = trainer.config
    if resume:
        trainer.restore()
    if processes.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.yaml").write_text(yaml.safe_dump(config.model_dump(), sort_keys=False))
    while trainer.epoch < config.optim.epochs:
        record = {"epoch": trainer.epoch + 1, "lr": trainer.learning_rates()} | trainer.train_epoch()
        trainer.epoch += 1
        trainer.scheduler.step()
        trainer.recalibrate_batchnorm()
        if config.run.eval_every and trainer.epoch % config.run.eval_every == 0:
            record["eval"] = evaluate_during_training(trainer)
        if processes.is_main:
            finished = trainer.epoch == config.optim.epochs
            trainer.save(numbered=finished or trainer.epoch % config.run.checkpoint_every == 0)
            with (out_dir / "log.jsonl").open("a") as log:
                log.write(json.dumps(record) + "\n")
            summary = ", ".join(f"{k} {v:.4f}" for k, v in record["loss"].items())
            print(f"epoch {trainer.epoch}: {summary}; {record['images_per_s']:.1f} img/s", file=sys.stderr)
    processes.barrier()
    return trainer.model


def evaluate_during_training(trainer: Trainer) -> dict[str, Any] | None:
    """Both directions on data.test_root, on rank 0 (the other ranks wait)."""
    from model.evaluate import evaluate_model
    from model.geotags import read_geotags

    result = None
    if trainer.processes.is_main:
        data = trainer.config.data
        geotags = read_geotags(data.test_geotags) if data.test_geotags else None
        result = evaluate_model(
            trainer.saved_model,
            data.test_root,
            workers=data.workers,
            geotags=geotags,
            gallery=data.test_gallery,
        )
        trainer.wrapped.train()
    trainer.processes.barrier()
    return result
