"""The keyboard as a teleoperator (the fallback when no SpaceMouse is plugged in), behind
:class:`hardware.contracts.Teleop`.

A terminal reports key presses and their auto-repeats, never releases, so a key moves the arm for ``hold_s``
after its last press or repeat: letting go stops the arm within ``hold_s`` (0.12 s by default, under the
terminal's ~30 Hz repeat once it starts; the first repeat comes after ~0.3-0.5 s, so a held key stutters once).
Keys, in the robot base frame: w/s +x/-x, a/d +y/-y, r/f +z/-z; u/o, i/k, j/l rotate about x, y, z.
Buttons (like the SpaceMouse's): space = 0 (episode done), backspace or x = 1 (discard), q = 2 (quit).
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from hardware.contracts import Device, DeviceError, TeleopState

AXIS_KEYS: dict[str, tuple[int, float]] = {
    "w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "r": (2, 1.0), "f": (2, -1.0),
    "u": (3, 1.0), "o": (3, -1.0), "i": (4, 1.0), "k": (4, -1.0), "j": (5, 1.0), "l": (5, -1.0),
}  # fmt: skip
BUTTON_KEYS: dict[str, int] = {" ": 0, "\x7f": 1, "\b": 1, "x": 1, "q": 2}
N_BUTTONS = 3


class KeyboardTeleop(Device):
    """``keys`` is the key source: a callable returning the characters typed since its last call (default: the
    terminal, in cbreak mode while connected)."""

    kind = "teleop"

    def __init__(
        self,
        keys: Callable[[], str] | None = None,
        *,
        hold_s: float = 0.12,
        level: float = 0.6,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (0.0 < hold_s <= 1.0):
            raise ValueError(f"hold_s: expected (0, 1], got {hold_s}")
        if not (0.0 < level <= 1.0):
            raise ValueError(f"level: expected (0, 1], got {level}")
        self._keys_given = keys
        self._keys: Callable[[], str] | None = None
        self._terminal: TerminalKeys | None = None
        self.hold_s, self.level, self.clock = hold_s, level, clock
        self._last_seen: dict[str, float] = {}

    @property
    def is_connected(self) -> bool:
        return self._keys is not None

    def _open(self) -> None:
        if self._keys_given is None:
            terminal = TerminalKeys()
            try:
                terminal.open()
            except BaseException:
                terminal.close()  # a terminal half set up is restored, not left for a disconnect
                raise
            self._terminal, self._keys = terminal, terminal.read
        else:
            self._keys = self._keys_given
        self._last_seen.clear()

    def _close(self) -> None:
        try:
            if self._terminal is not None:
                self._terminal.close()
        finally:
            self._terminal = None
            self._keys = None

    def get_state(self) -> TeleopState:
        self._require_connected()
        now = self.clock()
        for ch in self._keys():
            self._last_seen[ch.lower() if ch.isalpha() else ch] = now
        held = {k for k, t in self._last_seen.items() if now - t <= self.hold_s}
        twist = np.zeros(6)
        for k in held:
            if k in AXIS_KEYS:
                axis, sign = AXIS_KEYS[k]
                twist[axis] += sign * self.level
        buttons = [False] * N_BUTTONS
        for k in held:
            if k in BUTTON_KEYS:
                buttons[BUTTON_KEYS[k]] = True
        return TeleopState(timestamp_s=now, twist=np.clip(twist, -1.0, 1.0), buttons=tuple(buttons))


class TerminalKeys:
    """Characters typed at the controlling terminal, without waiting for Enter (cbreak), restored on close."""

    def __init__(self) -> None:
        self._fd: int | None = None
        self._saved = None
        self._lock = threading.Lock()

    def open(self) -> None:
        import termios
        import tty

        if not sys.stdin.isatty():
            raise DeviceError("teleop: keyboard teleoperation needs an interactive terminal")
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)

    def read(self) -> str:
        if self._fd is None:
            return ""
        out = []
        with self._lock:
            while select.select([self._fd], [], [], 0.0)[0]:
                ch = os.read(self._fd, 1)
                if not ch:
                    break
                out.append(ch.decode(errors="ignore"))
        return "".join(out)

    def close(self) -> None:
        import termios

        if self._fd is not None and self._saved is not None:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
        self._fd = self._saved = None
