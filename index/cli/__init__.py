"""The index's command line (`PACKAGE/cli/COMMAND.py`): `asa-index` (`index.cli.index`)."""
