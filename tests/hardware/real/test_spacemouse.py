"""The SpaceMouse adapter over a pyspacemouse double with the library's documented behaviour, and the keyboard
fallback: the Teleop contract, deadzone and scaling, the base-frame axis convention, a latched report zeroed
once stale, buttons, and the errors when no device is there."""

from __future__ import annotations

import sys
import threading
import time
import types

import numpy as np
import pytest
from conformance import check_teleop

from hardware.contracts import DeviceError
from hardware.real.keyboard import KeyboardTeleop
from hardware.real.spacemouse import SpaceMouseConfig, SpaceMouseTeleop, shape_axes


class _PySpaceMouse:
    """pyspacemouse 2.x as documented: ``open()`` returns a device or raises RuntimeError("No connected or
    supported devices found."); ``read()`` processes pending HID reports, calling ``dof_callback`` for an axis
    report and ``button_callback`` for a button report, and returns the *same* state object, which keeps the
    last report's values (latched) until the next report."""

    __version__ = "2.1.0"
    AxisConvention = types.SimpleNamespace(HID_Z_UP="hid_z_up", LEGACY="legacy")

    def __init__(self, present: bool = True) -> None:
        self.present = present
        self.pending: list[tuple[str, object]] = []
        self.lock = threading.Lock()
        self.state = types.SimpleNamespace(t=-1.0, x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0,
                                           buttons=[0, 0])  # fmt: skip
        self.opened_with: dict = {}
        self.closed = False
        self.read_by: set[str] = set()  # the threads that called read()

    # the module's functions
    def open(self, **kw):
        if not self.present:
            raise RuntimeError("No connected or supported devices found.")
        self.opened_with = kw
        return self

    def open_by_path(self, path, **kw):
        raise FileNotFoundError(f"Device path '{path}' does not exist.")

    # the device's methods
    def read(self):
        self.read_by.add(threading.current_thread().name)
        with self.lock:
            reports, self.pending = self.pending, []
        for kind, value in reports:
            if kind == "axes":
                for name, v in zip(("x", "y", "z", "roll", "pitch", "yaw"), value, strict=True):
                    setattr(self.state, name, v)
                self.state.t = time.perf_counter()
                self.opened_with["dof_callback"](self.state)
            else:
                self.state.buttons = list(value)
                self.state.t = time.perf_counter()
                self.opened_with["button_callback"](self.state, list(value))
        return self.state

    def close(self):
        self.closed = True

    # the test's hand on the puck
    def report(self, kind: str, value) -> None:
        with self.lock:
            self.pending.append((kind, value))


@pytest.fixture
def mouse(monkeypatch):
    lib = _PySpaceMouse()
    monkeypatch.setitem(sys.modules, "pyspacemouse", lib)
    return lib


def _report(mouse: _PySpaceMouse, dev: SpaceMouseTeleop, kind: str, value) -> None:
    """The hand moves the puck: one HID report, returned once the adapter's reader thread has taken it in (it
    counts every report it receives), however long a busy machine takes to schedule that thread."""
    before = dev.reports
    mouse.report(kind, value)
    deadline = time.monotonic() + 10.0
    while dev.reports == before:
        assert time.monotonic() < deadline, f"the reader thread never took in the {kind} report"
        time.sleep(0.001)


def test_conforms_and_reads_off_the_control_thread(mouse) -> None:
    dev = SpaceMouseTeleop(SpaceMouseConfig(deadzone=0.1))
    check_teleop(dev)  # connects, reads, disconnects
    assert mouse.closed and mouse.opened_with["axis_convention"] == "hid_z_up"
    dev.connect()
    try:
        _report(mouse, dev, "axes", (0.55, -2.0, 0.05, 0.0, 0.2, -0.3))
        # the report read by the adapter's own thread, never by the caller's (a control loop never waits on
        # USB), and returned shaped: deadzone 0.1 removed ((|v| - 0.1) / 0.9), -2.0 clipped to full deflection
        assert mouse.read_by == {"spacemouse"}
        np.testing.assert_allclose(dev.get_state().twist, [0.5, -1.0, 0.0, 0.0, 1 / 9, -2 / 9], atol=1e-9)
    finally:
        dev.disconnect()


def test_deadzone_scaling_and_base_frame(mouse) -> None:
    dev = SpaceMouseTeleop(SpaceMouseConfig(deadzone=0.1, yaw_deg=90.0))
    dev.connect()
    try:
        _report(mouse, dev, "axes", (0.55, 0.0, 0.05, 0.0, 0.0, 1.0))
        s = dev.get_state()
        # x: (0.55 - 0.1) / 0.9 = 0.5 in the device frame -> +y in a base turned 90 degrees; z inside the
        # deadzone reads 0; yaw (about z) is unchanged by a turn about z
        np.testing.assert_allclose(s.twist, [0.0, 0.5, 0.0, 0.0, 0.0, 1.0], atol=1e-9)
    finally:
        dev.disconnect()
    np.testing.assert_allclose(shape_axes(np.array([0.1, 0.1001, -1.5, 0, 0, 0]), 0.1, 1.0)[:3],
                               [0.0, 0.0001 / 0.9, -1.0], atol=1e-9)  # fmt: skip


def test_a_latched_report_is_zeroed_once_stale(mouse) -> None:
    now = [100.0]  # the adapter's clock, moved by the test: how stale a report is does not depend on the load
    dev = SpaceMouseTeleop(SpaceMouseConfig(deadzone=0.0, stale_timeout_s=0.1), clock=lambda: now[0])
    dev.connect()
    try:
        _report(mouse, dev, "axes", (0.8, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert dev.get_state().twist[0] == pytest.approx(0.8)
        now[0] += 0.09
        assert dev.get_state().twist[0] == pytest.approx(0.8)  # within stale_timeout_s of the report
        # the "released" report was lost: pyspacemouse keeps returning 0.8, the adapter must not
        now[0] += 0.02
        assert mouse.read().x == 0.8
        np.testing.assert_array_equal(dev.get_state().twist, np.zeros(6))
        # a button report is not an axis report: it does not revive the latched deflection
        _report(mouse, dev, "buttons", (1, 0))
        s = dev.get_state()
        assert s.buttons == (True, False) and not s.twist.any()
        _report(mouse, dev, "axes", (0.0, 0.4, 0.0, 0.0, 0.0, 0.0))
        assert dev.get_state().twist[1] == pytest.approx(0.4)
    finally:
        dev.disconnect()


def test_no_device_is_a_device_error(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "pyspacemouse", _PySpaceMouse(present=False))
    with pytest.raises(DeviceError, match="no SpaceMouse found"):
        SpaceMouseTeleop().connect()
    monkeypatch.setitem(sys.modules, "pyspacemouse", _PySpaceMouse())
    with pytest.raises(DeviceError, match="udev rule"):
        SpaceMouseTeleop(SpaceMouseConfig(path="/dev/hidraw9")).connect()
    with pytest.raises(ValueError, match="deadzone"):
        SpaceMouseConfig(deadzone=1.0)


def test_keyboard_fallback_moves_only_while_keys_repeat() -> None:
    now = [0.0]
    typed: list[str] = []

    def keys() -> str:
        out = "".join(typed)
        typed.clear()
        return out

    kb = KeyboardTeleop(keys, hold_s=0.12, level=0.5, clock=lambda: now[0])
    typed.append("w")
    state = check_teleop(kb)
    kb.connect()
    typed.append("wj ")
    s = kb.get_state()
    np.testing.assert_allclose(s.twist, [0.5, 0, 0, 0, 0, 0.5])
    assert s.buttons == (True, False, False)
    now[0] = 0.1  # still inside hold_s after the last repeat
    assert kb.get_state().twist[0] == 0.5
    now[0] = 0.2  # no repeat came: the key was let go
    assert not kb.get_state().twist.any()
    assert state.twist.shape == (6,)
