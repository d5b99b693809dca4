"""The backbone levers: conv stem and patch size, through the network, the checkpoint, pretrained loading
and the index's describer; and inference checkpoints without classifier layers."""

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from index.torch_describer import TorchDescriber
from model.checkpoint import (
    CheckpointError,
    is_inference_only,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from model.cli.strip import main as strip_main
from model.config import ModelConfig, TrainConfig
from model.network import ASANet
from model.train import train
from model.vit import ConvStem, PatchEmbed, build_vit, conv_stem_widths, load_pretrained
from tests.support.models import give_trained_like_final_norm
from tests.support.u1652 import write_train_root

VARIANTS = {
    "patchify-16": {},
    "conv-16": {"stem": "conv"},
    "patchify-8": {"patch_size": 8},
    "conv-8": {"stem": "conv", "patch_size": 8},
}


def variant(name: str, size: int = 64) -> ASANet:
    torch.manual_seed(0)
    config = ModelConfig(backbone="vit_micro", img_size=size, num_classes=5, **VARIANTS[name])
    model = ASANet(config).train()
    model(torch.randn(4, 3, size, size), torch.randn(4, 3, size, size))  # BatchNorm statistics move
    return give_trained_like_final_norm(model).eval()


@pytest.mark.parametrize("name", VARIANTS)
def test_each_variant_describes_and_round_trips(name, tmp_path):
    model = variant(name)
    patch = model.config.patch
    assert model.backbone.grid == 64 // patch and model.backbone.pos_embed.shape[1] == (64 // patch) ** 2 + 1
    stem = ConvStem if model.config.stem == "conv" else PatchEmbed
    assert isinstance(model.backbone.patch_embed, stem)
    images = torch.randn(3, 3, 64, 64)
    cls, tokens = model.backbone(images)
    assert cls.shape == (3, 128)
    assert tokens.shape == (3, (64 // patch) ** 2, 128)
    descriptors = model.describe(images)
    assert descriptors.shape == (3, 1536)
    assert torch.allclose(descriptors.norm(dim=1), torch.ones(3), atol=1e-5)
    path = save_checkpoint(tmp_path / "v.safetensors", model)
    config, _ = read_metadata(path)
    assert (config.stem, config.patch) == (model.config.stem, patch)
    assert torch.equal(load_checkpoint(path).describe(images), descriptors)
    describer = TorchDescriber.from_checkpoint(path, "cpu")  # the index and the service load through it
    assert describer.model.config == model.config


def test_conv_stem_reaches_the_patch_stride_with_doubling_widths():
    assert conv_stem_widths(16, 128) == [16, 32, 64, 128]
    assert conv_stem_widths(8, 384) == [96, 192, 384]
    stem = ConvStem(16, 128)
    convs = [m for m in stem.stem if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride for c in convs] == [(2, 2)] * 4 and all(c.kernel_size == (3, 3) for c in convs)
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in stem.stem) == 4
    assert stem.proj.kernel_size == (1, 1)
    for bad in (12, 1):
        with pytest.raises(ValueError, match="power-of-two"):
            conv_stem_widths(bad, 128)


def test_conv_stem_runs_nhwc_and_hands_contiguous_tokens_of_the_nchw_computation():
    torch.manual_seed(0)
    stem = ConvStem(16, 128).eval()
    images = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        tokens = stem(images)
        nchw = stem.proj(stem.stem(images)).flatten(2).transpose(1, 2)
    assert tokens.shape == (2, 16, 128)
    assert tokens.is_contiguous()  # an NCHW output would hand a transposed view on to the blocks
    torch.testing.assert_close(tokens, nchw, rtol=0, atol=1e-5)


def test_patch_size_is_validated_against_the_image_size():
    with pytest.raises(ValidationError, match="divisible by the patch size 12"):
        ModelConfig(backbone="vit_micro", img_size=128, patch_size=12)
    with pytest.raises(ValidationError, match="power-of-two"):
        ModelConfig(backbone="vit_micro", img_size=96, patch_size=12, stem="conv")
    assert ModelConfig(backbone="vit_micro", img_size=128, patch_size=8).patch == 8
    assert ModelConfig().patch == 16 and ModelConfig().stem == "patchify"  # the paper's


def test_patchify_weights_load_into_a_conv_stem_without_the_patch_embedding(tmp_path):
    torch.manual_seed(1)
    source = build_vit("vit_micro", 64)
    torch.save(source.state_dict(), tmp_path / "vit.pth")
    for target in (build_vit("vit_micro", 64, stem="conv"), build_vit("vit_micro", 64, patch_size=8)):
        before = {k: v.clone() for k, v in target.state_dict().items() if k.startswith("patch_embed.")}
        report = load_pretrained(target, tmp_path / "vit.pth")
        assert report.skipped == ["patch_embed.proj.bias", "patch_embed.proj.weight"]
        assert "skipped 2 patch-embedding tensors" in str(report)
        # (BatchNorm tolerates a missing batch counter silently, so torch does not list it.)
        assert report.missing == sorted(k for k in before if not k.endswith("num_batches_tracked"))
        assert report.unexpected == []
        assert all(torch.equal(target.state_dict()[k], v) for k, v in before.items())  # untouched
        assert torch.equal(target.blocks[0].attn.qkv.weight, source.blocks[0].attn.qkv.weight)
    grid8 = build_vit("vit_micro", 64, patch_size=8)
    assert "pos_embed" in load_pretrained(grid8, tmp_path / "vit.pth").resampled  # 4x4 -> 8x8
    # A conv-stem checkpoint's own stem loads into a conv-stem model (fine-tuning stage 2).
    conv = variant("conv-16")
    path = save_checkpoint(tmp_path / "conv.safetensors", conv)
    fresh = build_vit("vit_micro", 64, stem="conv")
    report = load_pretrained(fresh, path)
    assert report.skipped == [] and report.missing == []
    assert all(torch.equal(v, conv.backbone.state_dict()[k]) for k, v in fresh.state_dict().items())


def test_inference_checkpoint_has_no_classifiers_and_describes_the_same(tmp_path, capsys):
    model = variant("conv-8")
    full = save_checkpoint(tmp_path / "full.safetensors", model, {"epoch": 3})
    stripped = tmp_path / "infer.safetensors"
    assert strip_main([str(full), str(stripped)]) == 0
    assert "inference only" in capsys.readouterr().err
    assert is_inference_only(stripped) and not is_inference_only(full)
    assert stripped.stat().st_size < full.stat().st_size
    assert read_metadata(stripped)[1] == {"epoch": 3}
    loaded = load_checkpoint(stripped)
    assert loaded.inference_only and all(head.classifier is None for head in loaded.heads)
    assert not any("classifier" in k for k in loaded.state_dict())
    images = torch.randn(2, 3, 64, 64)
    assert torch.equal(loaded.describe(images), model.describe(images))
    assert torch.equal(
        TorchDescriber.from_checkpoint(stripped, "cpu").model.describe(images), model.describe(images)
    )
    with pytest.raises(RuntimeError, match="no classifier heads"):
        loaded.train()(images, images)
    assert strip_main([str(full), str(full)]) == 2  # never overwrites the run's checkpoint
    # A header without the flag over weights without the classifiers is still refused.
    with safe_open(str(stripped), framework="pt") as f:
        metadata = dict(f.metadata())
    del metadata["inference_only"]
    save_file(load_file(str(stripped)), str(tmp_path / "lie.safetensors"), metadata=metadata)
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_checkpoint(tmp_path / "lie.safetensors")


def test_resuming_from_an_inference_checkpoint_is_refused(tmp_path):
    root = write_train_root(tmp_path / "u1652")
    config = TrainConfig.model_validate({
        "model": {"backbone": "vit_micro", "img_size": 32},
        "data": {"root": str(root), "satellite_repeats": 2, "workers": 0},
        "optim": {"batch_size": 4, "epochs": 2, "milestones": [5]},
    })  # fmt: skip
    run = tmp_path / "run"
    train(config.model_copy(update={"optim": config.optim.model_copy(update={"epochs": 1})}), run)
    assert strip_main([str(run / "last.safetensors"), str(tmp_path / "x.safetensors")]) == 0
    (tmp_path / "x.safetensors").replace(run / "last.safetensors")
    with pytest.raises(CheckpointError, match="inference checkpoint"):
        train(config, run, resume=True)


def test_index_build_and_evaluation_accept_the_stripped_demo_model(synth, satellite_index, tmp_path):
    from index.build.options import BuildOptions
    from index.build.runner import build_index
    from model.checkpoint import DEMO_CHECKPOINT
    from model.evaluate import evaluate_checkpoint
    from tests.support.index import gallery_sources, vectors_of

    # The committed model is itself inference-only: give it (random) classifier layers, as training has.
    demo = load_checkpoint(DEMO_CHECKPOINT)
    with_heads = ASANet(demo.config)
    missing, unexpected = with_heads.load_state_dict(demo.state_dict(), strict=False)
    assert not unexpected and missing and all(".classifier." in key for key in missing)
    trained = save_checkpoint(tmp_path / "demo-training.safetensors", with_heads.eval())
    stripped = tmp_path / "demo-inference.safetensors"
    assert strip_main([str(trained), str(stripped)]) == 0
    assert stripped.stat().st_size < 0.3 * trained.stat().st_size
    options = BuildOptions(view="satellite", workers=0, batch_size=4)
    build_index(tmp_path / "index", gallery_sources(synth), stripped, options, device="cpu", progress=False)
    assert np.array_equal(vectors_of(tmp_path / "index"), vectors_of(satellite_index))
    full = evaluate_checkpoint(trained, synth, workers=0, device="cpu")
    assert evaluate_checkpoint(stripped, synth, workers=0, device="cpu") == full
