"""Every path works on the DINOv2 presets (issue 17): training from a local DINOv2 file with each fine-tuning
option, the checkpoint round trip, evaluation, an index build, the service and the ONNX export (S and B;
ViT-L all but the export, which is the same code and a minute of CI). Tiny inputs
(28 px: 2 x 2 patches) keep the compute small; the weights are the presets' full size."""

from __future__ import annotations

import json
import math

import pytest
import torch
from fastapi.testclient import TestClient

from index.build.options import BuildOptions
from index.build.runner import build_index
from index.gallery import GalleryIndex
from model.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from model.config import ModelConfig, TrainConfig
from model.evaluate import evaluate_model
from model.export import export_onnx
from model.losses import asa_loss
from model.network import ASANet
from model.train import build_optimizer, freeze_for_tuning, train
from service.app import create_app
from service.settings import ServiceSettings
from tests.support.index import gallery_sources
from tests.support.models import give_trained_like_final_norm
from tests.support.u1652 import write_train_root

OPTIONS = {
    "full": ({}, {}),
    "lora": ({"lora_rank": 4}, {"lr_adapters": 0.001}),
    "last_block": ({}, {"trainable_blocks": 1}),
}


def pretrained_file(preset: str, path) -> str:
    """A DINOv2-shaped file in the authors' layout (random values, a trained-like final norm so that ASA's
    semantic values are not all zero)."""
    model = ASANet(ModelConfig(backbone=preset, img_size=518, num_classes=2), classifiers=False).backbone
    generator = torch.Generator().manual_seed(0)
    state = {k: torch.randn(v.shape, generator=generator) * 0.02 for k, v in model.state_dict().items()}
    state["norm.weight"] = 1 + 0.5 * torch.randn(state["norm.weight"].shape, generator=generator)
    state["norm.bias"] = 0.5 * torch.randn(state["norm.bias"].shape, generator=generator)
    state["mask_token"] = torch.zeros(1, model.embed_dim)
    if model.reg_token is not None:  # back to the authors' form: registers apart, a CLS position row
        state["register_tokens"] = state.pop("reg_token")
        state["pos_embed"] = torch.cat([torch.zeros(1, 1, model.embed_dim), state["pos_embed"]], dim=1)
    torch.save(state, path)
    return str(path)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, object]:
    """dinov2_vits14_reg4 trained for 2 epochs from a local file in the authors' layout, with LoRA."""
    root = tmp_path_factory.mktemp("dino")
    config = TrainConfig.model_validate({
        "model": {"backbone": "dinov2_vits14_reg4", "img_size": 28, "lora_rank": 4},
        "data": {"root": str(write_train_root(root / "u1652")), "satellite_repeats": 2, "workers": 0},
        "optim": {"optimizer": "adamw", "batch_size": 4, "epochs": 2, "lr_adapters": 1e-3, "milestones": [2]},
        "run": {"pretrained": pretrained_file("dinov2_vits14_reg4", root / "dinov2.pth"),
                "grad_checkpointing": True, "checkpoint_every": 1},
    })  # fmt: skip
    train(config, root / "run")
    return {"run": root / "run", "checkpoint": root / "run" / "last.safetensors"}


def test_training_from_a_local_dinov2_file_runs_and_logs(trained):
    rows = [json.loads(line) for line in (trained["run"] / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(math.isfinite(r["loss"]["total"]) for r in rows)
    model = load_checkpoint(trained["checkpoint"])
    assert model.config.backbone == "dinov2_vits14_reg4" and model.config.lora_rank == 4
    assert model.backbone.blocks[0].attn.qkv.lora_B.abs().sum() > 0  # the adapters trained


def downstream(checkpoint, synth, tmp_path, export: bool = True) -> None:
    """Evaluation, an index build, the service and (with `export`) the ONNX export of one checkpoint."""
    model = load_checkpoint(checkpoint).eval()
    metrics = evaluate_model(model, synth, batch_size=8, workers=0)
    assert 0 <= metrics["drone->satellite"]["R@1"] <= 100 and metrics["drone->satellite"]["queries"] > 0
    index_dir = tmp_path / "index"
    build_index(index_dir, gallery_sources(synth), checkpoint, BuildOptions(view="satellite", workers=0),
                device="cpu", progress=False)  # fmt: skip
    index = GalleryIndex.open(index_dir, file_sha256(checkpoint))
    assert len(index) > 0 and index.dim == model.config.descriptor_dim
    index.close()
    settings = ServiceSettings(checkpoint=checkpoint, satellite_index=index_dir, torch_threads=1)
    tile = next((synth / "test" / "gallery_satellite").rglob("*.jp*g"))
    with TestClient(create_app(settings)) as client:
        answer = client.post("/localize?top_k=3", files={"image": tile.open("rb")})
    assert answer.status_code == 200 and len(answer.json()["features"]) == 3
    assert answer.json()["features"][0]["properties"]["name"] == tile.parent.name  # a tile finds itself
    if export:
        exported = export_onnx(checkpoint, tmp_path / "model.onnx", dynamic_batch=True)
        assert exported.max_abs_diff <= 1e-4
        assert exported.info.model_config["backbone"] == model.config.backbone
        (tmp_path / "model.onnx").unlink()  # 350 MB (ViT-B)


def test_a_trained_checkpoint_goes_through_evaluation_index_service_and_export(trained, synth, tmp_path):
    downstream(trained["checkpoint"], synth, tmp_path)


@pytest.mark.parametrize(
    "preset, lora", [("dinov2_vits14", 0), ("dinov2_vitb14_reg4", 4), ("dinov2_vitl14", 4)]
)
def test_every_preset_goes_through_evaluation_index_service_and_export(preset, lora, synth, tmp_path):
    model = ASANet(
        ModelConfig(backbone=preset, img_size=28, num_classes=4, lora_rank=lora), classifiers=False
    )
    give_trained_like_final_norm(model, seed=5)
    generator = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for block in model.backbone.blocks if lora else []:
            block.attn.qkv.lora_B.normal_(0, 0.01, generator=generator)  # an adapter that changes something
    # ViT-L/14's export (a 1.2 GB graph) took 60 of this test's 105 s on a CI machine; it is the exporter's
    # code for S and B with wider and more blocks, so L goes through everything else.
    checkpoint = save_checkpoint(tmp_path / "m.safetensors", model.eval(), heads=False)
    downstream(checkpoint, synth, tmp_path, export=preset != "dinov2_vitl14")


# ViT-L/14 in full would hold ~5 GB of AdamW state on a CI machine; its LoRA and last-block paths run, and
# the full path is the same code as for S and B.
CASES = [(p, o) for p in ("dinov2_vits14", "dinov2_vitb14_reg4", "dinov2_vitl14") for o in sorted(OPTIONS)]
CASES.remove(("dinov2_vitl14", "full"))


@pytest.mark.parametrize("preset, option", CASES)
def test_a_train_step_and_a_checkpoint_round_trip_for_each_preset_and_option(preset, option, tmp_path):
    model_options, optim_options = OPTIONS[option]
    config = TrainConfig.model_validate({
        "model": {"backbone": preset, "img_size": 28, "num_classes": 4, **model_options},
        "optim": {"optimizer": "adamw", **optim_options},
    })  # fmt: skip
    torch.manual_seed(0)
    model = ASANet(config.model)
    freeze_for_tuning(model, config)
    optimizer = build_optimizer(model, config)
    model.train()
    images = torch.randn(4, 3, 28, 28, generator=torch.Generator().manual_seed(1))
    terms = asa_loss(model(images, images.flip(-1)), torch.arange(4), 0.3, 1.0, 0.0, 0.1)
    terms.total.backward()
    optimizer.step()
    assert math.isfinite(terms.total.item())
    path = save_checkpoint(tmp_path / "m.safetensors", model.eval())
    assert torch.equal(load_checkpoint(path).describe(images), model.describe(images))
