"""The two fidelity tiers of the garment, behind one small interface the world drives.

* ``ClothGarment`` (tier ``cloth``, the reference): a pybullet mass-spring soft body (generated tube mesh),
  its hem anchored node by node to a kinematic hoop carrier that follows the held opening (the TCP displaced by
  the world's compliant opening: a soft anchor), colliding with the arm and torso. Its pull on the gripper is
  estimated from the stretch of the springs leaving the hem.
* ``FastGarment`` (tier ``fast``): a geometric sleeve. The opening is the same rigid hoop; the sleeve is a chain
  of rigid tube segments that hangs from the hoop, or lies along the arm from the crossing point toward the
  hand once the hand is in. It fails the way cloth does because the failure lives in what both tiers share:
  an opening that misses the hand strikes it with the hoop (penalty force rises, the robot protective-stops,
  the sleeve stalls on the hand), and pressing into the arm raises the tool force.

Both report the hem ring the ground truth uses and a fault check (the cloth's explosion/penetration guard).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.sim.arm_model import ArmKinematics, ArmPose
from hardware.sim.garments import GarmentSpec
from hardware.sim.geometry import (
    circle_points,
    mesh_edges,
    normalize,
    point_at_arclength,
    quat_xyzw_from_matrix,
)

GARMENT_RGBA = (0.25, 0.45, 0.85, 1.0)
GRAVITY = np.array([0.0, 0.0, -9.81])
DOWN = np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True, kw_only=True)
class GuardConfig:
    """Thresholds of the explosion / penetration guard (cloth tier)."""

    max_node_speed_mps: float = 15.0
    max_edge_stretch: float = 3.0  # edge length / rest length
    max_extent_m: float = 1.0  # farthest a node may be from the hoop, beyond the sleeve length
    deep_penetration_m: float = 0.025  # a node this far inside the participant has tunnelled

    def __post_init__(self) -> None:
        for name in ("max_node_speed_mps", "max_edge_stretch", "max_extent_m", "deep_penetration_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")


@dataclass(frozen=True, kw_only=True)
class ClothParams:
    """Solver settings of the cloth tier; ``stiffness_scale`` exists to provoke instability in tests."""

    physics_dt_s: float = 1.0 / 240.0
    stiffness_scale: float = 1.0
    collision_margin_m: float = 0.006
    sparse_sdf_voxel_m: float = 0.25

    def __post_init__(self) -> None:
        if not (0 < self.physics_dt_s <= 0.1):
            raise ValueError(f"physics_dt_s: expected (0, 0.1], got {self.physics_dt_s}")
        if not self.stiffness_scale > 0:
            raise ValueError(f"stiffness_scale: expected > 0, got {self.stiffness_scale}")


def hoop_points(spec: GarmentSpec, T_base_tcp: np.ndarray, n: int = 32) -> np.ndarray:
    return circle_points(
        T_base_tcp[:3, 3], T_base_tcp[:3, 2], spec.opening_radius_m, n, x_hint=T_base_tcp[:3, 0]
    )


def _mesh_visual(p, cid: int, V: np.ndarray, F: np.ndarray, rgba) -> int:
    return p.createVisualShape(
        p.GEOM_MESH,
        vertices=V.tolist(),
        indices=F.reshape(-1).astype(int).tolist(),
        rgbaColor=list(rgba),
        physicsClientId=cid,
    )


class FastGarment:
    tier = "fast"

    def __init__(self, p, cid: int, spec: GarmentSpec, T_base_tcp: np.ndarray) -> None:
        self.p, self.cid, self.spec = p, cid, spec
        self.ring_radii = spec.ring_radii_m()
        z = spec.ring_z_m()
        self.spacing = float(abs(z[1] - z[0]))
        V, self.faces = spec.mesh()
        # ring angles of the mesh (alternate rings are offset by half a step)
        self._angles = np.arctan2(V[:, 1], V[:, 0]).reshape(len(z), spec.n_around)
        # the same tube mesh as the cloth tier, loaded as a soft body that is never simulated: its nodes are set
        # geometrically (resetMeshData) and a zero-length step makes the renderer pick them up
        pos, quat = T_base_tcp[:3, 3].tolist(), quat_xyzw_from_matrix(T_base_tcp[:3, :3])
        self.soft_id = p.loadSoftBody(
            str(spec.mesh_path()), basePosition=pos, baseOrientation=quat, scale=1.0, mass=spec.mass_kg,
            useMassSpring=1, useBendingSprings=0, springElasticStiffness=1.0, collisionMargin=0.001,
            physicsClientId=cid,
        )  # fmt: skip
        p.changeVisualShape(self.soft_id, -1, rgbaColor=list(GARMENT_RGBA), flags=0, physicsClientId=cid)
        _, v = p.getMeshData(self.soft_id, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)
        verts = np.asarray(v, dtype=np.float64)
        expected = V @ T_base_tcp[:3, :3].T + T_base_tcp[:3, 3]
        self.order = np.argmin(((verts[:, None, :] - expected[None, :, :]) ** 2).sum(-1), axis=0)
        self.body_ids = [self.soft_id]
        self._T = T_base_tcp.copy()
        self._arm: ArmPose | None = None
        self._kin: ArmKinematics | None = None
        self._crossing_s: float | None = None
        self._dirty = True
        self._verts = expected

    def before_substep(self, T_base_tcp: np.ndarray) -> None:
        self._T = T_base_tcp

    def after_advance(
        self, T_base_tcp: np.ndarray, kin: ArmKinematics, arm: ArmPose, crossing_s_m: float | None
    ):
        self._T, self._kin, self._arm, self._crossing_s = T_base_tcp.copy(), kin, arm, crossing_s_m
        self._dirty = True

    def hem_ring(self, T_base_tcp: np.ndarray) -> np.ndarray:
        return hoop_points(self.spec, T_base_tcp)

    def pull_force_n(self, tcp_velocity_mps: np.ndarray) -> np.ndarray:
        """Weight of the sleeve plus a drag opposing the tool's motion while the sleeve slides on the arm."""
        f = self.spec.mass_kg * GRAVITY
        if self._crossing_s is not None:
            covered = min(self.spec.sleeve_length_m, self._crossing_s)
            speed = float(np.linalg.norm(tcp_velocity_mps))
            if speed > 1e-4:
                f = f - 12.0 * covered * min(1.0, speed / 0.05) * tcp_velocity_mps / speed
        return f

    def check_fault(self, *_args) -> str | None:
        if not np.all(np.isfinite(self._T)):
            return "explosion: non-finite garment pose"
        return None

    def centres(self) -> list[np.ndarray]:
        """Ring centres, hoop first: along the arm when the hand is in, hanging from the hoop otherwise."""
        T = self._T
        c0, a = T[:3, 3], T[:3, 2]
        n = len(self.ring_radii)
        pts = [c0]
        if self._crossing_s is not None and self._arm is not None and self._kin is not None:
            line = self._arm.centreline()
            b = self._kin.body
            for k in range(1, n):
                s = self._crossing_s - k * self.spacing
                if s >= 0.0:
                    c, _ = point_at_arclength(line, s)
                    if s < b.hand_length_m:
                        r_limb = b.hand_radius_m
                    elif s < b.hand_length_m + b.forearm_length_m:
                        r_limb = b.forearm_radius_m
                    else:
                        r_limb = b.upper_arm_radius_m
                    sag = max(0.0, self.ring_radii[k] - r_limb) * min(1.0, k / 2.0)
                    pts.append(c + sag * DOWN)  # the sleeve rests on top of the limb
                else:  # past the hand tip: hangs on
                    tangent = normalize(line[0] - line[1])
                    pts.append(pts[-1] + self.spacing * normalize(tangent + 0.8 * DOWN))
        else:
            for k in range(1, n):
                g = min(1.0, 0.35 * k)
                pts.append(pts[-1] + self.spacing * normalize(-(1.0 - g) * a + g * DOWN))
        return pts

    def vertices(self) -> np.ndarray:
        """(V, 3) sleeve vertices in mesh order: each ring placed on its centre, square to the sleeve's axis."""
        if not self._dirty:
            return self._verts
        C = np.asarray(self.centres())  # (K, 3)
        # each ring square to the mean of the segment directions on either side (the hem: the TCP's own axes)
        seg = C[:-1] - C[1:]
        seg /= np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
        z = np.empty_like(C)
        z[0] = self._T[:3, 2]
        z[1:-1] = seg[:-1] + seg[1:]
        z[-1] = seg[-1]
        z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
        x = self._T[:3, 0][None, :] - (z @ self._T[:3, 0])[:, None] * z
        x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        x[0] = self._T[:3, 0]
        y = np.cross(z, x)
        cos, sin = np.cos(self._angles), np.sin(self._angles)  # (K, n_around)
        r = self.ring_radii[:, None, None]
        V = C[:, None, :] + r * (cos[..., None] * x[:, None, :] + sin[..., None] * y[:, None, :])
        self._verts = V.reshape(-1, 3)
        return self._verts

    def sync_visuals(self) -> None:
        if not self._dirty:
            return
        V = self.vertices()
        nodes = np.empty_like(V)
        nodes[self.order] = V
        self.p.resetMeshData(self.soft_id, vertices=nodes.tolist(), physicsClientId=self.cid)
        self._dirty = False
        self.needs_step = True

    def render_meshes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """World-frame triangle mesh of the sleeve as drawn (for tests)."""
        return [(self.vertices(), self.faces)]


class ClothGarment:
    tier = "cloth"

    def __init__(
        self, p, cid: int, spec: GarmentSpec, T_base_tcp: np.ndarray, params: ClothParams, guard: GuardConfig
    ) -> None:
        self.p, self.cid, self.spec, self.params, self.guard = p, cid, spec, params, guard
        V_local, F = spec.mesh()
        path = spec.mesh_path()
        pos, quat = T_base_tcp[:3, 3].tolist(), quat_xyzw_from_matrix(T_base_tcp[:3, :3])
        # the hoop carrier: kinematic, no collision shape, follows the held opening (the world places it)
        self.carrier = p.createMultiBody(0, -1, -1, pos, quat, physicsClientId=cid)
        k = spec.elastic_stiffness * params.stiffness_scale
        self.soft_id = p.loadSoftBody(
            str(path),
            basePosition=pos,
            baseOrientation=quat,
            scale=1.0,
            mass=spec.mass_kg,
            useNeoHookean=0,
            useBendingSprings=1,
            useMassSpring=1,
            springElasticStiffness=k,
            springDampingStiffness=spec.damping_stiffness,
            springDampingAllDirections=1,
            springBendingStiffness=spec.bending_stiffness * params.stiffness_scale,
            useSelfCollision=0,
            frictionCoeff=spec.friction,
            useFaceContact=1,
            collisionMargin=params.collision_margin_m,
            physicsClientId=cid,
        )
        p.changeVisualShape(self.soft_id, -1, rgbaColor=list(GARMENT_RGBA), flags=0, physicsClientId=cid)
        # a sleeping soft body is not woken by a kinematic (teleported) arm moving into it: never let it sleep
        p.changeDynamics(
            self.soft_id, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=cid
        )
        verts = self._read()
        expected = V_local @ T_base_tcp[:3, :3].T + T_base_tcp[:3, 3]
        if verts.shape != expected.shape:
            raise RuntimeError(
                f"cloth mesh: pybullet has {verts.shape[0]} nodes, the mesh {expected.shape[0]}"
            )
        # pybullet keeps the .obj vertex order; check it rather than assume it
        order = np.argmin(((verts[:, None, :] - expected[None, :, :]) ** 2).sum(-1), axis=0)
        self.order = order
        self.hem = order[: spec.n_around]
        for j in range(spec.n_around):
            p.createSoftBodyAnchor(
                self.soft_id, int(self.hem[j]), self.carrier, -1, V_local[j].tolist(), physicsClientId=cid
            )
        edges = mesh_edges(F)
        self.edges = order[edges]
        self.rest = np.linalg.norm(V_local[edges[:, 0]] - V_local[edges[:, 1]], axis=1)
        hem_set = set(range(spec.n_around))
        leaving = [i for i, (a, b) in enumerate(edges) if (a in hem_set) != (b in hem_set)]
        self._leaving = np.array(leaving, dtype=int)
        # orient every leaving edge hem -> cloth
        e = edges[self._leaving]
        self._leave_hem = order[np.where(np.isin(e[:, 0], list(hem_set)), e[:, 0], e[:, 1])]
        self._leave_cloth = order[np.where(np.isin(e[:, 0], list(hem_set)), e[:, 1], e[:, 0])]
        self._leave_rest = self.rest[self._leaving]
        self.k_spring = k
        self.nodes = verts
        self._prev_nodes = verts.copy()
        self.body_ids = [self.soft_id]
        self._T = T_base_tcp.copy()

    def _read(self) -> np.ndarray:
        _, v = self.p.getMeshData(
            self.soft_id, -1, flags=self.p.MESH_DATA_SIMULATION_MESH, physicsClientId=self.cid
        )
        return np.asarray(v, dtype=np.float64)

    def before_substep(self, T_base_tcp: np.ndarray) -> None:
        self.p.resetBasePositionAndOrientation(
            self.carrier,
            T_base_tcp[:3, 3].tolist(),
            quat_xyzw_from_matrix(T_base_tcp[:3, :3]),
            physicsClientId=self.cid,
        )

    def after_advance(self, T_base_tcp, kin, arm, crossing_s_m) -> None:
        self._prev_nodes = self.nodes
        self.nodes = self._read()
        self._T = T_base_tcp.copy()

    def hem_ring(self, T_base_tcp: np.ndarray) -> np.ndarray:
        return self.nodes[self.hem]

    def pull_force_n(self, tcp_velocity_mps: np.ndarray) -> np.ndarray:
        """Spring forces of the edges leaving the anchored hem: the cloth's pull on the hoop."""
        d = self.nodes[self._leave_cloth] - self.nodes[self._leave_hem]
        length = np.linalg.norm(d, axis=1)
        stretch = np.maximum(length - self._leave_rest, 0.0)
        return ((self.k_spring * stretch / np.maximum(length, 1e-9))[:, None] * d).sum(axis=0)

    def check_fault(self, kin: ArmKinematics, arm: ArmPose, elapsed_s: float) -> str | None:
        v = self.nodes
        g = self.guard
        if not np.all(np.isfinite(v)):
            return "explosion: non-finite cloth nodes"
        extent = float(np.linalg.norm(v - self._T[:3, 3], axis=1).max())
        if extent > self.spec.sleeve_length_m + g.max_extent_m:
            return f"explosion: a cloth node is {extent:.2f} m from the opening"
        lengths = np.linalg.norm(v[self.edges[:, 0]] - v[self.edges[:, 1]], axis=1)
        stretch = float((lengths / self.rest).max())
        if stretch > g.max_edge_stretch:
            return f"explosion: a cloth edge is stretched {stretch:.1f}x"
        if elapsed_s > 0:
            speed = float(np.linalg.norm(v - self._prev_nodes, axis=1).max() / elapsed_s)
            if speed > g.max_node_speed_mps:
                return f"explosion: a cloth node moved at {speed:.1f} m/s"
        free = np.setdiff1d(np.arange(v.shape[0]), self.hem)
        depth = -float(kin.participant_sdf(v[free], arm).min())
        if depth > g.deep_penetration_m:
            return f"deep penetration: a cloth node is {100 * depth:.1f} cm inside the body"
        return None

    def sync_visuals(self) -> None:  # pybullet draws the soft body itself
        return None

    def render_meshes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        _, F = self.spec.mesh()
        return [(self.nodes[self.order], F)]
