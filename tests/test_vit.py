"""The ViT backbone: preset shapes, attention, drop-path and loading timm-named ImageNet weights."""

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from model.vit import PRESETS, build_vit, load_pretrained, read_state_dict


def timm_state_dict(preset: str, grid: int = 14, with_head: bool = True) -> dict[str, torch.Tensor]:
    """A state dict named and shaped as timm's ImageNet ViT checkpoints (written independently of our
    modules), with random values."""
    s = PRESETS[preset]
    d, hidden, p = s.embed_dim, int(s.embed_dim * s.mlp_ratio), s.patch_size
    g = torch.Generator().manual_seed(0)

    def rand(*shape):
        return torch.randn(*shape, generator=g)

    state = {
        "cls_token": rand(1, 1, d),
        "pos_embed": rand(1, grid * grid + 1, d),
        "patch_embed.proj.weight": rand(d, 3, p, p),
        "patch_embed.proj.bias": rand(d),
        "norm.weight": rand(d),
        "norm.bias": rand(d),
    }
    for i in range(s.depth):
        b = f"blocks.{i}."
        state |= {
            b + "norm1.weight": rand(d),
            b + "norm1.bias": rand(d),
            b + "attn.qkv.weight": rand(3 * d, d),
            b + "attn.proj.weight": rand(d, d),
            b + "attn.proj.bias": rand(d),
            b + "norm2.weight": rand(d),
            b + "norm2.bias": rand(d),
            b + "mlp.fc1.weight": rand(hidden, d),
            b + "mlp.fc1.bias": rand(hidden),
            b + "mlp.fc2.weight": rand(d, hidden),
            b + "mlp.fc2.bias": rand(d),
        }
        if s.qkv_bias:
            state[b + "attn.qkv.bias"] = rand(3 * d)
    if with_head:
        state |= {"head.weight": rand(1000, d), "head.bias": rand(1000)}
    return state


def test_paper_backbone_shape():
    vit = build_vit("vit_small_fsra", 256)
    assert sum(p.numel() for p in vit.parameters()) == pytest.approx(48.0e6, rel=0.01)
    assert vit.num_patches == 256 and vit.embed_dim == 768 and len(vit.blocks) == 8
    assert vit.blocks[0].attn.qkv.bias is None and vit.blocks[0].attn.scale == 768**-0.5
    assert vit.blocks[0].mlp.fc1.out_features == 2304
    assert vit.blocks[-1].drop_path.prob == pytest.approx(0.1) and vit.blocks[0].drop_path.prob == 0.0


@pytest.mark.parametrize(
    ("preset", "size", "dim"), [("vit_small", 224, 384), ("vit_tiny", 96, 192), ("vit_micro", 64, 128)]
)
def test_outputs_cls_and_patch_tokens(preset, size, dim):
    vit = build_vit(preset, size).eval()
    cls, patches = vit(torch.randn(2, 3, size, size))
    assert cls.shape == (2, dim) and patches.shape == (2, (size // 16) ** 2, dim)
    # Final norm applied: every token is zero-mean / unit-variance before the affine LayerNorm parameters.
    torch.testing.assert_close(patches.mean(-1), torch.zeros(2, (size // 16) ** 2), atol=1e-4, rtol=0)


def test_rejects_wrong_input_size_and_bad_grid():
    vit = build_vit("vit_micro", 64)
    with pytest.raises(ValueError, match="64x64"):
        vit(torch.randn(1, 3, 48, 48))
    with pytest.raises(ValueError, match="divisible"):
        build_vit("vit_micro", 100)
    with pytest.raises(ValueError, match="unknown backbone"):
        build_vit("resnet50", 256)


def test_attention_matches_explicit_softmax_with_custom_scale():
    vit = build_vit("vit_small_fsra", 32)
    attn = vit.blocks[0].attn
    x = torch.randn(2, 5, 768)
    b, n, d = x.shape
    q, k, v = attn.qkv(x).reshape(b, n, 3, 8, 96).permute(2, 0, 3, 1, 4)
    weights = (q @ k.transpose(-1, -2) * 768**-0.5).softmax(-1)  # legacy scale, not 96**-0.5
    expected = attn.proj((weights @ v).transpose(1, 2).reshape(b, n, d))
    torch.testing.assert_close(attn(x), expected, rtol=1e-4, atol=1e-5)


def test_drop_path_only_in_training():
    vit = build_vit("vit_micro", 32, drop_path=0.5)
    x = torch.randn(4, 3, 32, 32)
    vit.eval()
    assert torch.equal(vit(x)[0], vit(x)[0])
    vit.train()
    torch.manual_seed(0)
    first = vit(x)[0]
    assert not torch.equal(first, vit(x)[0])


@pytest.mark.parametrize(
    ("preset", "size"), [("vit_small_fsra", 256), ("vit_small", 256), ("vit_tiny", 256), ("vit_micro", 128)]
)
def test_loads_timm_checkpoint_with_grid_resampling(tmp_path, preset, size):
    state = timm_state_dict(preset, grid=14)
    path = tmp_path / "imagenet.pth"
    torch.save({"model": state}, path)  # nested, as some releases ship them
    vit = build_vit(preset, size)
    report = load_pretrained(vit, path)
    assert report.missing == [] and report.unexpected == ["head.bias", "head.weight"]
    assert report.resampled == ["pos_embed"]
    own = vit.state_dict()
    grid = size // 16
    assert own["pos_embed"].shape == (1, grid * grid + 1, PRESETS[preset].embed_dim)
    torch.testing.assert_close(own["pos_embed"][:, :1], state["pos_embed"][:, :1])  # CLS position kept
    source = state["pos_embed"][:, 1:].reshape(1, 14, 14, -1).permute(0, 3, 1, 2)
    expected = F.interpolate(source, size=(grid, grid), mode="bilinear", align_corners=False)
    torch.testing.assert_close(own["pos_embed"][0, 1:], expected.permute(0, 2, 3, 1).reshape(grid * grid, -1))
    for key in ("patch_embed.proj.weight", "blocks.0.attn.qkv.weight", "norm.bias"):
        torch.testing.assert_close(own[key], state[key])


def test_reads_safetensors_bin_and_wrapped_files(tmp_path):
    state = timm_state_dict("vit_micro", grid=4, with_head=False)
    save_file(state, str(tmp_path / "w.safetensors"))
    torch.save({"state_dict": {"module." + k: v for k, v in state.items()}}, tmp_path / "w.bin")
    for name in ("w.safetensors", "w.bin"):
        loaded = read_state_dict(tmp_path / name)
        assert set(loaded) == set(state)
        torch.testing.assert_close(loaded["pos_embed"], state["pos_embed"])
    vit = build_vit("vit_micro", 64)
    report = load_pretrained(vit, tmp_path / "w.safetensors")
    assert report.resampled == [] and report.missing == [] and report.unexpected == []


def test_reports_missing_keys_and_rejects_wrong_shapes(tmp_path):
    state = timm_state_dict("vit_micro", grid=4, with_head=False)
    del state["norm.weight"]
    torch.save(state, tmp_path / "partial.pth")
    report = load_pretrained(build_vit("vit_micro", 64), tmp_path / "partial.pth")
    assert report.missing == ["norm.weight"]
    assert "missing 1" in str(report)
    wrong = timm_state_dict("vit_tiny", grid=4)
    torch.save(wrong, tmp_path / "tiny.pth")
    with pytest.raises(ValueError, match=r"patch_embed\.proj\.weight"):
        load_pretrained(build_vit("vit_micro", 64), tmp_path / "tiny.pth")
    with pytest.raises(FileNotFoundError):
        load_pretrained(build_vit("vit_micro", 64), tmp_path / "absent.pth")


def test_loads_the_backbone_of_an_asa_checkpoint(tmp_path):
    from model.checkpoint import save_checkpoint
    from model.config import ModelConfig
    from model.network import ASANet

    torch.manual_seed(3)
    trained = ASANet(ModelConfig(backbone="vit_micro", img_size=64, num_classes=7))
    path = save_checkpoint(tmp_path / "stage1.safetensors", trained)
    fresh = build_vit("vit_micro", 64)
    report = load_pretrained(fresh, path)
    assert report.missing == [] and report.unexpected == []  # heads are not backbone weights: not offered
    assert all(torch.equal(v, trained.backbone.state_dict()[k]) for k, v in fresh.state_dict().items())
