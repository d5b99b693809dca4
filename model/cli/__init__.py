"""The `asa-train` and `asa-eval` commands: argument parsing, printing and exit codes around the library
modules model/train.py and model/evaluate.py."""
