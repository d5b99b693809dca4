"""Positioning's command line (`PACKAGE/cli/COMMAND.py`): `asa-track` (`locate.cli.track`)."""
