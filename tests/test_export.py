"""`asa-export onnx` (model/export): the descriptor as one ONNX graph, its metadata, its parity with torch on
the demo region, int8, and the loaders' refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from index.gallery import GalleryIndex
from index.onnx_describer import OnnxDescriber
from model.checkpoint import DEMO_CHECKPOINT, file_sha256
from model.cli.export import main as export_main
from model.config import ModelConfig
from model.export import PARITY_TOLERANCE, ExportError, export_onnx, quantized_products
from model.images import open_rgb
from model.onnx_format import ExportedModel, OnnxModelError


def region_images(region: Path, view: str) -> list[Path]:
    folder = {"drone": "query_drone", "satellite": "gallery_satellite"}[view]
    return sorted((region / "synth" / "test" / folder).rglob("*.jp*g"))


def test_metadata_records_the_checkpoint_config_and_input(onnx_model, describer):
    info = OnnxDescriber(onnx_model).info
    assert info.checkpoint_sha256 == file_sha256(DEMO_CHECKPOINT)
    assert ModelConfig.model_validate(info.model_config) == describer.config
    assert (info.img_size, info.mean, info.std) == (
        describer.config.img_size,
        describer.config.mean,
        describer.config.std,
    )
    assert info.descriptor_dim == describer.dim and info.precision == "fp32" and info.batch_size is None
    assert info.kmeans_rounds == describer.config.kmeans_iters
    proto = onnx.load(str(onnx_model))
    assert [i.name for i in proto.graph.input] == ["images"] and [o.name for o in proto.graph.output] == [
        "descriptors"
    ]


def test_descriptors_and_rankings_equal_torch_on_the_demo_region(onnx_model, describer, region):
    """Every drone query of the region: fp32 descriptors within 1e-4 of torch's, the same top-1 tile."""
    exported = OnnxDescriber(onnx_model)
    size = describer.config.img_size
    queries = [open_rgb(p, size) for p in region_images(region, "drone")]
    assert len(queries) >= 10
    batch = torch.stack([describer.preprocess(image) for image in queries])
    assert np.array_equal(np.stack([exported.preprocess(image) for image in queries]), batch.numpy())
    ours, theirs = exported.describe_batch(batch.numpy()), describer.describe_batch(batch)
    assert np.abs(ours - theirs).max() <= PARITY_TOLERANCE
    index = GalleryIndex.open(region / "satellite", file_sha256(DEMO_CHECKPOINT))
    top_onnx = [hits[0].id for hits in index.search(ours, 1)]
    top_torch = [hits[0].id for hits in index.search(theirs, 1)]
    index.close()
    assert top_onnx == top_torch


def test_a_batch_1_graph_describes_a_batch_image_by_image(tmp_path, onnx_model, region):
    fixed = OnnxDescriber(export_onnx(DEMO_CHECKPOINT, tmp_path / "b1.onnx").path)
    assert fixed.info.batch_size == 1
    # images, not noise: on N(0, 1) noise ASA sits near ties where the two graphs' float32 kernels already
    # differ by ~4e-5 (model.export.well_conditioned_inputs); on the region's images by ~3e-6
    images = [open_rgb(p, fixed.img_size) for p in region_images(region, "drone")[:3]]
    inputs = np.stack([fixed.preprocess(image) for image in images])
    assert (
        np.abs(fixed.describe_batch(inputs) - OnnxDescriber(onnx_model).describe_batch(inputs)).max() < 1e-5
    )


def test_int8_is_marked_close_and_refused_unless_asked_for(tmp_path, onnx_model, region, describer):
    result = export_onnx(DEMO_CHECKPOINT, tmp_path / "q.onnx", dynamic_batch=True, int8=True)
    assert result.info.precision == "int8"
    fp32 = onnx.load(str(onnx_model)).graph
    quantized = set(quantized_products(onnx_model))
    assert len(quantized) == 6 * len(describer.model.backbone.blocks)  # the backbone's MatMuls, not the heads
    weights = {t.name: t for t in fp32.initializer}
    saved = sum(4 * np.prod(weights[n.input[1]].dims) for n in fp32.node if n.name in quantized)
    # more than half of their bytes saved: 1-byte weights (2-byte ones would save exactly half)
    assert onnx_model.stat().st_size - result.path.stat().st_size > 0.6 * saved
    ops = [n.op_type for n in onnx.load(str(result.path)).graph.node]
    assert ops.count("MatMulInteger") == len(quantized) and "Conv" in ops and "ConvInteger" not in ops
    with pytest.raises(OnnxModelError, match="int8"):
        OnnxDescriber(result.path)
    quantised = OnnxDescriber(result.path, allow_int8=True)
    queries = [open_rgb(p, quantised.img_size) for p in region_images(region, "drone")[:8]]
    inputs = np.stack([quantised.preprocess(image) for image in queries])
    cosine = (quantised.describe_batch(inputs) * OnnxDescriber(onnx_model).describe_batch(inputs)).sum(1)
    assert (cosine > 0.95).all()  # unit vectors: close to the fp32 descriptor, not equal


def test_loaders_refuse_files_that_are_not_our_models(tmp_path, onnx_model):
    with pytest.raises(OnnxModelError, match="not found"):
        OnnxDescriber(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a protobuf")
    with pytest.raises(OnnxModelError, match="not a loadable ONNX model"):
        OnnxDescriber(tmp_path / "junk.onnx")
    proto = onnx.load(str(onnx_model))
    del proto.metadata_props[:]
    onnx.save(proto, str(tmp_path / "anonymous.onnx"))
    with pytest.raises(OnnxModelError, match="not an asa-geoloc descriptor model"):
        OnnxDescriber(tmp_path / "anonymous.onnx")


def test_an_unfaithful_export_writes_nothing(tmp_path, monkeypatch):
    (tmp_path / "m.onnx").write_bytes(b"an earlier model")
    monkeypatch.setattr("model.export.PARITY_TOLERANCE", 0.0)  # no export is exact to 0
    with pytest.raises(ExportError, match="not faithful"):
        export_onnx(DEMO_CHECKPOINT, tmp_path / "m.onnx")
    assert (tmp_path / "m.onnx").read_bytes() == b"an earlier model"  # not replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]  # no temporary file left


def test_metadata_round_trip_and_damage():
    info = ExportedModel(
        "ab" * 32, {"backbone": "vit_micro"}, 128, (0.5, 0.5, 0.5), (0.2, 0.2, 0.2), 1536, True, 50
    )
    assert ExportedModel.from_metadata(info.metadata()) == info
    damaged = {**info.metadata(), "asa.img_size": "{not json"}
    with pytest.raises(OnnxModelError, match="damaged"):
        ExportedModel.from_metadata(damaged)


def test_cli_writes_a_checked_model_and_reports_errors_in_one_line(tmp_path, capsys):
    assert (
        export_main(
            ["onnx", str(DEMO_CHECKPOINT), "--out", str(tmp_path / "m.onnx"), "--kmeans-rounds", "20"]
        )
        == 0
    )
    line = capsys.readouterr().err.strip()
    assert "fp32" in line and "20 k-means rounds" in line and "max |onnxruntime - torch|" in line
    assert OnnxDescriber(tmp_path / "m.onnx").info.kmeans_rounds == 20
    (tmp_path / "bad.safetensors").write_bytes(b"nope")
    assert export_main(["onnx", str(tmp_path / "bad.safetensors"), "--out", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("asa-export: error:") and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x.onnx").exists()
    assert export_main(["onnx", "--out", str(tmp_path / "y.onnx"), "--kmeans-rounds", "0"]) == 2


def test_attention_is_fused_for_onnxruntime_unless_standard_ops_are_asked_for(
    tmp_path, onnx_model, describer
):
    fused = onnx.load(str(onnx_model))
    blocks = len(describer.model.backbone.blocks)
    ops = [n.op_type for n in fused.graph.node]
    assert ops.count("MultiHeadAttention") == blocks
    assert ops.count("MatMul") == 6 * blocks  # q, k, v (no Slices of a qkv tensor), proj, fc1, fc2
    assert OnnxDescriber(onnx_model).info.attention == "com.microsoft::MultiHeadAttention"
    standard = export_onnx(DEMO_CHECKPOINT, tmp_path / "std.onnx", dynamic_batch=True, standard_ops=True)
    graph = onnx.load(str(standard.path)).graph
    assert {n.domain for n in graph.node} <= {"", "ai.onnx"} and standard.info.attention == "standard"
    inputs = np.random.default_rng(2).standard_normal(
        (3, 3, standard.info.img_size, standard.info.img_size), np.float32
    )
    ours = OnnxDescriber(standard.path).describe_batch(inputs)
    assert np.abs(ours - OnnxDescriber(onnx_model).describe_batch(inputs)).max() <= PARITY_TOLERANCE
    assert np.abs(ours - describer.describe_batch(torch.from_numpy(inputs))).max() <= PARITY_TOLERANCE
