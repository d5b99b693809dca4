"""Vision Transformer backbone in plain torch, with timm-compatible parameter names.

The names (`patch_embed.proj`, `cls_token`, `reg_token`, `pos_embed`, `blocks.N.norm1/attn.qkv/attn.proj/
ls1.gamma/norm2/mlp.fc1/mlp.fc2/ls2.gamma`, `norm`) match timm's, so an ImageNet checkpoint from a local
file loads directly with `load_pretrained`, and so does a DINOv2 checkpoint in timm's layout or in the one
its authors publish (converted on load: `dinov2_state`). Nothing is ever downloaded.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from model.lora import is_adapter

Stem = Literal["patchify", "conv"]


@dataclass(frozen=True)
class ViTSpec:
    """Shape of a ViT. `attn_scale=None` means the usual head_dim**-0.5. `stem` is how pixels become tokens:
    `patchify` (one patch_size x patch_size convolution, the ViT paper's) or `conv` (early convolutions)."""

    embed_dim: int
    depth: int
    num_heads: int
    mlp_ratio: float
    qkv_bias: bool
    patch_size: int = 16
    attn_scale: float | None = None
    drop_path: float = 0.1
    norm_eps: float = 1e-6
    stem: Stem = "patchify"
    layer_scale: float | None = None  # LayerScale's initial gamma (DINOv2: ls1 / ls2); None: none
    registers: int = 0  # register tokens after CLS, without a position (DINOv2 "_reg4")
    pos_resample: Literal["bilinear", "bicubic"] = "bilinear"  # how a position grid is resized on load


PRESETS: dict[str, ViTSpec] = {
    # FSRA's (and the paper's) "ViT-S": the legacy timm vit_small_patch16_224, ~48M parameters.
    "vit_small_fsra": ViTSpec(768, 8, 8, 3.0, qkv_bias=False, attn_scale=768**-0.5),
    # Modern timm vit_small_patch16_224 / DeiT-S shape.
    "vit_small": ViTSpec(384, 12, 6, 4.0, qkv_bias=True),
    "vit_tiny": ViTSpec(192, 12, 3, 4.0, qkv_bias=True),
    # Small enough to train on a 2-core CPU (tests, demos); not an ImageNet shape.
    "vit_micro": ViTSpec(128, 4, 4, 2.0, qkv_bias=True, drop_path=0.0),
}
# DINOv2 (Oquab et al. 2023; facebookresearch/dinov2 `vit_small/base/large`): patch 14, LayerScale, qkv bias,
# head size 64; pre-trained on a 37 x 37 grid (518 px); the "_reg4" variants add 4 register tokens (Darcet et
# al. 2024). Their position grids resample bicubically, as timm and the authors do.
_DINOV2 = {"s14": (384, 12, 6), "b14": (768, 12, 12), "l14": (1024, 24, 16)}
for _name, (_dim, _depth, _heads) in _DINOV2.items():
    for _suffix, _registers in (("", 0), ("_reg4", 4)):
        PRESETS[f"dinov2_vit{_name}{_suffix}"] = ViTSpec(
            _dim, _depth, _heads, 4.0, qkv_bias=True, patch_size=14, drop_path=0.0, layer_scale=1e-5,
            registers=_registers, pos_resample="bicubic",
        )  # fmt: skip


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # [B, N, D]


def conv_stem_widths(patch_size: int, embed_dim: int) -> list[int]:
    """Channels of the stride-2 3x3 convolutions of the conv stem: log2(patch_size) layers doubling up to
    embed_dim (Xiao et al. 2021, "Early Convolutions Help Transformers See Better": 24-48-96-192 for a
    192-d ViT at patch 16)."""
    layers = patch_size.bit_length() - 1
    if patch_size < 2 or 1 << layers != patch_size:
        raise ValueError(f"the conv stem needs a power-of-two patch size >= 2, got {patch_size}")
    return [max(embed_dim >> (layers - 1 - i), 8) for i in range(layers)]


class ConvStem(nn.Module):
    """Early convolutions: stride-2 3x3 conv + BatchNorm + ReLU layers reaching the total stride
    `patch_size`, then a 1x1 projection to the embedding width. Same token grid as the patchify stem."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels = 3
        for width in conv_stem_widths(patch_size, embed_dim):
            layers += [
                nn.Conv2d(channels, width, kernel_size=3, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(width),
                nn.ReLU(inplace=True),
            ]
            channels = width
        self.stem = nn.Sequential(*layers)
        self.proj = nn.Conv2d(channels, embed_dim, kernel_size=1)

    def forward(self, x: Tensor) -> Tensor:
        # oneDNN's convolutions run faster on NHWC (the step's compute 1.58 -> 1.46 s, docs/benchmarks.md),
        # and an NHWC output flattens to contiguous [B, N, D] tokens without a copy.
        x = self.proj(self.stem(x.contiguous(memory_format=torch.channels_last)))
        return x.flatten(2).transpose(1, 2)  # [B, N, D]


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qkv_bias: bool, scale: float | None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = scale
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], scale=self.scale)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class DropPath(nn.Module):
    """Stochastic depth: drops the whole residual branch per sample, in training only."""

    def __init__(self, prob: float) -> None:
        super().__init__()
        self.prob = prob

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.prob == 0.0:
            return x
        keep = 1.0 - self.prob
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


class LayerScale(nn.Module):
    """Per-channel scale of a residual branch (CaiT; DINOv2's `ls1` / `ls2`)."""

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, spec: ViTSpec, drop_path: float) -> None:
        super().__init__()
        dim = spec.embed_dim
        self.norm1 = nn.LayerNorm(dim, eps=spec.norm_eps)
        self.attn = Attention(dim, spec.num_heads, spec.qkv_bias, spec.attn_scale)
        self.norm2 = nn.LayerNorm(dim, eps=spec.norm_eps)
        self.mlp = Mlp(dim, int(dim * spec.mlp_ratio))
        self.drop_path = DropPath(drop_path)
        scaled = spec.layer_scale is not None
        self.ls1 = LayerScale(dim, spec.layer_scale) if scaled else nn.Identity()
        self.ls2 = LayerScale(dim, spec.layer_scale) if scaled else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.drop_path(self.ls1(self.attn(self.norm1(x))))
        return x + self.drop_path(self.ls2(self.mlp(self.norm2(x))))


class VisionTransformer(nn.Module):
    """ViT returning (CLS token [B, D], patch tokens [B, N, D]) after the final norm."""

    def __init__(self, spec: ViTSpec, img_size: int) -> None:
        super().__init__()
        if img_size % spec.patch_size:
            raise ValueError(f"image size {img_size} is not divisible by the patch size {spec.patch_size}")
        self.spec = spec
        self.img_size = img_size
        self.grid = img_size // spec.patch_size
        dim = spec.embed_dim
        stem = ConvStem if spec.stem == "conv" else PatchEmbed
        self.patch_embed = stem(spec.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        # With registers, neither CLS nor the registers have a position (timm's `no_embed_class` form, into
        # which `dinov2_state` folds the authors' CLS position); without, the table's first row is CLS's.
        self.reg_token = nn.Parameter(torch.zeros(1, spec.registers, dim)) if spec.registers else None
        self.pos_embed = nn.Parameter(torch.zeros(1, self.grid * self.grid + self.pos_prefix, dim))
        rates = torch.linspace(0, spec.drop_path, spec.depth).tolist()  # timm's linear decay rule
        self.blocks = nn.ModuleList(Block(spec, rate) for rate in rates)
        self.norm = nn.LayerNorm(dim, eps=spec.norm_eps)
        self.grad_checkpointing = False  # training: recompute each block in the backward pass
        self._init_weights()

    @property
    def embed_dim(self) -> int:
        return self.spec.embed_dim

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid

    @property
    def pos_prefix(self) -> int:
        """Rows of the position table before the patches': 1 (CLS) or 0 (a model with registers)."""
        return 0 if self.spec.registers else 1

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        if self.reg_token is not None:
            nn.init.trunc_normal_(self.reg_token, std=0.02)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.Conv2d) and isinstance(self.patch_embed, ConvStem):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        if images.shape[-2:] != (self.img_size, self.img_size):
            raise ValueError(
                f"expected {self.img_size}x{self.img_size} images, got {tuple(images.shape[-2:])}"
            )
        x = self.patch_embed(images)
        cls = self.cls_token.expand(x.shape[0], -1, -1)
        if self.reg_token is None:
            x = torch.cat([cls, x], dim=1) + self.pos_embed
        else:  # [CLS, registers, patches]; only the patches have positions
            x = torch.cat([cls, self.reg_token.expand(x.shape[0], -1, -1), x + self.pos_embed], dim=1)
        for block in self.blocks:
            if self.grad_checkpointing and self.training and torch.is_grad_enabled():
                x = checkpoint(block, x, use_reentrant=False)
            else:
                x = block(x)
        x = self.norm(x)
        return x[:, 0], x[:, 1 + self.spec.registers :]  # registers stay out of ASA's patch set


def build_vit(
    preset: str,
    img_size: int,
    drop_path: float | None = None,
    patch_size: int | None = None,
    stem: Stem = "patchify",
) -> VisionTransformer:
    """Build a preset backbone; `drop_path` and `patch_size` (None: the preset's) override the preset's,
    `stem` chooses the patchify or the conv stem."""
    if preset not in PRESETS:
        raise ValueError(f"unknown backbone preset {preset!r}; choose one of {sorted(PRESETS)}")
    spec = replace(PRESETS[preset], stem=stem)
    if drop_path is not None:
        spec = replace(spec, drop_path=drop_path)
    if patch_size is not None:
        spec = replace(spec, patch_size=patch_size)
    return VisionTransformer(spec, img_size)


# --- pretrained weights -------------------------------------------------------------------------------------


@dataclass
class LoadReport:
    """What `load_pretrained` did: keys the checkpoint lacked, keys it had that the model ignores, tensors
    it resampled to fit, and patch-embedding tensors it skipped because the model's stem differs."""

    missing: list[str]
    unexpected: list[str]
    resampled: list[str]
    skipped: list[str] = dataclasses.field(default_factory=list)
    ignored: list[str] = dataclasses.field(default_factory=list)  # read and not needed (DINOv2's mask_token)
    converted: str | None = None  # the layout the file was converted from, if any

    def __str__(self) -> str:
        parts = [
            f"missing {len(self.missing)}: {self.missing}",
            f"unexpected {len(self.unexpected)}: {self.unexpected}",
        ]
        if self.converted:
            parts.insert(0, f"converted from {self.converted}")
        if self.ignored:
            parts.append(f"ignored (pre-training only): {self.ignored}")
        if self.resampled:
            parts.append(f"resampled: {self.resampled}")
        if self.skipped:
            parts.append(
                f"skipped {len(self.skipped)} patch-embedding tensors (the model's stem or patch size "
                f"differs; its own stem starts from random weights): {self.skipped}"
            )
        return "; ".join(parts)


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Read a local `.safetensors`, `.pth`, `.pt` or `.bin` file; unwrap `model` / `state_dict` nesting and a
    DistributedDataParallel `module.` prefix."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{path}: not a state dict of tensors")
    if all(k.startswith("module.") for k in state):
        state = {k.removeprefix("module."): v for k, v in state.items()}
    return state


def resample_pos_embed(
    pos_embed: Tensor, grid: int, prefix: int = 1, mode: Literal["bilinear", "bicubic"] = "bilinear"
) -> Tensor:
    """Resample a [1, prefix + g*g, D] position table to [1, prefix + grid*grid, D]; the `prefix` rows (CLS's
    position, or none) are kept. Bicubic resampling is antialiased (timm's rule for DINOv2 grids)."""
    head, patch_pos = pos_embed[:, :prefix], pos_embed[:, prefix:]
    old = math.isqrt(patch_pos.shape[1])
    if old * old != patch_pos.shape[1]:
        raise ValueError(f"position table with {patch_pos.shape[1]} patch positions is not a square grid")
    if old == grid:
        return pos_embed
    d = patch_pos.shape[-1]
    patch_pos = patch_pos.reshape(1, old, old, d).permute(0, 3, 1, 2).float()
    if mode == "bicubic":
        patch_pos = F.interpolate(patch_pos, size=(grid, grid), mode="bicubic", antialias=True)
    else:
        patch_pos = F.interpolate(patch_pos, size=(grid, grid), mode="bilinear", align_corners=False)
    patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid * grid, d).to(pos_embed.dtype)
    return torch.cat([head, patch_pos], dim=1)


def table_prefix(pos_embed: Tensor) -> int:
    """1 when the table's first row is CLS's (1 + a square number of rows), else 0."""
    rows = pos_embed.shape[1]
    return 1 if math.isqrt(rows - 1) ** 2 == rows - 1 else 0


DINOV2_AUTHORS = "the DINOv2 authors' layout"
_CHUNKED_BLOCK = re.compile(r"^blocks\.\d+\.(\d+)\.")


def dinov2_state(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], list[str]]:
    """The DINOv2 authors' checkpoint (`dinov2_vit?14[_reg4]_pretrain.pth`) in timm's layout, which this
    module uses: `mask_token` dropped (returned as ignored), FSDP-chunked `blocks.C.I.*` renumbered
    `blocks.I.*`, and with registers `register_tokens` -> `reg_token`, CLS's position folded into
    `cls_token` (neither CLS nor the registers then have a position row). The forward is unchanged."""
    state = {_CHUNKED_BLOCK.sub(r"blocks.\1.", k): v for k, v in state.items()}
    ignored = ["mask_token"] if state.pop("mask_token", None) is not None else []
    registers = state.pop("register_tokens", None)
    if registers is not None:
        state["reg_token"] = registers
        state["cls_token"] = state["cls_token"] + state["pos_embed"][:, :1]
        state["pos_embed"] = state["pos_embed"][:, 1:]
    return state, ignored


def load_pretrained(model: VisionTransformer, path: str | Path) -> LoadReport:
    """Load ImageNet (timm-named) weights into `model`, resampling the position grid to the input grid.
    The backbone of an asa-geoloc checkpoint (keys `backbone.*`) loads the same way (fine-tuning).

    The patch embedding loads as a unit: when the file's `patch_embed.*` tensors are not exactly the model's
    (a conv stem, another patch size), all of them are skipped and reported. Other shape mismatches than
    the position grid are errors; the classifier `head.*` of an ImageNet checkpoint is reported as
    unexpected and ignored.
    """
    return load_backbone_state(model, read_state_dict(path), str(path))


def load_backbone_state(
    model: VisionTransformer, state: dict[str, Tensor], source: str = "the weights"
) -> LoadReport:
    """`load_pretrained` on a state dict already read (`source` names it in errors)."""
    if any(k.startswith("backbone.") for k in state):  # an asa-geoloc checkpoint: take its backbone
        state = {k.removeprefix("backbone."): v for k, v in state.items() if k.startswith("backbone.")}
    converted, ignored = None, []
    if "mask_token" in state:  # only the DINOv2 authors' files have one
        state, ignored = dinov2_state(state)
        converted = DINOV2_AUTHORS
    own = model.state_dict()
    skipped = skip_foreign_patch_embedding(state, own)
    resampled = []
    if "pos_embed" in state and state["pos_embed"].shape != own["pos_embed"].shape:
        prefix = table_prefix(state["pos_embed"])
        if prefix != model.pos_prefix:
            raise ValueError(
                f"{source}: its position table {'has' if prefix else 'has no'} a CLS row and this backbone's "
                f"{'has' if model.pos_prefix else 'has not'} (a model with register tokens has none): "
                "load a checkpoint of the same variant"
            )
        state["pos_embed"] = resample_pos_embed(
            state["pos_embed"], model.grid, prefix, model.spec.pos_resample
        )
        resampled.append("pos_embed")
    bad = [
        f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(own[k].shape)}"
        for k, v in state.items()
        if k in own and v.shape != own[k].shape
    ]
    if bad:
        raise ValueError(
            f"{source}: tensor shapes do not match this backbone ({model.spec}): " + "; ".join(bad)
        )
    result = model.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)
    unexpected = sorted(k for k in state if k not in own)
    missing = sorted(k for k in result.missing_keys if not is_adapter(k))  # adapters start afresh
    return LoadReport(missing, unexpected, resampled, skipped, ignored, converted)


def skip_foreign_patch_embedding(state: dict[str, Tensor], own: dict[str, Tensor]) -> list[str]:
    """Remove the file's `patch_embed.*` tensors from `state` unless they are exactly the model's (names and
    shapes); returns the removed names. A file of another width keeps them, so that the shape check names
    the real mismatch."""
    theirs = {k: v.shape for k, v in state.items() if k.startswith("patch_embed.")}
    mine = {k: v.shape for k, v in own.items() if k.startswith("patch_embed.")}
    width = state.get("patch_embed.proj.weight")
    if theirs == mine or width is None or width.shape[0] != own["patch_embed.proj.weight"].shape[0]:
        return []
    for key in theirs:
        del state[key]
    return sorted(theirs)
