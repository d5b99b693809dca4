"""DINOv2 backbones (issue 17): the presets load state dicts with the published key names and shapes, in the
authors' layout and in timm's, with no missing or unexpected keys; the position grid is resampled to the
input grid and kept at the original size; the token sequence the blocks see is the authors' own; registers
stay out of ASA's patch set.

The expected layouts are written here from the published model definitions (facebookresearch/dinov2
`vision_transformer.py`, `hub/backbones.py`; timm's `_convert_dinov2`), not from `model/vit.py`.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from model.config import ModelConfig
from model.network import ASANet
from model.vit import DINOV2_AUTHORS, build_vit, load_backbone_state

# (embed_dim, depth); patch 14, MLP ratio 4, a 37 x 37 grid (518 px) for every published checkpoint.
SHAPES = {"s14": (384, 12), "b14": (768, 12), "l14": (1024, 24)}
GRID = 37


def authors_state(dim: int, depth: int, registers: int) -> dict[str, torch.Tensor]:
    """`dinov2_vit?14[_reg4]_pretrain.pth`: what the hub builder loads with strict=True (random values)."""
    shapes = {
        "cls_token": (1, 1, dim),
        "pos_embed": (1, 1 + GRID * GRID, dim),  # CLS's position included
        "mask_token": (1, dim),
        "patch_embed.proj.weight": (dim, 3, 14, 14),
        "patch_embed.proj.bias": (dim,),
        "norm.weight": (dim,),
        "norm.bias": (dim,),
    }
    if registers:
        shapes["register_tokens"] = (1, registers, dim)
    for n in range(depth):
        shapes |= {
            f"blocks.{n}.norm1.weight": (dim,),
            f"blocks.{n}.norm1.bias": (dim,),
            f"blocks.{n}.attn.qkv.weight": (3 * dim, dim),
            f"blocks.{n}.attn.qkv.bias": (3 * dim,),
            f"blocks.{n}.attn.proj.weight": (dim, dim),
            f"blocks.{n}.attn.proj.bias": (dim,),
            f"blocks.{n}.ls1.gamma": (dim,),
            f"blocks.{n}.norm2.weight": (dim,),
            f"blocks.{n}.norm2.bias": (dim,),
            f"blocks.{n}.mlp.fc1.weight": (4 * dim, dim),
            f"blocks.{n}.mlp.fc1.bias": (4 * dim,),
            f"blocks.{n}.mlp.fc2.weight": (dim, 4 * dim),
            f"blocks.{n}.mlp.fc2.bias": (dim,),
            f"blocks.{n}.ls2.gamma": (dim,),
        }
    generator = torch.Generator().manual_seed(dim + registers)
    return {k: torch.randn(shape, generator=generator) * 0.02 for k, shape in shapes.items()}


def timm_state(authors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """timm's `vit_*_patch14[_reg4]_dinov2.lvd142m` layout of the same weights: no mask_token; with
    registers `reg_token`, CLS's position added to `cls_token` and `pos_embed` without a CLS row."""
    state = {k: v for k, v in authors.items() if k != "mask_token"}
    if "register_tokens" in state:
        state["reg_token"] = state.pop("register_tokens")
        state["cls_token"] = state["cls_token"] + state["pos_embed"][:, :1]
        state["pos_embed"] = state["pos_embed"][:, 1:]
    return state


VARIANTS = [(size, registers) for size in SHAPES for registers in (0, 4)]


@pytest.mark.parametrize("size, registers", VARIANTS)
@pytest.mark.parametrize("layout", ["authors", "timm"])
def test_published_layouts_load_with_nothing_missing_or_unexpected(size, registers, layout):
    dim, depth = SHAPES[size]
    preset = f"dinov2_vit{size}" + ("_reg4" if registers else "")
    model = build_vit(preset, 224)  # a 16 x 16 grid
    authors = authors_state(dim, depth, registers)
    state = authors if layout == "authors" else timm_state(authors)
    report = load_backbone_state(model, dict(state))
    assert report.missing == [] and report.unexpected == [], report
    assert report.resampled == ["pos_embed"]
    assert report.ignored == (["mask_token"] if layout == "authors" else [])
    assert report.converted == (DINOV2_AUTHORS if layout == "authors" else None)
    assert model.pos_embed.shape == (1, 16 * 16 + (0 if registers else 1), dim)
    assert torch.equal(model.blocks[depth - 1].ls2.gamma, authors[f"blocks.{depth - 1}.ls2.gamma"])
    if registers:
        assert torch.equal(model.reg_token, authors["register_tokens"])


def first_block_input(model, images: torch.Tensor) -> torch.Tensor:
    """The token sequence the first block receives."""
    seen = []

    class Seen(Exception):
        pass

    def grab(_module, args):
        seen.append(args[0])
        raise Seen

    handle = model.blocks[0].register_forward_pre_hook(grab)
    try:
        with torch.no_grad(), pytest.raises(Seen):
            model(images)
    finally:
        handle.remove()
    return seen[0]


@pytest.mark.parametrize("registers", [0, 4])
def test_at_518_px_the_blocks_see_the_authors_token_sequence(registers):
    """At the pre-training size nothing is resampled, and the first block gets what the authors'
    `prepare_tokens_with_masks` makes: [CLS + pos[0], registers (no position), patches + pos[1:]]."""
    dim, depth = SHAPES["s14"]
    model = build_vit("dinov2_vits14" + ("_reg4" if registers else ""), 518)
    authors = authors_state(dim, depth, registers)
    report = load_backbone_state(model, dict(authors))
    assert report.resampled == [] and report.missing == [] and report.unexpected == []
    images = torch.randn(1, 3, 518, 518, generator=torch.Generator().manual_seed(0))
    patches = F.conv2d(
        images, authors["patch_embed.proj.weight"], authors["patch_embed.proj.bias"], stride=14
    )
    patches = patches.flatten(2).transpose(1, 2) + authors["pos_embed"][:, 1:]
    cls = authors["cls_token"] + authors["pos_embed"][:, :1]
    expected = torch.cat([cls, *([authors["register_tokens"]] if registers else []), patches], dim=1)
    assert torch.allclose(first_block_input(model, images), expected, atol=1e-5)


def test_the_resampled_grid_is_a_smooth_resize_of_the_original():
    dim, depth = SHAPES["s14"]
    authors = authors_state(dim, depth, 0)
    ramp = torch.linspace(-1, 1, GRID)
    table = (ramp.view(GRID, 1) + 2 * ramp.view(1, GRID)).reshape(1, GRID * GRID, 1).expand(1, -1, dim)
    authors["pos_embed"] = torch.cat([torch.full((1, 1, dim), 7.0), table], dim=1).contiguous()
    model = build_vit("dinov2_vits14", 280)  # 20 x 20
    load_backbone_state(model, authors)
    grid = model.pos_embed[0, 1:, 0].reshape(20, 20).detach()
    assert model.pos_embed[0, 0, 0] == 7.0  # the CLS row is kept
    assert grid[0, 0] < grid[0, -1] and grid[0, 0] < grid[-1, 0]  # orientation of both axes kept
    assert torch.allclose(
        grid[1:-1, 1:-1].diff(dim=1).mean(), 2 * grid[1:-1, 1:-1].diff(dim=0).mean(), rtol=0.05
    )


def test_chunked_training_blocks_are_renumbered():
    dim, depth = SHAPES["s14"]
    authors = authors_state(dim, depth, 0)
    chunked = {  # FSDP chunks of 3 blocks: blocks.{chunk}.{index}.*
        (k.replace(f"blocks.{k.split('.')[1]}.", f"blocks.{int(k.split('.')[1]) // 3}.{k.split('.')[1]}.", 1)
         if k.startswith("blocks.") else k): v
        for k, v in authors.items()
    }  # fmt: skip
    assert "blocks.3.11.norm1.weight" in chunked
    model = build_vit("dinov2_vits14", 224)
    report = load_backbone_state(model, chunked)
    assert report.missing == [] and report.unexpected == []
    assert torch.equal(model.blocks[11].norm1.weight, authors["blocks.11.norm1.weight"])


def test_a_variant_mismatch_is_named():
    dim, depth = SHAPES["s14"]
    with pytest.raises(ValueError, match="register tokens"):
        load_backbone_state(build_vit("dinov2_vits14_reg4", 224), timm_state(authors_state(dim, depth, 0)))


def test_registers_stay_out_of_the_asa_patch_set():
    config = ModelConfig(backbone="dinov2_vits14_reg4", img_size=224, num_classes=4)
    model = ASANet(config).eval()
    cls, patches = model.backbone(torch.randn(2, 3, 224, 224))
    assert cls.shape == (2, 384) and patches.shape == (2, 256, 384)
    assert model.describe(torch.randn(2, 3, 224, 224)).shape == (2, config.descriptor_dim)
    with pytest.raises(ValueError):
        ModelConfig(backbone="dinov2_vits14", img_size=256)  # not a multiple of 14
