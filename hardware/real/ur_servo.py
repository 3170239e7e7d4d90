"""The UR10e's servo loop: the one owner of the RTDE connection, streaming ``servoL`` at the controller's rate.

Why a process (the default) and not a thread: the loop must call ``servoL`` every 2 ms (e-Series, 500 Hz).
In the runner's process the GIL is shared with the 60 Hz control loop, the recorder and the event faces; a
Python thread there sees its 2 ms period stretched whenever another thread holds the GIL for a few ms (numpy
glue, the recorder's flush), and a late ``servoL`` is a jerk at the robot. A process has its own interpreter;
the parent sends timestamped targets through a queue and reads the state from shared memory (diffusion_policy's
RTDEInterpolationController does the same). ``isolation="thread"`` runs the very same loop in a thread, for
tests over a fake ur_rtde that lives in the test's process.

What one tick does (:meth:`ServoLoop.tick`): take new commands -> read the robot's state -> move the setpoint
along the segment toward the newest target, capped at the speed limits over the tick's real period -> check
``servoL``'s result (False: a safety event; nothing more is sent until a recovery) -> kick the controller's
watchdog -> publish the state. The loop holds the arm (``servoStop``) when no target came for
``command_timeout_s``; ``servoStop`` and ``stopScript`` run on every way out (:func:`servo_main`'s finally).

Protective-stop recovery as ur_rtde documents it: wait until 5 s have passed since the stop (the controller
refuses an earlier unlock), ``closeSafetyPopup`` and ``unlockProtectiveStop`` through the dashboard server,
then ``reuploadScript`` (the control script died with the stop; without it every ``servoL`` returns False).
It runs as a state machine inside the tick, so the state keeps being published and the watchdog kicked.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hardware.real.motion_limits import step_toward

# ---------------------------------------------------------------------------------------------- shared state
# One float64 vector, written by the loop each tick under a lock and read by the parent.
FIELDS = (
    ("seq", 1),
    ("t_mono", 1),  # time.monotonic() of the sample (CLOCK_MONOTONIC: the same clock in every process)
    ("t_controller", 1),  # the controller's own clock (getTimestamp)
    ("pose", 6),  # getActualTCPPose: x, y, z, rx, ry, rz (rotation vector)
    ("q", 6),
    ("qd", 6),
    ("tcp_speed", 6),
    ("tcp_force", 6),
    ("momentum", 1),
    ("protective", 1),
    ("emergency", 1),
    ("safety_mode", 1),
    ("fault", 1),  # FAULTS index; 0 = none
    ("servoing", 1),
    ("ticks", 1),
    ("late_ticks", 1),
    ("servo_failures", 1),
    ("watchdog_holds", 1),
    ("period_max_ms", 1),
    ("rate_hz", 1),  # measured over the last second
    ("recovering", 1),
)
OFFSETS: dict[str, slice] = {}
_n = 0
for _name, _size in FIELDS:
    OFFSETS[_name] = slice(_n, _n + _size)
    _n += _size
STATE_SIZE = _n

FAULTS = (
    "",
    "servoL returned False (the controller refused the target: protective stop, or the control script stopped)",
    "servoL returned False: the control script is not running on the controller",
    "lost the RTDE connection",
    "kickWatchdog returned False",
)
FAULT_SERVO_REFUSED, FAULT_SCRIPT, FAULT_CONNECTION, FAULT_WATCHDOG = 1, 2, 3, 4


@dataclass(frozen=True, kw_only=True)
class ServoSettings:
    """Everything the loop needs, picklable (it crosses into the servo process)."""

    host: str
    rate_hz: float = 500.0
    lookahead_s: float = 0.1
    gain: float = 300.0
    max_tcp_speed_mps: float = 0.25
    max_tcp_angular_speed_rad_s: float = 1.0
    command_timeout_s: float = 0.25
    watchdog_min_hz: float = 20.0  # the controller stops the script when not kicked this often
    servo_stop_decel_mps2: float = 2.0
    unlock_wait_s: float = 5.0  # UR: a protective stop cannot be unlocked sooner
    unlock_confirm_timeout_s: float = 3.0
    # Where ur_rtde's three modules come from; tests name fakes that reproduce their documented behaviour.
    modules: tuple[str, str, str] = ("rtde_control", "rtde_receive", "dashboard_client")


def _pose_vec_to_T(v: Any) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(v[3:6]).as_matrix()
    T[:3, 3] = v[:3]
    return T


def _T_to_pose_vec(T: np.ndarray) -> list[float]:
    return [*map(float, T[:3, 3]), *map(float, Rotation.from_matrix(T[:3, :3]).as_rotvec())]


class SharedState:
    """The published state: an ``mp.Array`` across processes, a plain buffer with a lock across threads."""

    def __init__(self, array=None) -> None:
        if array is None:
            self._lock = threading.Lock()
            self._buf = np.zeros(STATE_SIZE)
            self._array = None
        else:
            self._array = array
            self._lock = array.get_lock()
            self._buf = np.frombuffer(array.get_obj(), dtype=np.float64)

    def write(self, values: np.ndarray) -> None:
        with self._lock:
            self._buf[:] = values

    def read(self) -> np.ndarray:
        with self._lock:
            return self._buf.copy()


# ---------------------------------------------------------------------------------------------- the loop
class ServoLoop:
    """One RTDE connection's servo loop. ``tick(now)`` is one period; ``run()`` paces it with the controller's
    ``initPeriod``/``waitPeriod`` until a close command (or the parent's death)."""

    def __init__(self, settings: ServoSettings, ctrl, recv, dashboard_module, commands, replies, shared):
        self.s = settings
        self.ctrl, self.recv, self.dash_mod = ctrl, recv, dashboard_module
        self.commands, self.replies, self.shared = commands, replies, shared
        self.period_s = 1.0 / settings.rate_hz
        self.values = np.zeros(STATE_SIZE)
        self.setpoint: np.ndarray | None = None  # the pose last streamed (None: not servoing)
        self.seg_from: np.ndarray | None = None
        self.seg_to: np.ndarray | None = None
        self.seg_t0 = self.seg_t1 = 0.0
        self.t_last_command = -np.inf
        self.t_prev_tick: float | None = None
        self.fault = 0
        self.t_pstop_seen: float | None = None
        self.recovery: dict[str, Any] | None = None
        self.closing = False
        self.counts = dict(ticks=0, late=0, failures=0, holds=0)
        self.period_max_s = 0.0
        self._rate_window: list[float] = []

    # -- one period
    def tick(self, now: float) -> None:
        dt = self.period_s if self.t_prev_tick is None else now - self.t_prev_tick
        self.t_prev_tick = now
        self._note_period(now, dt)
        self._take_commands(now)
        self._read_state(now)
        if self.recovery is not None:
            self._recover_step(now)
        elif self.values[OFFSETS["protective"]][0] or self.values[OFFSETS["emergency"]][0]:
            if self.t_pstop_seen is None:
                self.t_pstop_seen = now
            self._drop_setpoint()  # the controller holds the arm; nothing is sent until a recovery
        elif self.setpoint is not None and self.fault == 0:
            if now - self.t_last_command > self.s.command_timeout_s:
                self._hold()  # the parent stopped sending: a stale target must not keep the arm servoing
            else:
                self._servo(now, dt)
        if not self.ctrl.kickWatchdog() and self.fault == 0:
            self.fault = FAULT_WATCHDOG
            self._drop_setpoint(stop=True)
        self._publish(now)

    def _note_period(self, now: float, dt: float) -> None:
        self.counts["ticks"] += 1
        if self.counts["ticks"] > 1:
            self.period_max_s = max(self.period_max_s, dt)
            if dt > 1.5 * self.period_s:
                self.counts["late"] += 1
        self._rate_window.append(now)
        while self._rate_window and now - self._rate_window[0] > 1.0:
            self._rate_window.pop(0)

    def _take_commands(self, now: float) -> None:
        while True:
            try:
                cmd = self.commands.get_nowait()
            except queue.Empty:
                return
            kind = cmd[0]
            if kind == "target":
                self._new_target(now, np.asarray(cmd[1], dtype=np.float64).reshape(4, 4), float(cmd[2]))
            elif kind == "stop":
                self._drop_setpoint(stop=True)
                self.t_last_command = -np.inf
                self._after_publish = ("stopped", None)
            elif kind == "recover":
                self._start_recovery(now)
            elif kind == "close":
                self.closing = True
            elif kind == "ping":
                self._after_publish = ("pong", None)

    _after_publish: tuple[str, Any] | None = None

    def _new_target(self, now: float, T: np.ndarray, duration_s: float) -> None:
        if self.fault or self.recovery is not None or self.t_pstop_seen is not None:
            return  # refused: the parent sees the fault in the state and reports the held pose
        if self.setpoint is None:  # (re)start streaming from where the arm is
            self.setpoint = _pose_vec_to_T(self.values[OFFSETS["pose"]])
        self.seg_from, self.seg_to = self.setpoint.copy(), T
        self.seg_t0, self.seg_t1 = now, now + max(duration_s, self.period_s)
        self.t_last_command = now

    def _servo(self, now: float, dt: float) -> None:
        assert self.setpoint is not None and self.seg_from is not None and self.seg_to is not None
        a = float(np.clip((now - self.seg_t0) / (self.seg_t1 - self.seg_t0), 0.0, 1.0))
        rots = Rotation.from_matrix(np.stack([self.seg_from[:3, :3], self.seg_to[:3, :3]]))
        desired = np.eye(4)
        desired[:3, :3] = Slerp([0.0, 1.0], rots)([a]).as_matrix()[0]
        desired[:3, 3] = (1 - a) * self.seg_from[:3, 3] + a * self.seg_to[:3, 3]
        # The cap again, per tick at the tick's real period (a late tick catches up at most 2.5 periods'
        # worth; the allowance never exceeds the real time): whatever the parent sends, the streamed setpoint never
        # moves faster than the limits.
        allow = min(max(dt, 0.0), 2.5 * self.period_s)
        self.setpoint = step_toward(
            self.setpoint,
            desired,
            max_distance_m=self.s.max_tcp_speed_mps * allow,
            max_angle_rad=self.s.max_tcp_angular_speed_rad_s * allow,
        )
        ok = self.ctrl.servoL(
            _T_to_pose_vec(self.setpoint), 0.0, 0.0, self.period_s, self.s.lookahead_s, self.s.gain
        )
        if not ok:  # a safety event, not a crash: report it and send nothing more until a recovery
            self.counts["failures"] += 1
            self.fault = FAULT_SERVO_REFUSED if self.ctrl.isProgramRunning() else FAULT_SCRIPT
            self._drop_setpoint(stop=False)

    def _hold(self) -> None:
        self.counts["holds"] += 1
        self._drop_setpoint(stop=True)

    def _drop_setpoint(self, stop: bool = False) -> None:
        if stop and self.setpoint is not None:
            self.ctrl.servoStop(self.s.servo_stop_decel_mps2)
        self.setpoint = self.seg_from = self.seg_to = None

    def _read_state(self, now: float) -> None:
        r, v = self.recv, self.values
        if not r.isConnected():  # the sample's time stops advancing: the parent's reader sees it go stale
            if self.fault == 0:
                self.fault = FAULT_CONNECTION
            self._drop_setpoint(stop=False)
            return
        v[OFFSETS["t_mono"]] = now
        v[OFFSETS["t_controller"]] = r.getTimestamp()
        v[OFFSETS["pose"]] = r.getActualTCPPose()
        v[OFFSETS["q"]] = r.getActualQ()
        v[OFFSETS["qd"]] = r.getActualQd()
        v[OFFSETS["tcp_speed"]] = r.getActualTCPSpeed()
        v[OFFSETS["tcp_force"]] = r.getActualTCPForce()
        v[OFFSETS["momentum"]] = r.getActualMomentum()
        v[OFFSETS["protective"]] = bool(r.isProtectiveStopped())
        v[OFFSETS["emergency"]] = bool(r.isEmergencyStopped())
        v[OFFSETS["safety_mode"]] = r.getSafetyMode()

    def _publish(self, now: float) -> None:
        v, c = self.values, self.counts
        v[OFFSETS["seq"]] += 1
        v[OFFSETS["fault"]] = self.fault
        v[OFFSETS["servoing"]] = self.setpoint is not None
        v[OFFSETS["ticks"]] = c["ticks"]
        v[OFFSETS["late_ticks"]] = c["late"]
        v[OFFSETS["servo_failures"]] = c["failures"]
        v[OFFSETS["watchdog_holds"]] = c["holds"]
        v[OFFSETS["period_max_ms"]] = 1e3 * self.period_max_s
        w = self._rate_window
        v[OFFSETS["rate_hz"]] = (len(w) - 1) / (w[-1] - w[0]) if len(w) > 1 and w[-1] > w[0] else 0.0
        v[OFFSETS["recovering"]] = self.recovery is not None
        self.shared.write(v)
        if self._after_publish is not None:  # acknowledged after the state that shows it is published
            self.replies.put(self._after_publish)
            self._after_publish = None

    # -- protective-stop recovery (ur_rtde's documented sequence), one step per tick
    def _start_recovery(self, now: float) -> None:
        v = self.values
        if v[OFFSETS["emergency"]][0]:
            self.replies.put(("recover_failed", "an emergency stop is released at the robot, not from here"))
            return
        if not v[OFFSETS["protective"]][0] and self.fault == 0 and self.t_pstop_seen is None:
            self.replies.put(("recovered", "nothing to clear"))
            return
        first = "wait" if v[OFFSETS["protective"]][0] else "reupload"
        self.recovery = {"phase": first, "t": now}
        if self.t_pstop_seen is None and first == "wait":
            self.t_pstop_seen = now

    def _recover_step(self, now: float) -> None:
        rec = self.recovery
        assert rec is not None
        phase = rec["phase"]
        if phase == "wait":
            if now - (self.t_pstop_seen or now) >= self.s.unlock_wait_s:
                rec["phase"] = "unlock"
        elif phase == "unlock":
            try:
                dash = self.dash_mod.DashboardClient(self.s.host)
                dash.connect()
                try:
                    dash.closeSafetyPopup()
                    dash.unlockProtectiveStop()
                finally:
                    dash.disconnect()
            except Exception as exc:  # the dashboard server refused or is unreachable
                self._recovery_done(False, f"the dashboard server refused the unlock: {exc}")
                return
            rec.update(phase="confirm_unlocked", t=now)
        elif phase == "confirm_unlocked":
            if not self.values[OFFSETS["protective"]][0]:
                rec.update(phase="reupload", t=now)
            elif now - rec["t"] > self.s.unlock_confirm_timeout_s:
                self._recovery_done(False, "the controller still reports a protective stop after the unlock")
        elif phase == "reupload":
            if not self.ctrl.reuploadScript():
                self._recovery_done(
                    False, "reuploadScript returned False (the control script did not restart)"
                )
                return
            self.ctrl.setWatchdog(self.s.watchdog_min_hz)
            self._recovery_done(True, "protective stop unlocked and the control script re-uploaded")

    def _recovery_done(self, ok: bool, message: str) -> None:
        self.recovery = None
        if ok:
            self.fault = 0
            self.t_pstop_seen = None
        self.replies.put(("recovered" if ok else "recover_failed", message))

    # -- pacing
    def run(self, parent_pid: int | None = None) -> None:
        n = 0
        while not self.closing:
            t_start = self.ctrl.initPeriod()
            self.tick(time.monotonic())
            n += 1
            if parent_pid is not None and n % 250 == 0 and os.getppid() != parent_pid:
                break  # the parent died: stop (the finally of servo_main stops the arm)
            self.ctrl.waitPeriod(t_start)


def servo_main(settings: ServoSettings, commands, replies, shared, parent_pid: int | None) -> None:
    """The servo process's (or thread's) body. Replies ``("ready", info)`` or ``("error", message)`` first.
    ``shared``: an ``mp.Array`` of STATE_SIZE doubles (process) or a :class:`SharedState` (thread)."""
    if parent_pid is not None:  # Ctrl-C reaches the whole process group; the parent decides when to stop
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    ctrl = recv = None
    try:
        ctrl_mod, recv_mod, dash_mod = (importlib.import_module(m) for m in settings.modules)
        # The receive interface first, then control; if control's constructor raises, the finally closes
        # receive (no leaked connection or thread).
        recv = recv_mod.RTDEReceiveInterface(settings.host, settings.rate_hz)
        ctrl = ctrl_mod.RTDEControlInterface(settings.host, settings.rate_hz)
        if not ctrl.isConnected() or not recv.isConnected():
            raise ConnectionError(f"RTDE to {settings.host} did not connect")
        if not ctrl.setWatchdog(settings.watchdog_min_hz):
            raise ConnectionError("setWatchdog returned False")
        if not isinstance(shared, SharedState):
            shared = SharedState(shared)
        loop = ServoLoop(settings, ctrl, recv, dash_mod, commands, replies, shared)
        loop.tick(time.monotonic())  # one state published before "ready"
        replies.put(("ready", {"step_time_s": float(ctrl.getStepTime())}))
        loop.run(parent_pid)
    except BaseException as exc:
        replies.put(("error", f"{type(exc).__name__}: {exc}"))
        if not isinstance(exc, Exception):
            raise
    finally:
        if ctrl is not None:
            for call in (
                lambda: ctrl.servoStop(settings.servo_stop_decel_mps2),
                ctrl.stopScript,
                ctrl.disconnect,
            ):
                with contextlib.suppress(Exception):  # keep going: every step of the way out is tried
                    call()
        if recv is not None:
            with contextlib.suppress(Exception):
                recv.disconnect()
        replies.put(("closed", None))


def settings_from(config: Any) -> ServoSettings:
    """The loop's settings from an adapter config that has the same field names."""
    names = {f.name for f in dataclasses.fields(ServoSettings)}
    return ServoSettings(**{k: v for k, v in dataclasses.asdict(config).items() if k in names})
