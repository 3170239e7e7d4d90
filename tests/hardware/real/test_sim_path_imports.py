"""Nothing on the simulation path loads a device library: importing (and building) the simulator's backend,
the CLI, the runner, demonstration recording, and even the rig's own modules and adapters (which load their
libraries in connect()) leaves ur_rtde, pyrealsense2 and pyspacemouse unloaded. Checked in a fresh interpreter."""

from __future__ import annotations

import json
import subprocess
import sys

DEVICE_LIBS = ["rtde_control", "rtde_receive", "dashboard_client", "pyrealsense2", "pyspacemouse", "easyhid"]

PROBE = r"""
import json, sys
import studyapp.cli, studyapp.runner.session, studyapp.runner.registry, studyapp.runner.sim_backend, studyapp.demos, studyapp.cli.demos
import studyapp.lab_settings, studyapp.rig.backend, studyapp.rig.check, studyapp.cli.hardware, studyapp.cli.calibrate
import hardware.real.ur_rtde_arm, hardware.real.ur_servo, hardware.real.realsense, hardware.real.spacemouse
import hardware.real.keyboard, hardware.calibration
studyapp.cli.build_parser()
backend = studyapp.runner.registry.make_backend("sim", tier="fast")
backend.close()
print(json.dumps(sorted(sys.modules)))
"""


def test_simulation_path_loads_no_device_library() -> None:
    res = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr
    loaded = set(json.loads(res.stdout.strip().splitlines()[-1]))
    assert "pybullet" in loaded  # the simulator really was built
    assert not loaded & set(DEVICE_LIBS), sorted(loaded & set(DEVICE_LIBS))
