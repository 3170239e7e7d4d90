"""pyproject.toml's package data names files that exist, and every non-module file the packages ship is named
(an installed app without its protocol files, migrations, styles or checkpoints fails only when a user runs it)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DATA = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
PACKAGES = ["protocols", "policies", "hardware", "analysis", "studyapp"]


def _covered(package: str) -> set[Path]:
    return {
        p for pattern in PACKAGE_DATA.get(package, []) for p in (ROOT / package).glob(pattern) if p.is_file()
    }


def test_every_package_data_pattern_matches_a_file() -> None:
    assert set(PACKAGE_DATA) <= set(PACKAGES)
    for package, patterns in PACKAGE_DATA.items():
        for pattern in patterns:
            assert any(p.is_file() for p in (ROOT / package).glob(pattern)), (
                f"{package}: {pattern} matches nothing"
            )


def test_every_data_file_of_the_packages_is_listed() -> None:
    for package in PACKAGES:
        data = {
            p
            for p in (ROOT / package).rglob("*")
            if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts
        }
        missing = sorted(str(p.relative_to(ROOT)) for p in data - _covered(package))
        assert not missing, f"not in [tool.setuptools.package-data]: {missing}"
