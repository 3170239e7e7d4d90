"""The keyboard teleoperator fed by a program's own key events instead of the terminal: where the terminal's
keys belong to someone else (the Textual app reads them), its key handler hands each typed character to a
:class:`KeyFeed`, and :class:`hardware.real.keyboard.KeyboardTeleop` reads them from there, with the same keys,
hold time and levels as at the bare terminal."""

from __future__ import annotations

import threading

from hardware.real.keyboard import AXIS_KEYS, KeyboardTeleop

MOTION_KEYS = frozenset(AXIS_KEYS)  # w/s a/d r/f: x y z; u/o i/k j/l: rotation about x y z (base frame)


class KeyFeed:
    """Characters typed on one thread (the UI's), read on another (the recording loop's) by the teleop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._typed: list[str] = []

    def press(self, character: str) -> None:
        with self._lock:
            self._typed.append(character)

    def read(self) -> str:
        """The characters typed since the last read (KeyboardTeleop's key source)."""
        with self._lock:
            out, self._typed = "".join(self._typed), []
        return out


def key_fed_keyboard(feed: KeyFeed, *, hold_s: float = 0.12, level: float = 0.6) -> KeyboardTeleop:
    """A :class:`hardware.contracts.Teleop` whose keys come from ``feed``."""
    return KeyboardTeleop(keys=feed.read, hold_s=hold_s, level=level)
