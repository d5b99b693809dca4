"""The generator's command line (`PACKAGE/cli/COMMAND.py`): `asa-synth` (`synth.cli.synth`)."""
