"""Typed model configuration: everything needed to rebuild a network, validated up front."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.asa import Strategy
from model.transforms import IMAGENET_MEAN, IMAGENET_STD, Augment, Triple
from model.vit import PRESETS, Stem, conv_stem_widths

# Which gallery a direction ranks against (`model.evaluate`: "full" or the query-only protocol).
GalleryProtocol = Literal["full", "query-only"]


class ModelConfig(BaseModel):
    """The two-branch ASA network and the input it was trained on. Defaults are the paper's (ViT-S of FSRA,
    256 px, K = 2, soft ASA, ImageNet normalisation). Like timm's per-model configs, the preprocessing
    travels with the checkpoint; a checkpoint saved before it was recorded reads back the defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backbone: str = Field("vit_small_fsra", description="a preset of model.vit.PRESETS")
    img_size: int = Field(256, gt=0)
    stem: Stem = Field("patchify", description="patchify (ViT's, the paper's) or conv (early convolutions)")
    patch_size: int | None = Field(
        None, ge=2, le=64, description="None: the preset's (16); 8 = 4x the tokens"
    )
    num_parts: int = Field(2, ge=1, le=8)
    strategy: Strategy = "soft"
    alpha: float = Field(1.0, gt=0)
    beta: float = Field(0.0, ge=0)
    kmeans_iters: int = Field(50, ge=0)
    num_classes: int = Field(701, ge=2)
    bottleneck_dim: int = Field(512, ge=1)
    dropout: float = Field(0.5, ge=0, lt=1)
    drop_path: float | None = Field(None, ge=0, lt=1, description="None: the preset's rate")
    lora_rank: int = Field(
        0, ge=0, le=256, description="LoRA adapters of this rank on every block's attention and MLP "
        "projections, the rest of the backbone frozen (0: none, the paper)",
    )  # fmt: skip
    lora_alpha: float = Field(16.0, gt=0, description="LoRA scale alpha (the update is alpha / rank * B A)")
    mean: Triple = Field(IMAGENET_MEAN, description="per-channel (RGB) input mean, pixels scaled to [0, 1]")
    std: Triple = Field(IMAGENET_STD, description="per-channel (RGB) input standard deviation")
    resize: Literal["squash-bicubic"] = Field(
        "squash-bicubic", description="img_size x img_size, aspect ratio not kept, bicubic (the one rule)"
    )

    @field_validator("backbone")
    @classmethod
    def _known_backbone(cls, name: str) -> str:
        if name not in PRESETS:
            raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(PRESETS)}")
        return name

    @field_validator("std")
    @classmethod
    def _positive_std(cls, std: Triple) -> Triple:
        if min(std) <= 0:
            raise ValueError(f"std must be > 0 per channel, got {std}")
        return std

    @model_validator(mode="after")
    def _check_geometry(self) -> ModelConfig:
        patch = self.patch
        if self.img_size % patch:
            raise ValueError(f"img_size {self.img_size} must be divisible by the patch size {patch}")
        if self.stem == "conv":
            conv_stem_widths(patch, PRESETS[self.backbone].embed_dim)  # a power of two
        patches = (self.img_size // patch) ** 2
        if self.num_parts > patches:
            raise ValueError(
                f"num_parts {self.num_parts} exceeds the {patches} patches of a {self.img_size} px image"
            )
        return self

    @property
    def patch(self) -> int:
        """The effective patch size (total stride of the stem)."""
        return self.patch_size or PRESETS[self.backbone].patch_size

    @property
    def num_heads(self) -> int:
        """Classifier heads: the global (CLS) head plus one per part."""
        return self.num_parts + 1

    @property
    def descriptor_dim(self) -> int:
        return self.num_heads * self.bottleneck_dim


# --- training -----------------------------------------------------------------------------------------------


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DataConfig(Strict):
    root: str | None = Field(None, description="University-1652-layout root with train/ (or give --data)")
    test_root: str | None = Field(None, description="root with test/ for evaluation during training")
    test_geotags: str | None = Field(None, description="geotags.csv of test_root: adds metre-level errors")
    test_gallery: GalleryProtocol = Field(
        "full", description="gallery protocol of those evaluations: full (the paper's) or query-only"
    )
    satellite_repeats: int = Field(3, ge=1, description="k x satellite sampling")
    pad: int = Field(0, ge=0, description="edge pad before the random crop, pixels")
    color_jitter: float = Field(0.0, ge=0)
    augment: Augment = Field(default_factory=Augment, description="viewpoint-gap augmentations (all off)")
    geo_hard_negatives: bool = Field(
        False, description="batches of places near each other (needs the training set's geotags.csv)"
    )
    train_geotags: str | None = Field(None, description="geotags.csv of data.root (default ROOT/geotags.csv)")
    workers: int = Field(2, ge=0, description="DataLoader worker processes")


class OptimConfig(Strict):
    optimizer: Literal["sgd", "adamw"] = Field("sgd", description="sgd: the paper's; adamw: for from-scratch")
    batch_size: int = Field(8, ge=2, description="per process")
    epochs: int = Field(120, ge=1)
    lr_heads: float = Field(0.01, gt=0, description="ClassBlocks and ASA")
    lr_backbone: float = Field(0.003, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)
    nesterov: bool = True
    weight_decay: float = Field(5e-4, ge=0)
    milestones: list[int] = Field(default_factory=lambda: [70, 110], description="epochs where lr *= gamma")
    gamma: float = Field(0.1, gt=0, le=1)
    warmup_epochs: int = Field(0, ge=0, description="linear lr warm-up (0: none, as in the paper)")
    ema_decay: float | None = Field(
        None, gt=0, lt=1, description="EMA of the weights per step (None: off); checkpoints hold the EMA"
    )
    bn_recalibration_batches: int = Field(
        0, ge=0, description="before each save and evaluation, re-estimate the saved weights' BatchNorm "
        "statistics on this many fixed training batches of each view (0: keep the running ones, the paper; "
        "required with ema_decay)",
    )  # fmt: skip
    trainable_blocks: int | None = Field(
        None, ge=0, description="train only the last N backbone blocks and the final norm; the patch "
        "embedding, tokens, positions and earlier blocks frozen (None: all, the paper)",
    )  # fmt: skip
    lr_adapters: float | None = Field(None, gt=0, description="LoRA adapters' lr (None: lr_backbone)")

    @model_validator(mode="after")
    def _check_milestones(self) -> OptimConfig:
        if self.milestones != sorted(set(self.milestones)) or any(m < 1 for m in self.milestones):
            raise ValueError(f"milestones must be increasing positive epochs, got {self.milestones}")
        if self.nesterov and self.momentum == 0:
            raise ValueError("nesterov needs momentum > 0")
        if self.ema_decay is not None and self.bn_recalibration_batches == 0:
            raise ValueError(
                "ema_decay needs bn_recalibration_batches >= 1: an EMA of the weights has no BatchNorm "
                "statistics of its own (model/batchnorm.py)"
            )
        return self


class LossConfig(Strict):
    triplet_margin: float = Field(0.3, ge=0)
    triplet_weight: float = Field(1.0, ge=0)
    infonce_weight: float = Field(0.0, ge=0, description="symmetric cross-view InfoNCE (0: off, the paper)")
    infonce_temperature: float = Field(0.1, ge=0.01, le=1, description="fixed; logits = cosine / T")


class RunConfig(Strict):
    seed: int = 0
    amp: bool = Field(True, description="mixed precision when training on CUDA; ignored on CPU")
    amp_dtype: Literal["float16", "bfloat16"] = Field(
        "float16", description="CUDA autocast type: float16 (with the grad scaler) or bfloat16 (no scaler)"
    )
    grad_checkpointing: bool = Field(
        False, description="recompute each backbone block in the backward pass: less memory, ~1.3x time"
    )
    cpu_bf16: bool = Field(
        False, description="bfloat16 autocast when training on CPU (fast on CPUs with AMX); off: float32"
    )
    device: str = Field("auto", description="auto (cuda if available), cpu, cuda, cuda:N")
    checkpoint_every: int = Field(10, ge=1, description="epochs between numbered checkpoints")
    eval_every: int = Field(0, ge=0, description="epochs between evaluations on data.test_root (0: never)")
    pretrained: str | None = Field(None, description="ImageNet ViT weights (local file) for the backbone")


class TrainConfig(Strict):
    """Everything `asa-train` needs. `model.num_classes` is set from the training data."""

    model: ModelConfig = Field(default_factory=ModelConfig)
    data: DataConfig = Field(default_factory=DataConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    run: RunConfig = Field(default_factory=RunConfig)

    @model_validator(mode="after")
    def _check_evaluation(self) -> TrainConfig:
        # Caught before training starts rather than silently never evaluating.
        if self.run.eval_every and not self.data.test_root:
            raise ValueError("run.eval_every needs data.test_root (a root holding test/)")
        if self.data.test_geotags and not self.data.test_root:
            raise ValueError("data.test_geotags needs data.test_root")
        return self
