"""Build hook of `chorus-ensembles` (metadata in pyproject.toml): leave out the modules that the
`chorus-ensembles-client` distribution ships (packaging/chorus_split.py says which and why)."""

import sys
from pathlib import Path

from setuptools import setup

sys.path.insert(0, str(Path(__file__).resolve().parent / "packaging"))
from chorus_split import MainBuildPy

setup(cmdclass={"build_py": MainBuildPy})
