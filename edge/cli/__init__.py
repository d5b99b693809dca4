"""The on-board command line (`PACKAGE/cli/COMMAND.py`): `asa-edge` (`edge.cli.edge`), torch-free."""
