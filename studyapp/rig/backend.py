"""The real rig as the runner's TrialBackend (``--backend real``), and a camera replay (``--backend replay``).

Composition only: the UR10e (hardware.real.ur_rtde_arm: its own servo process), the D435i (hardware.real.realsense,
read in a thread here so the 60 Hz loop never waits on USB) and the lab's settings and calibration. What the
simulator knows by itself comes from the experimenter here: ``confirm_insertion()`` (the hand is through the
opening: the motion phase starts), ``confirm_dressed()`` (the sleeve is on: the trial ends as dressing_complete)
and ``mark_invalid_contact()``, each callable from any thread (a TUI key, a CLI prompt).

Before any trial (``connect()``, run at every preflight): the calibration exists and is younger than the lab's
limit, the robot's safety configuration is not looser than the protocol's and the controller reports a normal
safety state, and the arm is not stopped. Each refusal names what to do; the trial stays pending.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hardware.contracts import Device, RobotState
from hardware.scenario import Scenario
from studyapp.errors import StateError
from studyapp.runner.backend import CameraSample, GroundTruth


class RigNotReady(StateError):
    """The rig may not run a trial now (calibration, safety configuration, a stopped arm); says why."""


class CameraReader:
    """Reads a DepthCamera continuously in a thread; ``latest()`` never blocks. A device error ends the thread
    and is kept: ``latest()`` then returns None, which the runner's device check turns into a device fault."""

    def __init__(self, camera) -> None:
        self.camera = camera
        self._lock = threading.Lock()
        self._frame = None
        self._t_got: float | None = None
        self.error: str | None = None
        self.frames = 0
        self._running = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._running, self.error = True, None
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from hardware.contracts import DeviceError

        while self._running:
            try:
                frame = self.camera.get_frame()
            except DeviceError as exc:
                self.error = str(exc)
                return
            with self._lock:
                self._frame, self._t_got = frame, time.monotonic()
                self.frames += 1

    def latest(self, max_age_s: float):
        with self._lock:
            if self._frame is None or self._t_got is None or time.monotonic() - self._t_got > max_age_s:
                return None
            return self._frame

    def wait_first(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            f = self.latest(timeout_s)
            if f is not None:
                return f
            if self.error:
                break
            time.sleep(0.01)
        return None

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None


def shoulder_from_cloud(points_base: np.ndarray, tcp_base: np.ndarray, *, reach_m: float = 0.9) -> np.ndarray:
    """A first estimate of the dressing arm's shoulder from the calibrated cloud at the trial's start: the arm
    runs from the hand (at the gripper) to the shoulder, so the shoulder is taken as the far end (98th
    percentile) of the cloud's principal direction within ``reach_m`` of the TCP, on the side away from the
    TCP. The adaptation refines its shoulder from there. (N, 3), (3,) -> (3,)."""
    p = np.asarray(points_base, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points_base: expected (N, 3), got {p.shape}")
    tcp = np.asarray(tcp_base, dtype=np.float64)
    d = np.linalg.norm(p - tcp, axis=1)
    near = p[(d > 0.08) & (d < reach_m)]  # not the gripper and the garment at the hand
    if len(near) < 50:
        raise RigNotReady(
            f"the camera sees only {len(near)} points of the participant near the robot: check the crop box and "
            "the calibration"
        )
    centre = near.mean(axis=0)
    axis = np.linalg.svd(near - centre, full_matrices=False)[2][0]
    if np.dot(axis, centre - tcp) < 0:
        axis = -axis
    s = (near - centre) @ axis
    far = near[s >= np.percentile(s, 98)]
    return far.mean(axis=0)


# ---------------------------------------------------------------------------------------------------------------
class _OperatorTruth:
    """The experimenter's confirmations, settable from any thread, read by the runner's loop."""

    def __init__(self) -> None:
        self._inserted = threading.Event()
        self._dressed = threading.Event()
        self._contact: str | None = None

    def reset(self) -> None:
        self._inserted.clear()
        self._dressed.clear()
        self._contact = None

    def ground_truth(self) -> GroundTruth | None:
        if not (self._dressed.is_set() or self._contact):
            return None  # nothing confirmed: the runner's end rules wait
        return GroundTruth(
            dressing_ratio=1.0 if self._dressed.is_set() else 0.0,
            inserted=self._inserted.is_set(),
            invalid_contact=self._contact is not None,
            invalid_contact_kind=self._contact,
        )


class RigBackend:
    name = "real"
    tier = None
    simulated = False

    def __init__(
        self,
        lab,  # studyapp.lab_settings.LabSettings
        *,
        protocol_limits=None,  # studyapp.rig.safety.ProtocolLimits; default: the protocol schema's ceilings
        arm=None,
        camera=None,
        record_camera_dir: Path | None = None,
        frame_timeout_s: float | None = None,
    ) -> None:
        from studyapp.rig.safety import ProtocolLimits

        self.lab = lab
        self.limits = protocol_limits or ProtocolLimits()
        self._arm = arm
        self._camera = camera
        self._camera_given = camera is not None
        self.record_camera_dir = record_camera_dir
        self.frame_timeout_s = frame_timeout_s or max(0.2, 3 * lab.camera.timeout_ms / 1000.0)
        self.reader: CameraReader | None = None
        self.calibration = None
        self.truth = _OperatorTruth()
        self._shoulder: np.ndarray | None = None
        self._held: np.ndarray | None = None
        self.last_camera_recording: Path | None = None
        self.findings: list = []
        self.findings_error: str | None = None

    # -- the operator's hooks (any thread)
    def confirm_insertion(self) -> None:
        self.truth._inserted.set()

    def confirm_dressed(self) -> None:
        self.truth._inserted.set()
        self.truth._dressed.set()

    def mark_invalid_contact(self, kind: str = "gripper_body") -> None:
        self.truth._contact = kind

    # -- lifecycle
    def connect(self) -> None:
        """Everything a trial needs, checked each time (cheap once connected); RigNotReady says what is not."""
        from studyapp.rig import calibration as cal_mod
        from studyapp.rig.safety import blocking, compare

        self.calibration = cal_mod.load_current(
            self.lab.calibration_path(), self.lab.calibration.max_age, camera_serial=self.lab.camera.serial
        )
        if self._arm is None:
            from hardware.real.ur_rtde_arm import URRtdeArm

            self._arm = URRtdeArm(self.lab.arm_config())
        if not self._arm.is_connected:
            self._arm.connect()
        report, self.findings_error = None, None
        try:
            report = self._arm.controller_report()
        except Exception as exc:  # the dashboard server did not answer: a blocking finding below
            self.findings_error = f"{type(exc).__name__}: {exc}"
        self.findings = compare(
            self.lab.robot.safety, self.limits, report, max_tcp_speed_mps=self.lab.robot.max_tcp_speed_mps
        )
        problems = blocking(self.findings)
        if problems:
            raise RigNotReady("; ".join(problems))
        state = self._arm.get_state()
        if state.is_stopped:
            raise RigNotReady(
                f"the robot is stopped ({state.safety_message}); clear it with `studyapp hardware unlock` first"
            )
        self._ensure_camera(record=None)

    def _camera_config(self, record_file: Path | None):
        return self.lab.camera_config(
            self.calibration.T_base_camera, record_file=str(record_file) if record_file else None
        )

    def _ensure_camera(self, record: Path | None) -> None:
        """The camera streaming (restarted when a new recording file is asked for)."""
        if self.reader is not None and record is None:
            return
        if self.reader is not None:
            self.reader.stop()
            self._camera.disconnect()
            self.reader = None
        if not self._camera_given:
            from hardware.real.realsense import RealSenseCamera

            self._camera = RealSenseCamera(self._camera_config(record))
        self._camera.connect()
        self.reader = CameraReader(self._camera)
        self.reader.start()

    def prepare(self, scenario: Scenario) -> None:
        """A new trial: the operator's confirmations cleared, the camera recording (when asked) restarted into
        its own file, the shoulder estimated from the first fresh cloud. The robot starts where the
        experimenter placed it (it is never moved to a start pose autonomously)."""
        self.truth.reset()
        if self.record_camera_dir is not None:
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
            path = Path(self.record_camera_dir) / f"camera_{stamp}_{scenario.garment}_{scenario.motion}.db3"
            path.parent.mkdir(parents=True, exist_ok=True)
            self._ensure_camera(record=path)
            self._write_sidecar(path)
            self.last_camera_recording = path
        frame = self.reader.wait_first(max(2.0, self.frame_timeout_s)) if self.reader else None
        state = self._arm.get_state()
        self._held = state.T_base_tcp
        if frame is None:
            raise RigNotReady(
                f"no camera frame at the trial's start ({self.reader.error if self.reader else ''})"
            )
        self._shoulder = shoulder_from_cloud(self._crop(frame.points_base), state.T_base_tcp[:3, 3])

    def _write_sidecar(self, path: Path) -> None:
        """The extrinsics and crop box beside a camera recording, so a replay sees the scene as the trial did."""
        meta = {
            "T_base_camera": np.asarray(self.calibration.T_base_camera).tolist(),
            "crop_min_m": list(self.lab.camera.crop_min_m),
            "crop_max_m": list(self.lab.camera.crop_max_m),
            "calibration_created_utc": self.calibration.created_utc.isoformat(),
            "camera_serial": self.lab.camera.serial,
            "with_rgb": self.lab.camera.with_rgb,
        }
        Path(str(path) + ".json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")

    def close(self) -> None:
        try:
            if self.reader is not None:
                self.reader.stop()
            if self._camera is not None:
                self._camera.disconnect()
        finally:
            self.reader = None
            if self._arm is not None:
                self._arm.disconnect()

    # -- time: the rig's clock is the host's monotonic clock, which the devices stamp their samples with
    def now_s(self) -> float:
        return time.monotonic()

    def advance(self, dt_s: float) -> None:
        pass  # time passes by itself

    # -- devices
    def _crop(self, points: np.ndarray) -> np.ndarray:
        from policies.preprocess import crop_points

        c = self.lab.camera
        return crop_points(points, c.crop_min_m, c.crop_max_m).astype(np.float32)

    def robot_state(self) -> RobotState | None:
        from hardware.contracts import DeviceError

        try:
            st = self._arm.get_state()
        except DeviceError:
            return None  # the runner's device check ends the trial as a device fault
        self._held = st.T_base_tcp
        return st

    def camera_frame(self) -> CameraSample | None:
        frame = self.reader.latest(self.frame_timeout_s) if self.reader is not None else None
        if frame is None:
            return None
        cached = getattr(self, "_sample", None)
        if cached is not None and cached[0] is frame:
            return cached[1]  # the same frame object: the loop sees no new frame
        sample = CameraSample(
            t_s=frame.timestamp_s, points_base=self._crop(frame.points_base), image=frame.rgb
        )
        self._sample = (frame, sample)
        return sample

    def send_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        from hardware.contracts import DeviceError

        try:
            return self._arm.send_pose_target(T_base_tcp)
        except DeviceError:  # no state: nothing was sent; the device check ends the trial
            return self._held if self._held is not None else np.asarray(T_base_tcp)

    def stop_robot(self) -> None:
        if self._arm is not None and self._arm.is_connected:
            # the servo process gone: it stopped the arm on its way out (or the controller's watchdog did)
            with contextlib.suppress(Exception):
                self._arm.stop()

    # -- participant and truth (the experimenter's)
    def insertion_detected(self) -> bool:
        return self.truth._inserted.is_set()

    def start_motion(self) -> None:
        pass  # the participant starts moving on the experimenter's cue (the runner's phase event)

    def shoulder_estimate_base(self) -> np.ndarray:
        if self._shoulder is None:
            raise RigNotReady("no shoulder estimate: prepare() has not seen a camera frame")
        return self._shoulder.copy()

    def ground_truth(self) -> GroundTruth | None:
        return self.truth.ground_truth()


# ---------------------------------------------------------------------------------------------------------------
class KinematicArm(Device):
    """A RobotArm that is exactly where it was last sent, under the real adapter's speed caps (the replay's arm:
    the camera side is recorded, the robot side is the command stream itself). No force, no momentum."""

    kind = "robot"

    def __init__(self, T_start: np.ndarray, *, max_tcp_speed_mps: float, max_tcp_angular_speed_rad_s: float):
        from hardware.real.motion_limits import SpeedCaps, TargetLimiter

        self._T0 = np.asarray(T_start, dtype=float)
        self._limiter = TargetLimiter(
            SpeedCaps(
                max_tcp_speed_mps=max_tcp_speed_mps, max_tcp_angular_speed_rad_s=max_tcp_angular_speed_rad_s
            )
        )
        self._T = self._T0.copy()
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _open(self) -> None:
        self._connected = True
        self._limiter.reset(self._T)

    def _close(self) -> None:
        self._connected = False

    def send_pose_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        self._require_connected()
        self._T, _ = self._limiter.limit(T_base_tcp)
        return self._T.copy()

    def get_state(self):
        from hardware.contracts import RobotState

        self._require_connected()
        return RobotState(
            timestamp_s=time.monotonic(),
            T_base_tcp=self._T.copy(),
            joint_positions_rad=np.zeros(6),
            joint_speeds_rad_s=np.zeros(6),
            tcp_speed_mps=0.0,
            joint_momentum_kgms=0.0,
            tool_force_n=np.zeros(3),
        )

    def stop(self) -> None:
        self._require_connected()
        self._limiter.reset(self._T)

    def clear_protective_stop(self, confirm=None) -> str:
        return "nothing to clear"

    def controller_report(self) -> dict[str, Any]:
        return {}


class ReplayBackend(RigBackend):
    """The camera side of a trial from a recording (pyrealsense2 playback, at the recorded pace), the arm a
    :class:`KinematicArm` starting at ``start_pose`` (default: 0.25 m in front of the cloud's centre). Its
    outcomes are nobody's: simulated=True, and insertion is confirmed ``insert_after_s`` into the trial unless
    the operator does it first. The extrinsics come from the recording's sidecar (written by the rig), else from
    the lab's calibration."""

    name = "replay"
    simulated = True

    def __init__(
        self, recording: Path, lab=None, *, insert_after_s: float | None = 1.0, real_time: bool = True
    ) -> None:
        self.recording = Path(recording)
        if not self.recording.is_file():
            from studyapp.errors import UserError

            raise UserError(
                f"--recording {self.recording}: no such file (a pyrealsense2 recording, .db3 or .bag)"
            )
        self.sidecar = _read_sidecar(self.recording)
        self.insert_after_s = insert_after_s
        self.real_time = real_time
        self._lab_given = lab
        self.lab = lab
        self._arm = None
        self._camera = None
        self._camera_given = False
        self.reader = None
        self.truth = _OperatorTruth()
        self._shoulder = None
        self._held = None
        self.record_camera_dir = None
        self.frame_timeout_s = 1.0
        self.findings = []
        self.calibration = None
        self.last_camera_recording = None
        self._t_prepared: float | None = None

    def _T_base_camera(self) -> np.ndarray:
        if "T_base_camera" in self.sidecar:
            return np.asarray(self.sidecar["T_base_camera"], dtype=float)
        if self.lab is None:
            raise RigNotReady(
                f"{self.recording} has no sidecar (.json) with its extrinsics and no lab settings were given"
            )
        from studyapp.rig import calibration as cal_mod

        return cal_mod.load(self.lab.calibration_path()).T_base_camera

    def _crop_box(self):
        if "crop_min_m" in self.sidecar:
            return self.sidecar["crop_min_m"], self.sidecar["crop_max_m"]
        if self.lab is not None:
            return self.lab.camera.crop_min_m, self.lab.camera.crop_max_m
        return None

    def _crop(self, points: np.ndarray) -> np.ndarray:
        from policies.preprocess import crop_points

        box = self._crop_box()
        return points if box is None else crop_points(points, *box).astype(np.float32)

    def connect(self) -> None:
        pass  # the recording is opened per trial by prepare()

    def prepare(self, scenario: Scenario) -> None:
        from hardware.real.realsense import RealSenseCamera, RealSenseConfig

        self.truth.reset()
        if self.reader is not None:
            self.reader.stop()
            self._camera.disconnect()
        T = self._T_base_camera()
        self._camera = RealSenseCamera(
            RealSenseConfig(
                T_base_camera=tuple(map(tuple, T)),
                playback_file=str(self.recording),
                playback_real_time=self.real_time,
                with_rgb=bool(self.sidecar.get("with_rgb", False)),
                require_global_time=False,
            )
        )
        self._camera.connect()
        self.reader = CameraReader(self._camera)
        self.reader.start()
        frame = self.reader.wait_first(5.0)
        if frame is None:
            raise RigNotReady(f"{self.recording}: no frame ({self.reader.error})")
        pts = self._crop(frame.points_base)
        centre = pts.mean(axis=0) if len(pts) else np.zeros(3)
        T0 = np.eye(4)
        T0[:3, 3] = centre + np.array([0.25, 0.0, 0.0])
        caps = (0.25, 1.0) if self.lab is None else (self.lab.robot.max_tcp_speed_mps,
                                                     self.lab.robot.max_tcp_angular_speed_rad_s)  # fmt: skip
        self._arm = KinematicArm(T0, max_tcp_speed_mps=caps[0], max_tcp_angular_speed_rad_s=caps[1])
        self._arm.connect()
        self._held = T0
        try:
            self._shoulder = shoulder_from_cloud(pts, T0[:3, 3])
        except RigNotReady:
            self._shoulder = centre
        self._t_prepared = time.monotonic()

    def insertion_detected(self) -> bool:
        if (
            self.insert_after_s is not None
            and self._t_prepared is not None
            and time.monotonic() - self._t_prepared >= self.insert_after_s
        ):
            self.truth._inserted.set()
        return self.truth._inserted.is_set()

    def close(self) -> None:
        if self.reader is not None:
            self.reader.stop()
            self.reader = None
        if self._camera is not None:
            self._camera.disconnect()


def _read_sidecar(recording: Path) -> dict[str, Any]:
    side = Path(str(recording) + ".json")
    if not side.is_file():
        return {}
    try:
        return json.loads(side.read_text(encoding="utf-8"))
    except ValueError:
        return {}


# ---------------------------------------------------------------------------------------------------------------
# Factories for studyapp.runner.registry.BACKENDS: factory(tier=..., **kwargs) -> TrialBackend


def make_rig_backend(tier: str | None = None, *, lab=None, study=None, record_camera_dir=None, **_: Any):
    """The rig from the lab settings (``lab``: a LabSettings or a path; default ``$STUDYAPP_LAB`` or the user's
    config folder). ``study``: whose protocol's limits the robot's safety configuration is compared with (the
    protocol schema's ceilings otherwise). ``tier`` is the simulator's and ignored here."""
    from studyapp.lab_settings import LabSettings, load_lab_settings
    from studyapp.rig.safety import ProtocolLimits

    settings = lab if isinstance(lab, LabSettings) else load_lab_settings(lab)
    limits = ProtocolLimits.of(study.protocol.spec.safety) if study is not None else None
    if record_camera_dir is None and study is not None:
        record_camera_dir = Path(study.path) / "recordings" / "camera"
    return RigBackend(settings, protocol_limits=limits, record_camera_dir=record_camera_dir)


def make_replay_backend(tier: str | None = None, *, recording=None, lab=None, **_: Any):
    """A camera replay: ``recording`` (or ``$STUDYAPP_REPLAY_RECORDING``) is a pyrealsense2 recording."""
    from studyapp.errors import UserError

    recording = recording or os.environ.get("STUDYAPP_REPLAY_RECORDING")
    if not recording:
        raise UserError("--backend replay needs --recording FILE (or $STUDYAPP_REPLAY_RECORDING)")
    settings = None
    if lab is not None:
        from studyapp.lab_settings import LabSettings, load_lab_settings

        settings = lab if isinstance(lab, LabSettings) else load_lab_settings(lab)
    return ReplayBackend(Path(recording), settings)
