"""The model's command lines, one module per command (the project's convention: `PACKAGE/cli/COMMAND.py`
with `build_parser` and `main`): `asa-train`, `asa-eval`, `asa-explain`, `asa-export`, and
`python -m model.cli.strip` / `python -m model.cli.recalibrate`."""
