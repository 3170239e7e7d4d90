"""docs/ARCHITECTURE.md's dependency direction, checked in fresh interpreters: what each package may not load."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ["torch", "pybullet", "open3d", "sqlalchemy", "textual", "pandas", "matplotlib", "statsmodels"]

# package -> modules that importing it (and all its submodules) must never load
FORBIDDEN = {
    "protocols": ["studyapp", "policies", "hardware", "analysis", *HEAVY, "numpy"],
    "policies": [
        "studyapp",
        "hardware",
        "analysis",
        "textual",
        "sqlalchemy",
        "pybullet",
        "rtde_control",
        "pyrealsense2",
        "pyspacemouse",
    ],
    "hardware": ["studyapp", "policies", "analysis", "textual", "sqlalchemy", "torch"],
    "analysis": [
        "studyapp",
        "policies",
        "hardware",
        "protocols",
        "torch",
        "pybullet",
        "sqlalchemy",
        "textual",
    ],
    "studyapp.study": ["textual", "torch", "pybullet"],
    "studyapp.cli": ["textual", "torch", "pybullet", "open3d", "pandas"],
}
# package -> the modules of a forbidden package it may load all the same: analysis reads the study's vocabulary
# (pure data, the standard library only) from protocols, and nothing else of it
ALLOWED = {"analysis": {"protocols", "protocols.vocabulary"}}

PROBE = r"""
import importlib, json, pkgutil, sys
name = sys.argv[1]
pkg = importlib.import_module(name)
walked, failed = [name], []
if hasattr(pkg, "__path__"):  # a package: every module in it, as a user of any of them would load it
    for info in pkgutil.walk_packages(pkg.__path__, prefix=name + "."):
        if ".migrations" in info.name:  # Alembic's scripts run only inside Alembic
            continue
        walked.append(info.name)
        try:
            importlib.import_module(info.name)
        except Exception as exc:  # reported, and the test fails on it: an unimportable module proves nothing
            failed.append(f"{info.name}: {type(exc).__name__}: {exc}")
print(json.dumps({"modules": sorted(sys.modules), "walked": walked, "failed": failed}))
"""

ROOT = Path(__file__).resolve().parents[1]


def _module_files(package: str) -> set[str]:
    """Dotted names of the package's modules on disk (migrations aside)."""
    base = ROOT / package
    out = set()
    for path in base.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        if "migrations" in rel.parts:
            continue
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out.add(".".join(parts))
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_does_not_load_what_it_must_not(package: str) -> None:
    res = subprocess.run([sys.executable, "-c", PROBE, package], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    probe = json.loads(res.stdout.strip().splitlines()[-1])
    # Every module was imported: one that fails to import (a device library gone, a broken import) would
    # otherwise drop out of the check unseen; the real adapters import their device libraries lazily.
    assert probe["failed"] == [], probe["failed"]
    if "." not in package:  # and the walk reached every module file of the package
        assert set(probe["walked"]) == _module_files(package)
    loaded = set(probe["modules"]) - ALLOWED.get(package, set())
    bad = sorted(m for m in loaded if any(m == f or m.startswith(f + ".") for f in FORBIDDEN[package]))
    assert not bad, f"importing {package} (and its submodules) loaded {bad}"


def test_real_device_libraries_are_not_loaded_by_the_simulation_path() -> None:
    code = (
        "import hardware, sys; import importlib; importlib.import_module('hardware.sim'); "
        "print([m for m in ('rtde_control', 'rtde_receive', 'pyrealsense2', 'pyspacemouse') if m in sys.modules])"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
