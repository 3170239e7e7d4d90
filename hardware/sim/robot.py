"""The simulated UR10e: a kinematic motion model (:class:`SimUR10e`: targets clamped to the TCP speed limits and
the reach, joints by IK and then the joint speed limits, the momentum and the tool force it reports, its
protective stop) and the :class:`hardware.contracts.RobotArm` over it (:class:`SimRobotArm`). The world moves
it once per advance and tells it the force on the tool; nothing here touches pybullet.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from hardware.contracts import Device, RobotState, check_pose
from hardware.sim import ur10e
from hardware.sim.garments import GarmentSpec
from hardware.sim.geometry import pose, rotation_exp, rotation_log
from hardware.sim.setup import RobotConfig


def T_flange_tcp(spec: GarmentSpec, robot: RobotConfig) -> np.ndarray:
    """The tool: the gripper hangs the hoop below the flange; the TCP is the opening's centre, its z axis the
    dressing direction (flange x) and its x axis pointing from the opening up to the gripper (flange -z)."""
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    return pose(R, np.array([0.0, 0.0, robot.gripper_length_m + spec.opening_radius_m]))


class SimUR10e:
    """The arm's joints and TCP, the target it servos to, and what it reports. ``start`` places it for a trial
    (``ik_start`` finds the joints of a start pose); each advance the world asks ``plan`` where the TCP gets,
    commits it with ``move``, then tells it the tool force with ``feel`` (past the configured force or momentum
    the arm stops itself: ``protective_stop`` says why, "" while it runs)."""

    def __init__(self, config: RobotConfig, control_dt_s: float) -> None:
        self.config, self.control_dt_s = config, control_dt_s
        self.T_flange_tcp = np.eye(4)
        self.protective_stop = ""

    # ---- a trial's start
    def ik_start(self, T: np.ndarray) -> np.ndarray:
        """Joints (6,) that put the TCP at ``T`` with the elbow up and the wrist away from its singularity;
        RuntimeError when none is found."""
        base = math.atan2(T[1, 3], T[0, 3])
        best, best_score = None, -np.inf
        for b in (base, base + math.pi / 2, base - math.pi / 2):
            for sh, el in ((-1.2, 1.6), (-2.0, 1.8), (-1.6, 2.2), (-0.8, 1.2)):
                for w2 in (-math.pi / 2, math.pi / 2):
                    seed = np.array([b, sh, el, -math.pi / 2, w2, 0.0])
                    q, ok = ur10e.inverse(T, seed, self.T_flange_tcp, iterations=60)
                    if not ok:
                        continue
                    frames = ur10e.link_frames(q)
                    # prefer the elbow up and the wrist away from its singularity
                    score = frames[2][2, 3] + 0.2 * abs(math.sin(q[4]))  # frames[2]: the elbow joint
                    if score > best_score:
                        best, best_score = q, score
        if best is None:
            raise RuntimeError(f"robot: no IK solution for the start pose at {T[:3, 3].round(3).tolist()}")
        return (best + np.pi) % (2 * np.pi) - np.pi

    def start(self, q: np.ndarray) -> None:
        """At rest at joints ``q``, holding there, nothing felt, not stopped."""
        self.q = q
        self.T_tcp = ur10e.forward(self.q, self.T_flange_tcp)
        self.target = self.T_tcp.copy()
        self.qdot = np.zeros(6)
        self.tcp_velocity = np.zeros(3)
        self.momentum_kgms = 0.0
        self.tool_force_n = np.zeros(3)
        self.protective_stop = ""
        self.message = ""

    # ---- commands
    def set_target(self, T: np.ndarray) -> np.ndarray:
        """Aim at ``T``, clamped to one control period at the TCP speed limits and to the reach; returns the
        target set (the present pose while stopped)."""
        if self.protective_stop:
            return self.T_tcp.copy()
        rc = self.config
        dt = self.control_dt_s
        cur = self.T_tcp
        d = T[:3, 3] - cur[:3, 3]
        step = rc.max_tcp_speed_mps * dt
        if np.linalg.norm(d) > step:
            d = d * (step / np.linalg.norm(d))
        w = rotation_log(T[:3, :3] @ cur[:3, :3].T)
        wmax = rc.max_tcp_angular_speed_rad_s * dt
        if np.linalg.norm(w) > wmax:
            w = w * (wmax / np.linalg.norm(w))
        sent = pose(rotation_exp(w) @ cur[:3, :3], cur[:3, 3] + d)
        # workspace: keep the target within the arm's reach from the shoulder joint
        shoulder = np.array([0.0, 0.0, ur10e.DH_D[0]])
        flange = sent @ np.linalg.inv(self.T_flange_tcp)
        r = np.linalg.norm(flange[:3, 3] - shoulder)
        if r > ur10e.REACH_M - 0.08:
            flange[:3, 3] = shoulder + (flange[:3, 3] - shoulder) * ((ur10e.REACH_M - 0.08) / r)
            sent = flange @ self.T_flange_tcp
        self.target = sent
        return sent.copy()

    def hold(self) -> None:
        """Stay where the TCP is now."""
        self.target = self.T_tcp.copy()

    def clear_protective_stop(self) -> None:
        self.protective_stop = ""
        self.hold()

    # ---- moving
    def plan(self, T0: np.ndarray, q0: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the TCP gets in ``duration``: toward the target at the TCP speed limits, then scaled down to the
        joint speed limits."""
        if self.protective_stop:
            return T0, q0
        rc = self.config
        d = self.target[:3, 3] - T0[:3, 3]
        dist = float(np.linalg.norm(d))
        w = rotation_log(self.target[:3, :3] @ T0[:3, :3].T)
        ang = float(np.linalg.norm(w))
        frac = 1.0
        if dist > 1e-12:
            frac = min(frac, rc.max_tcp_speed_mps * duration / dist)
        if ang > 1e-12:
            frac = min(frac, rc.max_tcp_angular_speed_rad_s * duration / ang)
        if dist < 1e-9 and ang < 1e-9:
            return T0, q0
        T1 = pose(rotation_exp(frac * w) @ T0[:3, :3], T0[:3, 3] + frac * d)
        q1, ok = ur10e.inverse(T1, q0, self.T_flange_tcp, iterations=12)
        if not ok:
            self.message = "target out of reach: holding"
            return T0, q0
        self.message = ""
        scale = ur10e.limit_joint_step(q1 - q0, duration)
        if scale < 1.0:
            q1 = q0 + scale * (q1 - q0)
        # the reported pose is the joints' pose (IK converges to ~10 um; never report one and do the other)
        return ur10e.forward(q1, self.T_flange_tcp), q1

    def move(self, T0: np.ndarray, q0: np.ndarray, T1: np.ndarray, q1: np.ndarray, elapsed: float) -> None:
        """The arm went from (T0, q0) to (T1, q1) in ``elapsed`` seconds: its speeds and momentum follow."""
        self.T_tcp = T1
        self.qdot = (q1 - q0) / elapsed
        self.momentum_kgms = ur10e.joint_momentum_kgms(q0, q1, elapsed)
        self.tcp_velocity = (T1[:3, 3] - T0[:3, 3]) / elapsed
        self.q = q1

    def stop_for(self, reason: str) -> None:
        """Stop as a protective stop would (a simulator fault), keeping the first reason given."""
        self.protective_stop = self.protective_stop or reason

    def feel(self, force_n: np.ndarray) -> None:
        """The force (3,) the world exerts on the tool now; past the force or the momentum limit the arm stops
        itself where it is."""
        rc = self.config
        self.tool_force_n = force_n
        f = float(np.linalg.norm(self.tool_force_n))
        if not self.protective_stop:
            if f > rc.protective_stop_force_n:
                self.protective_stop = f"tool force {f:.0f} N over {rc.protective_stop_force_n:.0f} N"
            elif self.momentum_kgms > rc.protective_stop_momentum_kgms:
                self.protective_stop = f"joint momentum {self.momentum_kgms:.1f} kg m/s over {rc.protective_stop_momentum_kgms:.1f}"
            if self.protective_stop:
                self.hold()

    # ---- readout
    def state(self, t_s: float) -> RobotState:
        return RobotState(
            timestamp_s=t_s,
            T_base_tcp=self.T_tcp.copy(),
            joint_positions_rad=self.q.copy(),
            joint_speeds_rad_s=self.qdot.copy(),
            tcp_speed_mps=float(np.linalg.norm(self.tcp_velocity)),
            joint_momentum_kgms=self.momentum_kgms,
            tool_force_n=self.tool_force_n.copy(),
            is_protective_stopped=bool(self.protective_stop),
            safety_message=self.protective_stop or self.message,
        )


class SimRobotArm(Device):
    """:class:`hardware.contracts.RobotArm` of the simulated UR10e (``arm``: its motion model), stamped by the
    world's clock."""

    kind = "robot"

    def __init__(self, arm: SimUR10e, clock: Callable[[], float]) -> None:
        self._arm, self._clock = arm, clock
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _open(self) -> None:
        self._connected = True

    def _close(self) -> None:
        self.stop()
        self._connected = False

    def send_pose_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        self._require_connected()
        return self._arm.set_target(check_pose(T_base_tcp, "T_base_tcp"))

    def get_state(self) -> RobotState:
        self._require_connected()
        return self._arm.state(self._clock())

    def stop(self) -> None:
        self._require_connected()
        self._arm.hold()

    def clear_protective_stop(self) -> None:
        self._require_connected()
        self._arm.clear_protective_stop()
