"""The rig tests use the device doubles and the synthetic recording of tests/hardware/real."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "hardware" / "real"))
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "hardware"))
sys.path.insert(0, str(Path(__file__).parent))
