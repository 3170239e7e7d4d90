"""The UR10e adapter over the ur_rtde double (tests/hardware/real/fake_ur_rtde.py): the contract, the speed cap at
the runner's real call rate and at irregular periods, a refused servoL as a safety event, the documented
protective-stop recovery, the watchdog, no leak when a constructor raises, and servoStop/stopScript on the way out.
"""

from __future__ import annotations

import itertools
import time

import fake_ur_rtde as fake
import numpy as np
import pytest
from conformance import check_robot_arm

from hardware.contracts import DeviceError, DeviceNotConnectedError
from hardware.real.motion_limits import pose_distance
from hardware.real.ur_rtde_arm import URRtdeArm, URRtdeConfig, matrix_to_pose_vector, pose_vector_to_matrix

FAKE = ("fake_ur_rtde",) * 3
CAP = 0.25  # m/s


def _arm(host: str, **kw) -> URRtdeArm:
    fake.ROBOTS.pop(host, None)
    cfg = dict(host=host, modules=FAKE, isolation="thread", max_tcp_speed_mps=CAP)
    cfg.update(kw)
    return URRtdeArm(URRtdeConfig(**cfg))


@pytest.fixture
def arm():
    a = _arm("192.168.1.10")
    yield a
    a.disconnect()


def _until(condition, what: str, timeout_s: float = 10.0) -> None:
    """Wait for what the servo loop (a thread of its own) does, however long a busy machine takes to run it."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout_s:g} s waiting for {what}"
        time.sleep(0.001)


def _refuses(call) -> bool:
    try:
        call()
    except DeviceError:
        return True
    return False


def _far(arm: URRtdeArm, dz: float = 1.0) -> np.ndarray:
    T = arm.get_state().T_base_tcp.copy()
    T[:3, 3] += [0.0, 0.0, dz]
    return T


def test_pose_vector_round_trip() -> None:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()
    T[:3, 3] = [0.1, 0.2, 0.3]
    np.testing.assert_allclose(pose_vector_to_matrix(matrix_to_pose_vector(T)), T, atol=1e-12)


def test_conforms_in_a_thread(arm) -> None:
    check_robot_arm(arm)
    state = arm.get_state()
    np.testing.assert_allclose(state.tool_force_n, [1.0, 2.0, 3.0])
    assert state.joint_momentum_kgms == 0.5  # getActualMomentum, as the controller reports it
    with pytest.raises(ValueError, match="host"):
        URRtdeConfig(host="")


def _drive(arm: URRtdeArm, target: np.ndarray, periods_s) -> list[tuple[float, np.ndarray, float]]:
    """Call send_pose_target after each period; (time before the call, what it returned, time after)."""
    out = []
    for p in periods_s:
        time.sleep(p)
        t_before = time.monotonic()
        sent = arm.send_pose_target(target)
        out.append((t_before, sent, time.monotonic()))
    return out


def test_speed_cap_holds_at_the_runners_60_hz_in_a_servo_process() -> None:
    """The runner calls every 60 Hz tick: the robot (the double tracks servoL exactly) must not go faster than
    the cap; the old clamp of one 15 Hz period per call moved it at 4x."""
    arm = _arm("192.168.1.11", isolation="process", state_timeout_s=2.0)  # a shared 2-core CI machine
    try:
        arm.connect()
        start = arm.get_state()
        target = _far(arm)
        samples = []
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            arm.send_pose_target(target)
            s = arm.get_state()
            samples.append((s.timestamp_s, s.T_base_tcp[:3, 3].copy()))
            time.sleep(1 / 60)
        t = np.array([x[0] for x in samples])
        p = np.array([x[1] for x in samples])
        travelled = float(np.linalg.norm(p[-1] - start.T_base_tcp[:3, 3]))
        elapsed = t[-1] - start.timestamp_s
        assert travelled <= CAP * elapsed * 1.02 + 1e-3
        assert travelled >= 0.4 * CAP * elapsed  # it really moves near the cap (a loaded machine lags)
        # and no window of the path is faster than the cap either
        for k in range(5, len(t)):
            d = float(np.linalg.norm(p[k] - p[k - 5]))
            assert d <= CAP * (t[k] - t[k - 5]) * 1.05 + 2e-3
        figures = arm.servo_figures()
        assert figures["rate_hz"] > 100  # it streams continuously (500 Hz on an idle machine; CI is shared)
    finally:
        arm.disconnect()


def test_speed_cap_holds_at_irregular_periods(arm) -> None:
    arm.connect()
    robot = fake.robot("192.168.1.10")
    target = _far(arm)
    rng = np.random.default_rng(3)
    periods = list(rng.choice([0.0, 0.0, 0.002, 0.008, 0.016, 0.05, 0.3], size=60))  # bursts, gaps, a stall
    t0 = time.monotonic()
    arm.stop()  # anchors the cap now
    sent = [(t0, arm.get_state().T_base_tcp, t0), *_drive(arm, target, periods)]
    # what each call returned (the target really accepted) moved at most cap * the real time between the two
    # calls' clock readings, bounded from above by the start of the first and the end of the second
    for (ta, Ta, _), (_, Tb, tb) in itertools.pairwise(sent):
        dist, _ = pose_distance(Ta, Tb)
        assert dist <= CAP * min(tb - ta, 0.1) + 1e-9
    time.sleep(0.1)
    log = [(t, np.asarray(p[:3])) for t, p in robot.servo_log]
    assert len(log) > 100
    # what was streamed at 500 Hz, window by window; the double stamps each servoL with its period's start,
    # which precedes the tick's own clock reading by two statements (the 4 ms: a preemption between them)
    for k in range(25, len(log)):
        d = float(np.linalg.norm(log[k][1] - log[k - 25][1]))
        assert d <= CAP * (log[k][0] - log[k - 25][0] + 0.004)


def test_angular_cap_holds_too(arm) -> None:
    from scipy.spatial.transform import Rotation

    arm = _arm("192.168.1.12", max_tcp_angular_speed_rad_s=0.5)
    try:
        arm.connect()
        T0 = arm.get_state().T_base_tcp
        target = T0.copy()
        target[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 2.0]).as_matrix() @ T0[:3, :3]
        t0 = time.monotonic()
        arm.stop()  # anchors the cap now (connect anchored it earlier)
        out = _drive(arm, target, [1 / 60] * 30)
        _, angle = pose_distance(T0, out[-1][1])
        assert 0.0 < angle <= 0.5 * (out[-1][2] - t0) + 1e-6
    finally:
        arm.disconnect()


def test_a_refused_servo_is_a_safety_event_not_a_crash(arm) -> None:
    arm.connect()
    robot = fake.robot("192.168.1.10")
    target = _far(arm)
    _drive(arm, target, [0.01] * 3)
    robot.script_running = False  # e.g. the program stopped on the pendant: servoL now returns False
    _until(lambda: arm.get_state().control_fault, "the servo loop to see servoL refused")
    state = arm.get_state()
    assert state.control_fault and state.is_stopped and "servoL returned False" in state.safety_message
    held = state.T_base_tcp
    np.testing.assert_allclose(arm.send_pose_target(target), held)  # nothing sent, the held pose reported
    assert arm.servo_figures()["servo_failures"] == 1  # one refusal, then nothing more was streamed
    # recovery: the script is re-uploaded (no protective stop to unlock), then the arm moves again
    assert "re-uploaded" in arm.clear_protective_stop(confirm=lambda q: True)
    assert robot.script_running and not arm.get_state().is_stopped
    _drive(arm, target, [0.02] * 5)
    _until(lambda: arm.get_state().T_base_tcp[2, 3] > held[2, 3], "the arm to move again")


def test_protective_stop_recovery_waits_unlocks_reuploads_and_asks_the_operator() -> None:
    arm = _arm("192.168.1.13", unlock_wait_s=0.4)
    robot = fake.robot("192.168.1.13")
    robot.unlock_after_s = 0.4  # the controller's 5 s, shortened with the adapter's wait for the test
    try:
        arm.connect()
        target = _far(arm)
        _drive(arm, target, [0.01] * 3)
        robot.protective_stop()
        _until(lambda: arm.get_state().is_protective_stopped, "the servo loop to see the stop")
        state = arm.get_state()
        assert state.is_protective_stopped and state.safety_message == "protective stop"
        np.testing.assert_allclose(arm.send_pose_target(target), state.T_base_tcp)
        with pytest.raises(DeviceError, match="did not confirm"):
            arm.clear_protective_stop()
        with pytest.raises(DeviceError, match="did not confirm"):
            arm.clear_protective_stop(confirm=lambda q: False)
        asked = []
        arm.clear_protective_stop(confirm=lambda q: asked.append(q) or True)
        assert "participant clear" in asked[0]
        assert time.monotonic() - robot.t_protective >= 0.4
        order = [
            c for c in robot.calls if c in ("closeSafetyPopup", "unlockProtectiveStop", "reuploadScript")
        ]
        assert order == ["closeSafetyPopup", "unlockProtectiveStop", "reuploadScript"]
        assert not arm.get_state().is_stopped
        z0 = arm.get_state().T_base_tcp[2, 3]
        _drive(arm, target, [0.02] * 5)  # servoL works again after the re-upload
        _until(lambda: arm.get_state().T_base_tcp[2, 3] > z0, "the arm to move again")
    finally:
        arm.disconnect()


def test_unlocking_without_the_controllers_wait_is_refused() -> None:
    arm = _arm("192.168.1.14", unlock_wait_s=0.0)  # the old adapter's behaviour: unlock at once
    robot = fake.robot("192.168.1.14")
    robot.unlock_after_s = 0.5
    try:
        arm.connect()
        robot.protective_stop()
        _until(lambda: arm.get_state().is_protective_stopped, "the servo loop to see the stop")
        with pytest.raises(DeviceError, match="Cannot unlock protective stop until 5s"):
            arm.clear_protective_stop(confirm=lambda q: True)
        assert arm.get_state().is_protective_stopped
    finally:
        arm.disconnect()


def test_watchdog_holds_the_arm_when_targets_stop_coming() -> None:
    arm = _arm("192.168.1.15", command_timeout_s=0.05)
    robot = fake.robot("192.168.1.15")
    try:
        arm.connect()
        arm.send_pose_target(_far(arm))
        time.sleep(0.01)
        arm.send_pose_target(_far(arm))
        # the runner hung: no target comes while the watchdog's 50 ms pass
        _until(lambda: "servoStop" in robot.calls, "the watchdog to hold the arm")
        assert arm.servo_figures()["watchdog_holds"] >= 1
        n = len(robot.servo_log)
        time.sleep(0.05)
        assert len(robot.servo_log) == n  # nothing streamed while held
    finally:
        arm.disconnect()


def test_no_leak_when_the_control_constructor_raises() -> None:
    before = dict(fake.OPEN)
    arm = _arm(next(iter(fake.CONTROL_FAILS)))
    with pytest.raises(DeviceError, match="Failed to start control script"):
        arm.connect()
    assert before == fake.OPEN and not arm.is_connected
    with pytest.raises(DeviceNotConnectedError):
        arm.get_state()
    with pytest.raises(DeviceError, match="timed out"):
        _arm(next(iter(fake.UNREACHABLE))).connect()
    assert before == fake.OPEN


def test_servo_stop_and_stop_script_on_every_way_out(monkeypatch) -> None:
    arm = _arm("192.168.1.16")
    robot = fake.robot("192.168.1.16")
    arm.connect()
    arm.disconnect()
    assert robot.calls[-2:] == ["servoStop", "stopScript"] and fake.OPEN == {"control": 0, "receive": 0}
    # the loop itself failing (here a receive call raising mid-run) ends the same way
    arm = _arm("192.168.1.17")
    robot = fake.robot("192.168.1.17")
    arm.connect()
    monkeypatch.setattr(fake.RTDEReceiveInterface, "getActualQ", lambda self: 1 / 0)
    _until(lambda: robot.calls[-2:] == ["servoStop", "stopScript"], "the failed loop's way out")
    _until(lambda: _refuses(arm.get_state), "the state to be refused once the loop is gone")
    with pytest.raises(DeviceError, match="no state"):
        arm.get_state()
    arm.disconnect()
    assert fake.OPEN == {"control": 0, "receive": 0}


def test_controller_report_reads_the_dashboard(arm) -> None:
    arm.connect()
    rep = arm.controller_report()
    assert rep["step_time_s"] == 0.002 and rep["safety_mode"] == "normal"
    assert rep["polyscope"].startswith("URSoftware 5") and rep["remote_control"]
