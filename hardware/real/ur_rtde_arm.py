"""The UR10e over RTDE (the ``ur_rtde`` package) behind :class:`hardware.contracts.RobotArm`.

Frames: ``T_base_tcp`` is in the UR controller's base frame with the controller's configured TCP (set the TCP
on the teach pendant to the garment opening's centre, as the simulator's tool is). The RTDE connection belongs
to one servo process (:mod:`hardware.real.ur_servo`) that streams ``servoL`` at the controller's rate and
interpolates the targets sent here; this object is the parent's side: it caps each target at the speed limits
over the *real* time since the previous call (:class:`hardware.real.motion_limits.TargetLimiter`), hands it over
with that period, and reads the state the servo process publishes. The controller's own safety limits (force,
momentum, tool speed; see ``safety_report``) apply below all of this.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from hardware.contracts import Device, DeviceError, RobotState, check_pose
from hardware.real.motion_limits import SpeedCaps, TargetLimiter
from hardware.real.ur_servo import (
    FAULTS,
    OFFSETS,
    STATE_SIZE,
    ServoSettings,
    SharedState,
    _pose_vec_to_T,
    _T_to_pose_vec,
    servo_main,
)

SAFETY_MODES = {  # RTDE safety_mode
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined",
    12: "automatic mode safeguard stop",
    13: "system three-position enabling stop",
}


@dataclass(frozen=True, kw_only=True)
class URRtdeConfig:
    host: str
    servo_rate_hz: float = 500.0  # e-Series controllers: 500 Hz
    max_tcp_speed_mps: float = 0.25
    max_tcp_angular_speed_rad_s: float = 1.0
    servo_lookahead_s: float = 0.1
    servo_gain: float = 300.0
    command_timeout_s: float = 0.25
    max_call_gap_s: float = 0.1  # a call after a longer pause moves at most this much time's worth
    state_timeout_s: float = 0.25  # get_state raises when the servo process published nothing for this long
    connect_timeout_s: float = 15.0
    isolation: Literal["process", "thread"] = "process"
    unlock_wait_s: float = 5.0
    modules: tuple[str, str, str] = ("rtde_control", "rtde_receive", "dashboard_client")

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("host: expected the robot's address, got an empty string")
        if not (100.0 <= self.servo_rate_hz <= 500.0):
            raise ValueError(f"servo_rate_hz: expected 100..500, got {self.servo_rate_hz}")
        if not (0 < self.max_tcp_speed_mps <= 1.0):
            raise ValueError(f"max_tcp_speed_mps: expected (0, 1], got {self.max_tcp_speed_mps}")
        if not (0 < self.max_tcp_angular_speed_rad_s <= 3.2):
            raise ValueError(
                f"max_tcp_angular_speed_rad_s: expected (0, 3.2], got {self.max_tcp_angular_speed_rad_s}"
            )
        if not (0.03 <= self.servo_lookahead_s <= 0.2):
            raise ValueError(f"servo_lookahead_s: ur_rtde accepts 0.03..0.2, got {self.servo_lookahead_s}")
        if not (100 <= self.servo_gain <= 2000):
            raise ValueError(f"servo_gain: ur_rtde accepts 100..2000, got {self.servo_gain}")
        for name in ("command_timeout_s", "max_call_gap_s", "state_timeout_s", "connect_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.unlock_wait_s < 0:
            raise ValueError(f"unlock_wait_s: expected >= 0, got {self.unlock_wait_s}")
        if self.isolation not in ("process", "thread"):
            raise ValueError(f"isolation: expected 'process' or 'thread', got {self.isolation!r}")

    def servo_settings(self) -> ServoSettings:
        return ServoSettings(
            host=self.host,
            rate_hz=self.servo_rate_hz,
            lookahead_s=self.servo_lookahead_s,
            gain=self.servo_gain,
            max_tcp_speed_mps=self.max_tcp_speed_mps,
            max_tcp_angular_speed_rad_s=self.max_tcp_angular_speed_rad_s,
            command_timeout_s=self.command_timeout_s,
            unlock_wait_s=self.unlock_wait_s,
            modules=self.modules,
        )


def pose_vector_to_matrix(v) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (rotation vector) -> 4x4."""
    v = np.asarray(v, dtype=float)
    if v.shape != (6,):
        raise ValueError(f"pose vector: expected (6,), got {v.shape}")
    return _pose_vec_to_T(v)


def matrix_to_pose_vector(T: np.ndarray) -> list[float]:
    return _T_to_pose_vec(check_pose(T))


class URRtdeArm(Device):
    """``connect()`` starts the servo process and waits for its first published state; a constructor of
    ur_rtde that raises there is reported as a DeviceError, with nothing left open."""

    kind = "robot"

    def __init__(self, config: URRtdeConfig) -> None:
        self.config = config
        self._worker: Any = None
        self._commands: Any = None
        self._replies: Any = None
        self._shared: SharedState | None = None
        self._limiter = TargetLimiter(
            SpeedCaps(
                max_tcp_speed_mps=config.max_tcp_speed_mps,
                max_tcp_angular_speed_rad_s=config.max_tcp_angular_speed_rad_s,
                max_gap_s=config.max_call_gap_s,
            )
        )
        self.info: dict[str, Any] = {}
        self._finalizer: Any = None
        self._was_stopped = False

    # -- lifecycle
    @property
    def is_connected(self) -> bool:
        return self._worker is not None

    def _open(self) -> None:
        settings = self.config.servo_settings()
        if self.config.isolation == "process":
            ctx = mp.get_context("spawn")  # a fresh interpreter: no forked torch/pybullet state
            array = ctx.Array("d", STATE_SIZE, lock=True)
            commands, replies = ctx.Queue(), ctx.Queue()
            worker = ctx.Process(
                target=servo_main,
                args=(settings, commands, replies, array, mp.current_process().pid),
                name="ur-servo",
                daemon=True,
            )
            shared = SharedState(array)
        else:
            shared = SharedState()
            commands, replies = queue.Queue(), queue.Queue()
            worker = threading.Thread(
                target=servo_main,
                args=(settings, commands, replies, shared, None),
                name="ur-servo",
                daemon=True,
            )
        worker.start()
        try:
            kind, payload = replies.get(timeout=self.config.connect_timeout_s)
        except queue.Empty:
            kind, payload = "error", f"no answer within {self.config.connect_timeout_s:g} s"
        if kind != "ready":
            _end_worker(worker, commands, replies)
            raise DeviceError(f"robot: could not connect to {self.config.host}: {payload}")
        self._worker, self._commands, self._replies, self._shared = worker, commands, replies, shared
        self.info = dict(payload)
        self._finalizer = weakref.finalize(self, _end_worker, worker, commands, replies)
        self._limiter.reset(self._sample_pose())

    def _close(self) -> None:
        """Stops the arm and ends the servo process (which calls servoStop and stopScript on its way out)."""
        worker, commands, replies = self._worker, self._commands, self._replies
        self._worker = self._commands = self._replies = self._shared = None
        if self._finalizer is not None:
            self._finalizer.detach()
        _end_worker(worker, commands, replies)

    # -- state
    def _values(self) -> np.ndarray:
        self._require_connected()
        return self._shared.read()

    def _sample_pose(self) -> np.ndarray:
        return pose_vector_to_matrix(self._values()[OFFSETS["pose"]])

    def get_state(self) -> RobotState:
        v = self._values()
        age = time.monotonic() - float(v[OFFSETS["t_mono"]][0])
        if age > self.config.state_timeout_s or not self._worker_alive():
            raise DeviceError(f"robot: no state from the servo process for {age:.3f} s")
        fault = int(v[OFFSETS["fault"]][0])
        protective = bool(v[OFFSETS["protective"]][0])
        emergency = bool(v[OFFSETS["emergency"]][0])
        mode = int(v[OFFSETS["safety_mode"]][0])
        msg = ""
        if protective or emergency:
            msg = SAFETY_MODES.get(mode, f"safety mode {mode}")
        elif fault:
            msg = FAULTS[fault]
        return RobotState(
            timestamp_s=float(v[OFFSETS["t_mono"]][0]),
            T_base_tcp=pose_vector_to_matrix(v[OFFSETS["pose"]]),
            joint_positions_rad=v[OFFSETS["q"]],
            joint_speeds_rad_s=v[OFFSETS["qd"]],
            tcp_speed_mps=float(np.linalg.norm(v[OFFSETS["tcp_speed"]][:3])),
            joint_momentum_kgms=abs(float(v[OFFSETS["momentum"]][0])),  # getActualMomentum: the controller's
            tool_force_n=v[OFFSETS["tcp_force"]][:3],  # actual_TCP_force, base frame
            is_protective_stopped=protective,
            is_emergency_stopped=emergency,
            control_fault=bool(fault),
            safety_message=msg,
        )

    def servo_figures(self) -> dict[str, float]:
        """The servo loop's own figures: achieved rate, late ticks, longest period, refusals, watchdog holds."""
        v = self._values()
        keys = ("rate_hz", "ticks", "late_ticks", "period_max_ms", "servo_failures", "watchdog_holds")
        return {k: float(v[OFFSETS[k]][0]) for k in keys}

    def controller_report(self) -> dict[str, Any]:
        """What the controller says about itself and its safety state, read back for preflight and
        ``studyapp hardware check``: the dashboard server's model, serial, PolyScope version, safety status and
        remote-control flag, and the servo loop's step time and safety mode. The numeric safety limits (force,
        momentum, tool speed) are not readable over RTDE or the dashboard; see studyapp.rig.safety."""
        import importlib

        v = self._values()
        out: dict[str, Any] = {
            "step_time_s": self.info.get("step_time_s"),
            "safety_mode": SAFETY_MODES.get(int(v[OFFSETS["safety_mode"]][0]), "unknown"),
        }
        dash = importlib.import_module(self.config.modules[2]).DashboardClient(self.config.host)
        dash.connect()
        try:
            out.update(
                model=str(dash.getRobotModel()),
                serial=str(dash.getSerialNumber()),
                polyscope=str(dash.polyscopeVersion()),
                safety_status=str(dash.safetystatus()),
                remote_control=bool(dash.isInRemoteControl()),
            )
        finally:
            dash.disconnect()
        return out

    def _worker_alive(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    # -- commands
    def send_pose_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        self._require_connected()
        T = check_pose(T_base_tcp, "T_base_tcp")
        state = self.get_state()
        if state.is_stopped:  # nothing is sent; the next motion starts from wherever the arm is then
            self._was_stopped = True
            return state.T_base_tcp
        if self._was_stopped or not self._limiter.anchored:
            self._was_stopped = False
            self._limiter.reset(state.T_base_tcp)
        sent, dt = self._limiter.limit(T)
        if dt > 0:
            self._commands.put(("target", sent.ravel().tolist(), dt))
        return sent

    def stop(self) -> None:
        """servoStop in the servo process; returns once the state that shows it is published."""
        self._request(("stop",), "stopped", timeout_s=1.0)
        self._limiter.reset(self._sample_pose())

    def clear_protective_stop(self, confirm: Callable[[str], bool] | None = None) -> str:
        """Recover from a protective stop as ur_rtde documents it (wait 5 s after the stop, unlock through the
        dashboard server, re-upload the control script). ``confirm(question)`` asks the operator first; without
        an operator's yes nothing is unlocked (DeviceError). Returns what was done."""
        self._require_connected()
        question = (
            "The robot is protectively stopped. Is its cause gone, and is the participant clear of the robot?"
        )
        if confirm is None or not confirm(question):
            raise DeviceError("robot: protective stop not cleared: the operator did not confirm")
        kind, message = self._request(
            ("recover",), ("recovered", "recover_failed"), timeout_s=self.config.unlock_wait_s + 15.0
        )
        if kind != "recovered":
            raise DeviceError(f"robot: protective stop not cleared: {message}")
        self._was_stopped = True  # re-anchor the cap at the next target
        return str(message)

    def _request(self, command: tuple, expect: str | tuple[str, ...], *, timeout_s: float) -> tuple[str, Any]:
        self._require_connected()
        expect = (expect,) if isinstance(expect, str) else expect
        self._commands.put(command)
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                kind, payload = self._replies.get(timeout=max(left, 0.0))
            except queue.Empty:
                raise DeviceError(f"robot: the servo process did not answer {command[0]!r} in time") from None
            if kind in expect:
                return kind, payload
            if kind in ("error", "closed"):
                raise DeviceError(f"robot: the servo process ended: {payload}")


def _end_worker(worker, commands, replies, timeout_s: float = 3.0) -> None:
    """Ask the servo loop to close (its finally stops the arm and the script), then make sure it is gone."""
    with contextlib.suppress(ValueError, OSError):  # the queue may already be closed
        commands.put(("close",))
    worker.join(timeout_s)
    if worker.is_alive() and hasattr(worker, "terminate"):
        # It did not stop in time: end it; the controller's watchdog then stops the script within 1/20 s.
        worker.terminate()
        worker.join(1.0)
    for q in (commands, replies):
        close = getattr(q, "close", None)
        if close is not None:
            close()
