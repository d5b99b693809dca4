"""The torch-free localizer (`asa-edge`): an exported ONNX model and an index directory on board, no torch,
no web stack. Depends on the torch-free parts of `index` and `model` only (`tests/test_edge.py` runs it
where importing torch fails)."""
