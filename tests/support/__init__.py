"""Plain helpers shared by the test modules (`from tests.support.X import ...`); fixtures live in
tests/conftest.py. No test module imports another test module."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
