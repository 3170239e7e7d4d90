"""The 3Dconnexion SpaceMouse over ``pyspacemouse`` behind :class:`hardware.contracts.Teleop`.

A reader thread polls the device (non-blocking HID reads, at the device's own report rate) so no control loop
ever waits on USB; ``get_state()`` returns its latest sample. pyspacemouse keeps the *last* report's values in
its state object until a new one arrives: a lost "released" report would leave the puck deflected forever. The
reader therefore stamps every axis report (``dof_callback``) with its arrival time, and ``get_state()`` zeroes the
twist once the newest axis report is older than ``stale_timeout_s`` (the device reports continuously while it
is deflected), so a latched value can never keep the robot moving. Buttons keep their last reported state; a
recorder acts on their presses (edges), so a lost release repeats nothing.

Axes: pyspacemouse's ``HID_Z_UP`` convention (x right, y away from the operator, z up; rotations about those
axes, right-handed), deadzone removed without a step at its edge, scaled by ``sensitivity``, clipped to [-1, 1]
and turned about z by ``yaw_deg`` into the robot base frame: the twist this returns is in the **base frame**.
"""

from __future__ import annotations

import importlib
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from hardware.contracts import Device, DeviceError, TeleopState

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass(frozen=True, kw_only=True)
class SpaceMouseConfig:
    path: str | None = None  # /dev/hidrawN; None: the first SpaceMouse found
    deadzone: float = 0.08  # axis values below this read as zero (the puck never rests exactly at 0)
    sensitivity: float = 1.0
    yaw_deg: float = 0.0  # device frame -> robot base frame, about z
    stale_timeout_s: float = 0.15
    poll_interval_s: float = 0.002

    def __post_init__(self) -> None:
        if not (0.0 <= self.deadzone < 1.0):
            raise ValueError(f"deadzone: expected [0, 1), got {self.deadzone}")
        if not (0.0 < self.sensitivity <= 10.0):
            raise ValueError(f"sensitivity: expected (0, 10], got {self.sensitivity}")
        if not (-180.0 <= self.yaw_deg <= 180.0):
            raise ValueError(f"yaw_deg: expected -180..180, got {self.yaw_deg}")
        if not (0.0 < self.stale_timeout_s <= 2.0):
            raise ValueError(f"stale_timeout_s: expected (0, 2], got {self.stale_timeout_s}")
        if not (0.0 < self.poll_interval_s <= 0.05):
            raise ValueError(f"poll_interval_s: expected (0, 0.05], got {self.poll_interval_s}")


def shape_axes(raw: np.ndarray, deadzone: float, sensitivity: float) -> np.ndarray:
    """(6,) raw axis values -> deadzone removed (rescaled so the output starts at 0 at the zone's edge),
    times ``sensitivity``, clipped to [-1, 1]."""
    raw = np.clip(np.asarray(raw, dtype=np.float64), -1.0, 1.0)
    mag = np.clip((np.abs(raw) - deadzone) / (1.0 - deadzone), 0.0, None)
    return np.clip(np.sign(raw) * mag * sensitivity, -1.0, 1.0)


def yaw_matrix(yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class SpaceMouseTeleop(Device):
    kind = "teleop"

    def __init__(self, config: SpaceMouseConfig | None = None, clock=time.monotonic) -> None:
        self.config = config or SpaceMouseConfig()
        self.clock = clock
        self._device = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._lock = threading.Lock()
        self._axes = np.zeros(6)
        self._buttons: tuple[bool, ...] = ()
        self._t_axes: float | None = None  # arrival of the newest axis report
        self._t_report: float | None = None
        self._error: str | None = None
        self._R = yaw_matrix(self.config.yaw_deg)
        self.reports = 0
        self.info: dict[str, str] = {}

    @property
    def is_connected(self) -> bool:
        return self._device is not None

    def _open(self) -> None:
        try:
            lib = importlib.import_module("pyspacemouse")
        except ImportError as exc:  # pragma: no cover - depends on the rig
            raise DeviceError("teleop: pyspacemouse is not installed") from exc
        kw = dict(
            dof_callback=self._on_axes,
            button_callback=self._on_buttons,
            axis_convention=lib.AxisConvention.HID_Z_UP,
        )
        try:
            device = lib.open_by_path(self.config.path, **kw) if self.config.path else lib.open(**kw)
        except (RuntimeError, ValueError, OSError) as exc:  # pyspacemouse: not found, unsupported, no access
            where = self.config.path or "any USB port"
            raise DeviceError(
                f"teleop: no SpaceMouse found at {where} ({exc}); see the README for the hidraw udev rule"
            ) from exc
        if device is None:  # pyspacemouse 1.x returned None instead of raising
            raise DeviceError("teleop: no SpaceMouse found")
        self._device = device
        self.info = {"name": str(getattr(device, "name", "SpaceMouse")), "version": str(lib.__version__)}
        with self._lock:
            self._t_axes = self._t_report = None
            self._axes[:] = 0.0
            self._error = None
        self._running = True
        self._thread = threading.Thread(target=self._read_loop, name="spacemouse", daemon=True)
        self._thread.start()

    def _close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(1.0)
        try:
            self._device.close()
        finally:
            self._device = None
            self._thread = None

    # -- the reader thread (pyspacemouse calls the callbacks from inside read())
    def _read_loop(self) -> None:
        while self._running:
            try:
                self._device.read()
            except Exception as exc:  # unplugged (easyhid raises): the twist goes stale and reads zero
                with self._lock:
                    self._error = f"{type(exc).__name__}: {exc}"
                return
            time.sleep(self.config.poll_interval_s)

    def _on_axes(self, state) -> None:
        now = self.clock()
        with self._lock:
            self._axes[:] = [float(getattr(state, a)) for a in AXES]
            self._t_axes = self._t_report = now
            self.reports += 1

    def _on_buttons(self, state, buttons) -> None:
        now = self.clock()
        with self._lock:
            self._buttons = tuple(bool(b) for b in buttons)
            self._t_report = now
            self.reports += 1

    # -- the contract
    def get_state(self) -> TeleopState:
        self._require_connected()
        now = self.clock()
        with self._lock:
            raw, buttons, t_axes, error = self._axes.copy(), self._buttons, self._t_axes, self._error
        if error is not None:
            raise DeviceError(f"teleop: the SpaceMouse stopped reporting ({error})")
        if t_axes is None or now - t_axes > self.config.stale_timeout_s:
            twist = np.zeros(6)  # no fresh axis report: a latched value must not keep the robot moving
        else:
            dev = shape_axes(raw, self.config.deadzone, self.config.sensitivity)
            twist = np.concatenate([self._R @ dev[:3], self._R @ dev[3:]])
            twist = np.clip(twist, -1.0, 1.0)
        return TeleopState(timestamp_s=now, twist=twist, buttons=buttons)

    def report_age_s(self) -> float | None:
        with self._lock:
            return None if self._t_report is None else self.clock() - self._t_report
