"""Chorus's test suite; its folders mirror the packages."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The checkout the tests run in."""
