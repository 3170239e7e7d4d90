"""A test double of ur_rtde (rtde_control, rtde_receive, dashboard_client) with the library's documented behaviour.

One module stands in for all three (the adapter's ``modules`` setting names it three times). What it reproduces,
from ur_rtde's docstrings and the UR dashboard server's manual:
- the constructors connect or raise RuntimeError (an unreachable host); ``isConnected`` reports it;
- ``servoL`` returns False while protectively stopped or while the control script is not running, True
  otherwise (the robot here tracks the target exactly, so its pose *is* the commanded path);
- a protective stop stops the control script; ``reuploadScript`` restarts it only once it is not running and
  the stop is unlocked; ``stopScript`` ends it;
- ``unlockProtectiveStop`` raises unless ``unlock_after_s`` (the controller's 5 s) passed since the stop, as the
  dashboard server answers "Cannot unlock protective stop until 5s after occurrence";
- ``setWatchdog``/``kickWatchdog`` return True; ``initPeriod``/``waitPeriod`` pace the loop by the wall clock;
- ``getActualMomentum`` is the controller's figure, ``getSafetyMode`` 1 (normal) or 3 (protective stop).

Robots are looked up by host in ``ROBOTS`` (created on first use); ``UNREACHABLE`` hosts refuse to connect,
``CONTROL_FAILS`` hosts connect the receive interface but not the control one, and a ``REFUSES_SERVO_AFTER_S``
host's ``servoL`` returns False from that long after its first accepted one on (the controller refusing a
target; module constants, so a servo process sees them too). Every interface opened is
counted in ``OPEN`` so a test can see a leak.
"""

from __future__ import annotations

import datetime
import threading
import time

import numpy as np

UNREACHABLE: set[str] = {"10.0.0.99"}
CONTROL_FAILS: set[str] = {"10.0.0.98"}
REFUSES_SERVO_AFTER_S: dict[str, float] = {"10.0.0.97": 1.5}
OPEN: dict[str, int] = {"control": 0, "receive": 0}


class FakeRobot:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pose = [0.4, -0.2, 0.3, 0.0, 3.14, 0.0]
        self.q = [0.0, -1.5, 1.5, -1.5, -1.5, 0.0]
        self.force = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
        self.momentum = 0.5
        self.protective = False
        self.t_protective = 0.0
        self.emergency = False
        self.script_running = True
        self.unlock_after_s = 5.0
        # (t, pose) per accepted servoL, t the time.monotonic() at the start of its control period (initPeriod):
        # the servo loop caps each tick by its own clock reading there, and on a loaded machine the servoL call
        # itself may run many milliseconds later
        self.servo_log: list[tuple[float, list[float]]] = []
        self.t_period = time.monotonic()
        self.refuse_after_s: float | None = (
            None  # servoL returns False this long after the first accepted one
        )
        self.refused = 0
        self.calls: list[str] = []
        self.t0 = time.monotonic()

    def protective_stop(self) -> None:
        with self.lock:
            self.protective, self.t_protective, self.script_running = True, time.monotonic(), False


ROBOTS: dict[str, FakeRobot] = {}


def robot(host: str) -> FakeRobot:
    if host not in ROBOTS:
        ROBOTS[host] = FakeRobot()
        ROBOTS[host].refuse_after_s = REFUSES_SERVO_AFTER_S.get(host)
    return ROBOTS[host]


class RTDEReceiveInterface:
    def __init__(self, hostname: str, frequency: float = -1.0, *args, **kwargs) -> None:
        if hostname in UNREACHABLE:
            raise RuntimeError(f"Could not connect to {hostname}: connection timed out")
        self._r = robot(hostname)
        self._connected = True
        OPEN["receive"] += 1

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        if self._connected:
            OPEN["receive"] -= 1
        self._connected = False

    def getTimestamp(self) -> float:
        return time.monotonic() - self._r.t0

    def getActualTCPPose(self) -> list[float]:
        with self._r.lock:
            return list(self._r.pose)

    def getActualQ(self) -> list[float]:
        return list(self._r.q)

    def getActualQd(self) -> list[float]:
        return [0.0] * 6

    def getActualTCPSpeed(self) -> list[float]:
        return [0.0] * 6

    def getActualTCPForce(self) -> list[float]:
        return list(self._r.force)

    def getActualMomentum(self) -> float:
        return self._r.momentum

    def isProtectiveStopped(self) -> bool:
        return self._r.protective

    def isEmergencyStopped(self) -> bool:
        return self._r.emergency

    def getSafetyMode(self) -> int:
        return 3 if self._r.protective else 7 if self._r.emergency else 1

    def getSafetyStatusBits(self) -> int:
        return (1 << 2) if self._r.protective else 1

    def getSpeedScaling(self) -> float:
        return 1.0

    def getRobotMode(self) -> int:
        return 7


class RTDEControlInterface:
    def __init__(self, hostname: str, frequency: float = -1.0, *args, **kwargs) -> None:
        if hostname in UNREACHABLE or hostname in CONTROL_FAILS:
            raise RuntimeError(
                f"ur_rtde: Failed to start control script, before timeout of 5 seconds ({hostname})"
            )
        self._r = robot(hostname)
        self._connected = True
        self._dt = 1.0 / frequency if frequency > 0 else 0.002
        OPEN["control"] += 1

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        if self._connected:
            OPEN["control"] -= 1
        self._connected = False

    def getStepTime(self) -> float:
        return 0.002

    def isProgramRunning(self) -> bool:
        return self._r.script_running

    def servoL(self, pose, speed, acceleration, t, lookahead_time, gain) -> bool:
        assert 0.03 <= lookahead_time <= 0.2 and 100 <= gain <= 2000, "outside ur_rtde's documented ranges"
        r = self._r
        with r.lock:
            if r.protective or r.emergency or not r.script_running or not self._connected:
                return False
            if (
                r.refuse_after_s is not None
                and r.servo_log
                and time.monotonic() - r.servo_log[0][0] > r.refuse_after_s
            ):
                r.refused += 1
                return False
            r.pose = [float(x) for x in pose]
            r.servo_log.append((r.t_period, list(r.pose)))
        return True

    def servoStop(self, a: float = 10.0) -> bool:
        self._r.calls.append("servoStop")
        return True

    def stopScript(self) -> None:
        self._r.calls.append("stopScript")
        self._r.script_running = False

    def reuploadScript(self) -> bool:
        r = self._r
        r.calls.append("reuploadScript")
        if r.protective:
            return False
        if not r.script_running:
            r.script_running = True
        return True

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        return True

    def kickWatchdog(self) -> bool:
        return True

    def triggerProtectiveStop(self) -> bool:
        self._r.protective_stop()
        return True

    def isPoseWithinSafetyLimits(self, pose) -> bool:
        return float(np.linalg.norm(pose[:3])) < 1.3  # the UR10e's reach

    def initPeriod(self) -> datetime.timedelta:
        self._r.t_period = time.monotonic()
        return datetime.timedelta(seconds=time.perf_counter())

    def waitPeriod(self, t_start: datetime.timedelta) -> None:
        left = t_start.total_seconds() + self._dt - time.perf_counter()
        if left > 0:
            time.sleep(left)


class DashboardClient:
    def __init__(self, hostname: str, port: int = 29999, verbose: bool = False) -> None:
        self._r = robot(hostname)
        self._connected = False

    def connect(self, timeout_ms: int = 2000) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def isConnected(self) -> bool:
        return self._connected

    def closeSafetyPopup(self) -> None:
        self._r.calls.append("closeSafetyPopup")

    def unlockProtectiveStop(self) -> None:
        r = self._r
        assert self._connected, "dashboard: not connected"
        r.calls.append("unlockProtectiveStop")
        if r.protective and time.monotonic() - r.t_protective < r.unlock_after_s:
            raise RuntimeError(
                "Unlock protective stop failure: Cannot unlock protective stop until 5s after occurrence. "
                "Always inspect cause of protective stop before unlocking"
            )
        r.protective = False

    def polyscopeVersion(self) -> str:
        return "URSoftware 5.15.0.1234 (Jan 01 2024)"

    def getRobotModel(self) -> str:
        return "UR10"

    def getSerialNumber(self) -> str:
        return "20205500001"

    def safetystatus(self) -> str:
        return "Safetystatus: PROTECTIVE_STOP" if self._r.protective else "Safetystatus: NORMAL"

    def isInRemoteControl(self) -> bool:
        return True
