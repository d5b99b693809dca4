"""The service's command line (`PACKAGE/cli/COMMAND.py`): `asa-serve` (`service.cli.serve`)."""
