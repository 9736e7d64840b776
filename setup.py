"""Package discovery: every package under the folders that pyproject.toml's package-dir maps, found, not listed.

Everything else about the build is in pyproject.toml. setuptools' own `packages.find` cannot name the packages of
a folder under the prefix it is mapped to (`model/` is `scalablemap.model`), so this file does that one step: a
folder with an __init__.py under a mapped folder is a package of the wheel (tests/test_install.py checks the wheel
against the tree).
"""

import tomllib
from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).resolve().parent


def mapped_packages() -> list[str]:
    mapping = tomllib.loads((HERE / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    packages = []
    for name, folder in mapping.items():
        packages += [name] + [f"{name}.{sub}" for sub in find_packages(str(HERE / folder))]
    return sorted(packages)


setup(packages=mapped_packages())
