"""Build hook of `chorus-ensembles-client` (metadata in pyproject.toml beside it): the repository's
`bundles`/`clients` packages, only the modules packaging/chorus_split.py lists."""

import sys
from pathlib import Path

from setuptools import setup

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from chorus_split import ClientBuildPy

setup(cmdclass={"build_py": ClientBuildPy})
