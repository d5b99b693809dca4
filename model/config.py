"""Typed model configuration: everything needed to rebuild a network, validated up front."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.vit import PRESETS


class ModelConfig(BaseModel):
    """The two-branch ASA network. Defaults are the paper's (ViT-S of FSRA, 256 px, K = 2, soft ASA)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backbone: str = Field("vit_small_fsra", description="a preset of model.vit.PRESETS")
    img_size: int = Field(256, gt=0)
    num_parts: int = Field(2, ge=1, le=8)
    strategy: Literal["soft", "kmeans-hard", "uniform"] = "soft"
    alpha: float = Field(1.0, gt=0)
    beta: float = Field(0.0, ge=0)
    kmeans_iters: int = Field(50, ge=0)
    num_classes: int = Field(701, ge=2)
    bottleneck_dim: int = Field(512, ge=1)
    dropout: float = Field(0.5, ge=0, lt=1)
    drop_path: float | None = Field(None, ge=0, lt=1, description="None: the preset's rate")

    @field_validator("backbone")
    @classmethod
    def _known_backbone(cls, name: str) -> str:
        if name not in PRESETS:
            raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(PRESETS)}")
        return name

    @model_validator(mode="after")
    def _check_geometry(self) -> ModelConfig:
        patch = PRESETS[self.backbone].patch_size
        if self.img_size % patch:
            raise ValueError(
                f"img_size {self.img_size} must be divisible by the {self.backbone} patch size {patch}"
            )
        patches = (self.img_size // patch) ** 2
        if self.num_parts > patches:
            raise ValueError(
                f"num_parts {self.num_parts} exceeds the {patches} patches of a {self.img_size} px image"
            )
        return self

    @property
    def num_heads(self) -> int:
        """Classifier heads: the global (CLS) head plus one per part."""
        return self.num_parts + 1

    @property
    def descriptor_dim(self) -> int:
        return self.num_heads * self.bottleneck_dim
