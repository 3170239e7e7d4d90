"""Seeded synthetic depth-camera clouds of a human arm with a partly dressed sleeve, labelled point by point.

Numpy only (no physics): the test and benchmark stand-in for the pybullet world wherever the adaptation
pipeline needs clouds with ground truth — which points are uncovered arm, garment or clutter, where the
garment boundary is, where the shoulder, elbow and hand are, and what rigid or articulated motion happened
between two frames.

The scene, in the robot base frame (metres):

* the arm: a shaped capsule chain — upper arm (deltoid cap at the shoulder, biceps bulge, elliptical
  section), elbow sphere, forearm (muscle belly tapering to the wrist), flat hand with a rounded tip —
  posed by a shoulder (yaw, pitch) and an elbow (flexion) joint;
* the garment: a sleeve tube pulled on from the hand, so it covers the arm from its cuff up to the
  **garment boundary** (the armhole edge) at arc length ``boundary_s_m`` from the shoulder; the tube floats
  off the skin with a flared rim and accordion wrinkles bunched near the opening; optionally the garment
  body, a draped sheet hanging from the rim back under the upper arm; the arm inside the sleeve is hidden;
* clutter: optionally the torso next to the shoulder (cut by the crop box);
* the sensor: a pinhole camera with back-face culling and a z-buffer, optional D435-like depth noise
  (growing with depth squared), random dropout and an occluding disc (a gripper passing in front), then a
  fixed crop box and farthest-point sampling to the observation size, as the rig's preprocessing does.

Ground truth per point: ``labels`` (``ARM``, ``GARMENT``, ``OTHER``) and ``arm_s_m``, the arc length along
the arm's skeleton from the shoulder joint (for arm and sleeve points; NaN for clutter). The uncovered arm
region from the shoulder is ``labels == ARM`` and ``arm_s_m < boundary_s_m`` (a hand sticking out of the
cuff is arm, but not part of it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from hardware.sim.geometry import rotation_exp

ARM = 0
GARMENT = 1
OTHER = 2
LABEL_NAMES: dict[int, str] = {ARM: "arm", GARMENT: "garment", OTHER: "other"}

# The four simulation body models: isotropic scale of the arm lengths and of the limb girth.
BODY_MODEL_SCALES: dict[str, tuple[float, float]] = {
    # name: (length scale, girth scale)
    "male_slim": (1.0, 0.95),
    "male_heavy": (1.0, 1.25),
    "female_slim": (0.92, 0.88),
    "female_heavy": (0.92, 1.15),
}


# ------------------------------------------------------------------------------------------- configs


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return value


def _non_negative(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value < 0.0:
        raise ValueError(f"{name}: expected a non-negative finite number, got {value!r}")
    return value


def _vec3(name: str, value: object) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite floats, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True, kw_only=True)
class ArmGeometry:
    """Segment lengths and limb girth (radii at the joints; the shape between them is fixed)."""

    upper_arm_length_m: float = 0.30
    forearm_length_m: float = 0.26
    hand_length_m: float = 0.18
    shoulder_radius_m: float = 0.047
    elbow_radius_m: float = 0.036
    wrist_radius_m: float = 0.027
    hand_half_width_m: float = 0.043
    hand_half_thickness_m: float = 0.015

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _positive(f.name, getattr(self, f.name)))

    @classmethod
    def for_body_model(cls, name: str) -> ArmGeometry:
        """The arm of one of the simulation body models (``male_slim`` ... ``female_heavy``)."""
        if name not in BODY_MODEL_SCALES:
            raise ValueError(f"body model: expected one of {sorted(BODY_MODEL_SCALES)}, got {name!r}")
        length, girth = BODY_MODEL_SCALES[name]
        base = cls()
        values = {}
        for f in dataclasses.fields(base):
            scale = length if f.name.endswith("length_m") else girth
            values[f.name] = getattr(base, f.name) * scale
        return cls(**values)

    @property
    def total_length_m(self) -> float:
        return self.upper_arm_length_m + self.forearm_length_m + self.hand_length_m


@dataclass(frozen=True, kw_only=True)
class ArmPose:
    """Where the arm is: the shoulder joint centre, the arm's neutral heading and the three joint angles.

    In the neutral pose (all angles zero) the arm points along ``heading_base`` (unit vector, projected to the
    horizontal), with the elbow straight. ``shoulder_yaw_rad`` turns it about the vertical, ``shoulder_pitch_rad``
    raises it (positive = hand up), ``elbow_flex_rad`` bends the forearm in the horizontal plane of the upper arm.
    """

    shoulder_base_m: tuple[float, float, float] = (0.65, 0.25, 0.40)
    heading_base: tuple[float, float, float] = (0.0, -1.0, 0.0)
    shoulder_yaw_rad: float = 0.0
    shoulder_pitch_rad: float = -0.15
    elbow_flex_rad: float = 0.15

    def __post_init__(self) -> None:
        object.__setattr__(self, "shoulder_base_m", _vec3("shoulder_base_m", self.shoulder_base_m))
        heading = np.asarray(_vec3("heading_base", self.heading_base))
        heading[2] = 0.0
        if np.linalg.norm(heading) < 1e-6:
            raise ValueError(f"heading_base: needs a horizontal component, got {self.heading_base!r}")
        object.__setattr__(self, "heading_base", _vec3("heading_base", heading / np.linalg.norm(heading)))
        for name in ("shoulder_yaw_rad", "shoulder_pitch_rad", "elbow_flex_rad"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or abs(value) > np.pi / 2:
                raise ValueError(f"{name}: expected a finite angle within +-pi/2, got {value!r}")
            object.__setattr__(self, name, value)


@dataclass(frozen=True, kw_only=True)
class GarmentConfig:
    """The partly dressed sleeve. ``boundary_s_m`` is the armhole edge, as arc length from the shoulder joint."""

    boundary_s_m: float = 0.30
    sleeve_length_m: float = 0.40
    rim_gap_m: float = 0.020
    min_gap_m: float = 0.008
    wrinkle_amplitude_m: float = 0.007
    wrinkle_wavelength_m: float = 0.035
    garment_body: bool = True
    body_drop_m: float = 0.22

    def __post_init__(self) -> None:
        for name in ("boundary_s_m", "sleeve_length_m", "rim_gap_m", "wrinkle_wavelength_m", "body_drop_m"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("min_gap_m", "wrinkle_amplitude_m"):
            object.__setattr__(self, name, _non_negative(name, getattr(self, name)))
        if self.min_gap_m > self.rim_gap_m:
            raise ValueError(f"min_gap_m ({self.min_gap_m}) must not exceed rim_gap_m ({self.rim_gap_m})")
        object.__setattr__(self, "garment_body", bool(self.garment_body))


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    """The depth camera and the rig's preprocessing (crop box, farthest-point sampling).

    ``noise_m`` is the depth noise standard deviation at 0.8 m (a D435 at that range: about 2 mm); it grows
    with depth squared. ``occluder_radius_m`` > 0 hides a disc of that radius (at the occluded surface) around
    a random uncovered-arm point near the garment boundary, as a passing gripper would.
    ``crop_margin_m`` pads the crop box fitted around the arm in the scene's neutral pose.
    """

    camera_base_m: tuple[float, float, float] = (0.45, -0.10, 1.05)
    focal_px: float = 110.0
    image_wh: tuple[int, int] = (192, 160)
    zbuffer_tolerance_m: float = 0.008
    dense_spacing_m: float = 0.007
    num_points: int = 1024
    noise_m: float = 0.0
    dropout: float = 0.0
    occluder_radius_m: float = 0.0
    crop_margin_m: float = 0.10

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_base_m", _vec3("camera_base_m", self.camera_base_m))
        for name in ("focal_px", "zbuffer_tolerance_m", "dense_spacing_m", "crop_margin_m"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("noise_m", "occluder_radius_m"):
            object.__setattr__(self, name, _non_negative(name, getattr(self, name)))
        wh = tuple(int(v) for v in self.image_wh)
        if len(wh) != 2 or min(wh) < 8:
            raise ValueError(f"image_wh: expected (W, H) with both >= 8, got {self.image_wh!r}")
        object.__setattr__(self, "image_wh", wh)
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"dropout: expected a fraction in [0, 1), got {self.dropout!r}")
        object.__setattr__(self, "dropout", float(self.dropout))
        if not 16 <= int(self.num_points) <= 65535:
            raise ValueError(f"num_points: expected 16..65535, got {self.num_points!r}")
        object.__setattr__(self, "num_points", int(self.num_points))


# -------------------------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class SyntheticFrame:
    """One observation with its ground truth. All arrays are in the robot base frame, metres.

    ``T_base_motion`` is the rigid motion applied to the arm and garment on top of the pose (identity when
    none); two frames rendered from one pose with motions T1, T2 are related by ``T2 @ inv(T1)``.
    """

    points_base: np.ndarray  # (N, 3)
    labels: np.ndarray  # (N,) int8: ARM, GARMENT, OTHER
    arm_s_m: np.ndarray  # (N,) arc length from the shoulder along the skeleton; NaN for OTHER
    boundary_s_m: float
    landmarks_base: dict[str, np.ndarray]  # shoulder, elbow, wrist, hand: (3,) each
    pose: ArmPose
    T_base_motion: np.ndarray  # (4, 4)

    @property
    def uncovered_arm_mask(self) -> np.ndarray:
        """(N,) bool: uncovered arm, continuous with the shoulder (hand beyond the cuff excluded)."""
        return (self.labels == ARM) & (self.arm_s_m < self.boundary_s_m)

    def boundary_band_mask(self, num_points: int) -> np.ndarray:
        """(N,) bool: the ``num_points`` uncovered-arm points closest to the garment boundary along the arm."""
        idx = np.flatnonzero(self.uncovered_arm_mask)
        order = idx[np.argsort(-self.arm_s_m[idx], kind="stable")]
        mask = np.zeros(len(self.labels), dtype=bool)
        mask[order[:num_points]] = True
        return mask


# ------------------------------------------------------------------------------------------ geometry


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class _Segment:
    start: np.ndarray  # (3,)
    R: np.ndarray  # (3, 3): columns = axis, section e1, section e2
    length: float
    s0: float  # arc length at start

    def axis_point(self, t: np.ndarray) -> np.ndarray:
        return self.start + np.outer(t * self.length, self.R[:, 0])


def _skeleton(geometry: ArmGeometry, pose: ArmPose) -> list[_Segment]:
    heading = np.asarray(pose.heading_base)
    # Base orientation: x along the heading, z up.
    R_base_arm = np.column_stack([heading, np.cross([0.0, 0.0, 1.0], heading), [0.0, 0.0, 1.0]])
    R_upper = R_base_arm @ _rot_z(pose.shoulder_yaw_rad) @ _rot_y(-pose.shoulder_pitch_rad)
    R_fore = R_upper @ _rot_z(pose.elbow_flex_rad)
    shoulder = np.asarray(pose.shoulder_base_m)
    elbow = shoulder + geometry.upper_arm_length_m * R_upper[:, 0]
    wrist = elbow + geometry.forearm_length_m * R_fore[:, 0]
    return [
        _Segment(shoulder, R_upper, geometry.upper_arm_length_m, 0.0),
        _Segment(elbow, R_fore, geometry.forearm_length_m, geometry.upper_arm_length_m),
        _Segment(
            wrist, R_fore, geometry.hand_length_m, geometry.upper_arm_length_m + geometry.forearm_length_m
        ),
    ]


def _section_axes(geometry: ArmGeometry, seg_index: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Semi-axes (a along e1, b along e2) of the limb's elliptical cross-section at normalised t."""
    g = geometry
    bump = np.sin(np.pi * t)
    if seg_index == 0:  # deltoid to elbow, biceps bulge at mid-arm, flattened mid-section
        r = g.shoulder_radius_m * (1 - t) + g.elbow_radius_m * t + 0.004 * np.exp(-(((t - 0.55) / 0.18) ** 2))
        ecc = 0.13 * bump
    elif seg_index == 1:  # forearm muscle belly near the elbow
        r = g.elbow_radius_m * (1 - t) + g.wrist_radius_m * t + 0.007 * bump**2 * (1 - t)
        ecc = 0.16 * bump
    else:  # hand: from the round wrist to a flat palm
        blend = np.clip(t / 0.3, 0.0, 1.0)
        blend = blend * blend * (3 - 2 * blend)
        taper = 1.0 - 0.25 * t**2
        a = (g.wrist_radius_m + (g.hand_half_width_m - g.wrist_radius_m) * blend) * taper
        b = g.wrist_radius_m + (g.hand_half_thickness_m - g.wrist_radius_m) * blend
        return a, b
    return r * (1 + ecc), r * (1 - ecc)


def _tube(seg: _Segment, a: np.ndarray, b: np.ndarray, theta: np.ndarray, t: np.ndarray):
    """Points and outward normals of an elliptical tube at (t, theta)."""
    c, s = np.cos(theta), np.sin(theta)
    e1, e2 = seg.R[:, 1], seg.R[:, 2]
    points = seg.axis_point(t) + (a * c)[:, None] * e1 + (b * s)[:, None] * e2
    normals = (b * c)[:, None] * e1 + (a * s)[:, None] * e2
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals


def _sphere(centre: np.ndarray, radius: float, n: int, rng: np.random.Generator):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return centre + radius * v, v


def _inside_capsule(points: np.ndarray, seg: _Segment, radius: float) -> np.ndarray:
    rel = points - seg.start
    t = np.clip(rel @ seg.R[:, 0], 0.0, seg.length)
    d = np.linalg.norm(rel - np.outer(t, seg.R[:, 0]), axis=1)
    return d < radius


def _count(area_m2: float, spacing_m: float) -> int:
    return max(16, int(area_m2 / spacing_m**2))


class SyntheticArmScene:
    """A seeded scene: arm shape, garment (with fixed wrinkle phases), clutter and sensor.

    ``render(pose, T_base_motion=..., seed=...)`` draws one observation; every call resamples the surfaces, so
    two frames never share points (as two camera frames do not).
    """

    def __init__(
        self,
        *,
        geometry: ArmGeometry | None = None,
        garment: GarmentConfig | None = None,
        sensor: SensorConfig | None = None,
        torso: bool = True,
        neutral_pose: ArmPose | None = None,
        crop_min_m: tuple[float, float, float] | None = None,
        crop_max_m: tuple[float, float, float] | None = None,
        seed: int = 0,
    ) -> None:
        self.geometry = geometry or ArmGeometry()
        self.garment = garment or GarmentConfig()
        self.sensor = sensor or SensorConfig()
        self.torso = bool(torso)
        self.neutral_pose = neutral_pose or ArmPose()
        rng = np.random.default_rng(seed)
        self._wrinkle_phase = rng.uniform(0, 2 * np.pi, size=3)
        self._body_phase = rng.uniform(0, 2 * np.pi, size=2)
        if (crop_min_m is None) != (crop_max_m is None):
            raise ValueError("crop_min_m and crop_max_m: give both or neither")
        if crop_min_m is None:
            segs = _skeleton(self.geometry, self.neutral_pose)
            ends = np.array([segs[0].start, segs[1].start, segs[2].start, segs[2].axis_point(np.ones(1))[0]])
            margin = self.sensor.crop_margin_m
            lo, hi = ends.min(axis=0) - margin, ends.max(axis=0) + margin
            lo[2] -= self.garment.body_drop_m * 0.6  # keep the hanging garment body partly in view
            self.crop_min_m, self.crop_max_m = tuple(lo), tuple(hi)
        else:
            self.crop_min_m, self.crop_max_m = (
                _vec3("crop_min_m", crop_min_m),
                _vec3("crop_max_m", crop_max_m),
            )

    # -------------------------------------------------------------------------------- surfaces

    def _arm_surface(self, segs: list[_Segment], rng: np.random.Generator):
        g, spacing = self.geometry, self.sensor.dense_spacing_m
        pts, nrm, s_vals = [], [], []
        for k, seg in enumerate(segs):
            a_mid, b_mid = _section_axes(g, k, np.array([0.5]))
            n = _count(np.pi * (a_mid[0] + b_mid[0]) * seg.length, spacing)
            t = rng.uniform(0.0, 1.0, n)
            theta = rng.uniform(0.0, 2 * np.pi, n)
            a, b = _section_axes(g, k, t)
            p, nn = _tube(seg, a, b, theta, t)
            pts.append(p)
            nrm.append(nn)
            s_vals.append(seg.s0 + t * seg.length)
        # Shoulder cap (deltoid), elbow sphere and fingertip cap close the chain.
        caps = [
            (segs[0].start, g.shoulder_radius_m, segs[0], -1.0, 0.0),
            (segs[1].start, g.elbow_radius_m, segs[1], 0.0, segs[1].s0),
        ]
        for centre, radius, seg, side, s0 in caps:
            p, nn = _sphere(centre, radius, _count(4 * np.pi * radius**2, spacing), rng)
            along = (p - centre) @ seg.R[:, 0]
            keep = along < 0 if side < 0 else np.ones(len(p), dtype=bool)
            p, nn, along = p[keep], nn[keep], along[keep]
            pts.append(p)
            nrm.append(nn)
            if side < 0:
                s_vals.append(s0 + np.minimum(along, 0.0))
            else:  # the elbow: position along the bisector of the two segment axes
                bisector = segs[0].R[:, 0] + segs[1].R[:, 0]
                s_vals.append(s0 + (p - centre) @ (bisector / np.linalg.norm(bisector)))
        hand = segs[2]
        a_tip, b_tip = _section_axes(g, 2, np.array([1.0]))
        p, nn = _sphere(np.zeros(3), 1.0, _count(2 * np.pi * a_tip[0] * 0.03, spacing), rng)
        p = p[p[:, 0] > 0]
        radii = np.array([0.03, a_tip[0], b_tip[0]])
        tip = hand.axis_point(np.ones(1))[0]
        pts.append(tip + (p * radii) @ hand.R.T)
        tip_n = (p / radii) @ hand.R.T
        nrm.append(tip_n / np.linalg.norm(tip_n, axis=1, keepdims=True))
        s_vals.append(hand.s0 + hand.length + p[:, 0] * 0.03)
        points, normals, s = np.concatenate(pts), np.concatenate(nrm), np.concatenate(s_vals)
        # Union of the primitives: drop what lies inside a neighbouring one (the elbow crease).
        inside = _inside_capsule(points, segs[0], g.elbow_radius_m * 0.97) & (s > segs[1].s0 + 1e-9)
        inside |= _inside_capsule(points, segs[1], g.elbow_radius_m * 0.97) & (s < segs[1].s0 - 1e-9)
        return points[~inside], normals[~inside], s[~inside]

    def _sleeve_surface(self, segs: list[_Segment], rng: np.random.Generator):
        g, garment, spacing = self.geometry, self.garment, self.sensor.dense_spacing_m
        s_start = garment.boundary_s_m
        s_end = min(s_start + garment.sleeve_length_m, g.total_length_m)
        if s_end <= s_start:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        n = _count(2 * np.pi * (g.elbow_radius_m + garment.rim_gap_m) * (s_end - s_start), spacing)
        s = rng.uniform(s_start, s_end, n)
        theta = rng.uniform(0.0, 2 * np.pi, n)
        pts = np.zeros((n, 3))
        nrm = np.zeros((n, 3))
        depth = s - s_start
        ph = self._wrinkle_phase
        gap = garment.min_gap_m + (garment.rim_gap_m - garment.min_gap_m) * np.exp(-depth / 0.06)
        # Accordion folds bunched near the opening, slightly twisted around the sleeve.
        wrinkle = (
            garment.wrinkle_amplitude_m
            * np.exp(-depth / 0.15)
            * np.sin(2 * np.pi * depth / garment.wrinkle_wavelength_m + ph[0] + 0.9 * np.sin(theta + ph[1]))
        )
        wrinkle = np.maximum(wrinkle, -0.8 * gap)  # folds never cut into the skin
        bounds = [seg.s0 for seg in segs] + [np.inf]
        for k, seg in enumerate(segs):
            sel = (s >= bounds[k]) & (s < bounds[k + 1])
            if not np.any(sel):
                continue
            t = (s[sel] - seg.s0) / seg.length
            a, b = _section_axes(g, k, np.clip(t, 0.0, 1.0))
            extra = gap[sel] + wrinkle[sel]
            p, nn = _tube(seg, a + extra, b + extra, theta[sel], t)
            pts[sel], nrm[sel] = p, nn
        return pts, nrm, s

    def _body_surface(self, segs: list[_Segment], rng: np.random.Generator):
        """The garment body: a draped sheet from the lower half of the armhole rim, back under the upper arm."""
        garment, spacing = self.garment, self.sensor.dense_spacing_m
        seg = segs[0] if garment.boundary_s_m < segs[1].s0 else segs[1]
        t_rim = min((garment.boundary_s_m - seg.s0) / seg.length, 1.0)
        k = 0 if seg is segs[0] else 1
        a, b = _section_axes(self.geometry, k, np.array([t_rim]))
        r_rim = float(max(a[0], b[0])) + garment.rim_gap_m
        rim_centre = seg.axis_point(np.array([t_rim]))[0]
        down = np.array([0.0, 0.0, -1.0])
        back = -seg.R[:, 0]
        drop_dir = 0.8 * down + 0.6 * back
        drop_dir /= np.linalg.norm(drop_dir)
        side = np.cross(drop_dir, seg.R[:, 0])
        side /= np.linalg.norm(side)
        width = 2 * r_rim
        n = _count(width * garment.body_drop_m * 1.3, spacing)
        u = rng.uniform(-1.0, 1.0, n)
        v = rng.uniform(0.0, 1.0, n)
        # The top edge follows the lower half of the rim; the cloth flares out and folds as it drops.
        top = rim_centre + r_rim * (
            u[:, None] * side + np.sqrt(np.clip(1 - u**2, 0, 1))[:, None] * down * 0.9
        )
        flare = 1.0 + 0.6 * v
        fold = 0.012 * v * np.sin(3 * np.pi * u + self._body_phase[0]) + 0.006 * np.sin(
            5 * np.pi * v + self._body_phase[1]
        )
        normal_dir = np.cross(side, drop_dir)
        pts = (
            rim_centre
            + (top - rim_centre) * np.array([1.0, 1.0, 1.0])
            + (flare - 1.0)[:, None] * (u[:, None] * side * r_rim)
            + (v * garment.body_drop_m)[:, None] * drop_dir
            + fold[:, None] * normal_dir
        )
        nrm = np.repeat(normal_dir[None, :], n, axis=0)
        return pts, nrm, np.full(n, garment.boundary_s_m)

    def _torso_surface(self, segs: list[_Segment], rng: np.random.Generator):
        """An ellipsoid trunk next to the shoulder; the crop box keeps only its side near the arm."""
        spacing = self.sensor.dense_spacing_m
        shoulder = segs[0].start
        heading = np.asarray(self.neutral_pose.heading_base)
        lateral = np.cross([0.0, 0.0, 1.0], heading)
        centre = shoulder - 0.17 * heading - 0.26 * np.array([0.0, 0.0, 1.0]) + 0.0 * lateral
        radii = np.array([0.13, 0.17, 0.33])
        R = np.column_stack([heading, lateral, [0.0, 0.0, 1.0]])
        area = 4 * np.pi * (np.prod(radii) ** (2 / 3))
        v = rng.normal(size=(_count(area, spacing), 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        pts = centre + (v * radii) @ R.T
        nrm = (v / radii) @ R.T
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        return pts, nrm

    # -------------------------------------------------------------------------------- rendering

    def landmarks(self, pose: ArmPose, T_base_motion: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Shoulder joint centre, elbow, wrist and hand tip, (3,) each, in the base frame."""
        segs = _skeleton(self.geometry, pose)
        marks = {
            "shoulder": segs[0].start,
            "elbow": segs[1].start,
            "wrist": segs[2].start,
            "hand": segs[2].axis_point(np.ones(1))[0],
        }
        T = np.eye(4) if T_base_motion is None else np.asarray(T_base_motion, dtype=np.float64)
        return {k: T[:3, :3] @ v + T[:3, 3] for k, v in marks.items()}

    def render(
        self,
        pose: ArmPose | None = None,
        *,
        T_base_motion: np.ndarray | None = None,
        garment: GarmentConfig | None = None,
        seed: int = 0,
    ) -> SyntheticFrame:
        """One labelled observation of the arm in ``pose``, moved rigidly by ``T_base_motion`` (4x4, base frame).

        ``garment`` overrides the scene's garment state for this frame (e.g. the sleeve advancing up the arm).
        """
        pose = pose or self.neutral_pose
        T = np.eye(4) if T_base_motion is None else np.asarray(T_base_motion, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_base_motion: expected (4, 4), got {T.shape}")
        if garment is not None:
            saved, self.garment = self.garment, garment
        try:
            return self._render(pose, T, np.random.default_rng(seed))
        finally:
            if garment is not None:
                self.garment = saved

    def _render(self, pose: ArmPose, T: np.ndarray, rng: np.random.Generator) -> SyntheticFrame:
        segs = _skeleton(self.geometry, pose)
        arm_p, arm_n, arm_s = self._arm_surface(segs, rng)
        sleeve_end = self.garment.boundary_s_m + self.garment.sleeve_length_m
        hidden = (arm_s > self.garment.boundary_s_m) & (arm_s < sleeve_end)
        arm_p, arm_n, arm_s = arm_p[~hidden], arm_n[~hidden], arm_s[~hidden]
        sl_p, sl_n, sl_s = self._sleeve_surface(segs, rng)
        parts_p, parts_n, parts_s, parts_l, two_sided = [arm_p, sl_p], [arm_n, sl_n], [arm_s, sl_s], [], []
        parts_l += [np.full(len(arm_p), ARM), np.full(len(sl_p), GARMENT)]
        two_sided += [np.zeros(len(arm_p), bool), np.ones(len(sl_p), bool)]
        if self.garment.garment_body:
            b_p, b_n, b_s = self._body_surface(segs, rng)
            parts_p.append(b_p)
            parts_n.append(b_n)
            parts_s.append(b_s)
            parts_l.append(np.full(len(b_p), GARMENT))
            two_sided.append(np.ones(len(b_p), bool))
        points = np.concatenate(parts_p)
        normals = np.concatenate(parts_n)
        # The person's arm and the garment on it move together; the torso stays where it is.
        points = points @ T[:3, :3].T + T[:3, 3]
        normals = normals @ T[:3, :3].T
        s_vals = np.concatenate(parts_s)
        labels = np.concatenate(parts_l).astype(np.int8)
        two = np.concatenate(two_sided)
        if self.torso:
            t_p, t_n = self._torso_surface(segs, rng)
            shoulder_moved = T[:3, :3] @ segs[0].start + T[:3, 3]
            arm_axis = T[:3, :3] @ segs[0].R[:, 0]
            # The trunk hides the arm where they overlap, and the arm root where it enters the trunk.
            near = np.linalg.norm(t_p - shoulder_moved, axis=1) < self.geometry.shoulder_radius_m * 0.9
            t_p, t_n = t_p[~near], t_n[~near]
            points = np.concatenate([points, t_p])
            normals = np.concatenate([normals, t_n])
            s_vals = np.concatenate([s_vals, np.full(len(t_p), np.nan)])
            labels = np.concatenate([labels, np.full(len(t_p), OTHER, np.int8)])
            two = np.concatenate([two, np.zeros(len(t_p), bool)])
            del arm_axis
        keep = self._visible(points, normals, two, rng)
        keep &= np.all((points >= self.crop_min_m) & (points <= self.crop_max_m), axis=1)
        points, labels, s_vals = points[keep], labels[keep], s_vals[keep]
        points = self._add_noise(points, rng)
        if self.sensor.occluder_radius_m > 0:
            visible = self._occlude(points, labels, s_vals, rng)
            points, labels, s_vals = points[visible], labels[visible], s_vals[visible]
        if self.sensor.dropout > 0:
            stay = rng.random(len(points)) >= self.sensor.dropout
            points, labels, s_vals = points[stay], labels[stay], s_vals[stay]
        idx = farthest_point_indices(points, self.sensor.num_points, rng)
        return SyntheticFrame(
            points_base=points[idx],
            labels=labels[idx],
            arm_s_m=s_vals[idx],
            boundary_s_m=float(self.garment.boundary_s_m),
            landmarks_base=self.landmarks(pose, T),
            pose=pose,
            T_base_motion=T.copy(),
        )

    # -------------------------------------------------------------------------------- the sensor

    def _camera(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre and R_base_camera (z forward, looking at the crop box centre)."""
        c = np.asarray(self.sensor.camera_base_m)
        target = (np.asarray(self.crop_min_m) + np.asarray(self.crop_max_m)) / 2
        z = target - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        if np.linalg.norm(x) < 1e-6:
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return c, np.column_stack([x, y, z])

    def _project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, R = self._camera()
        cam = (points - c) @ R
        depth = cam[:, 2]
        f = self.sensor.focal_px
        w, h = self.sensor.image_wh
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f * cam[:, 0] / depth + w / 2
            v = f * cam[:, 1] / depth + h / 2
        return np.stack([u, v], axis=1), depth

    def _visible(self, points: np.ndarray, normals: np.ndarray, two_sided: np.ndarray, rng) -> np.ndarray:
        c, _ = self._camera()
        facing = np.einsum("ij,ij->i", normals, c - points) > 0
        candidate = facing | two_sided
        uv, depth = self._project(points)
        w, h = self.sensor.image_wh
        pix = np.floor(uv).astype(np.int64)
        inside = (
            candidate
            & (depth > 0.05)
            & (pix[:, 0] >= 0)
            & (pix[:, 0] < w)
            & (pix[:, 1] >= 0)
            & (pix[:, 1] < h)
        )
        key = np.where(inside, pix[:, 1] * w + pix[:, 0], -1)
        zmin = np.full(w * h, np.inf)
        np.minimum.at(zmin, key[inside], depth[inside])
        visible = inside.copy()
        visible[inside] = depth[inside] <= zmin[key[inside]] + self.sensor.zbuffer_tolerance_m
        return visible

    def _add_noise(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.sensor.noise_m <= 0:
            return points
        c, _ = self._camera()
        ray = points - c
        dist = np.linalg.norm(ray, axis=1, keepdims=True)
        sigma = self.sensor.noise_m * (dist / 0.8) ** 2
        lateral = rng.normal(scale=0.25, size=points.shape) * sigma  # stereo matching jitters sideways too
        return points + ray / dist * rng.normal(size=(len(points), 1)) * sigma + lateral

    def _occlude(self, points, labels, s_vals, rng) -> np.ndarray:
        band = (
            (labels == ARM)
            & (s_vals < self.garment.boundary_s_m)
            & (s_vals > self.garment.boundary_s_m - 0.12)
        )
        candidates = np.flatnonzero(band)
        if len(candidates) == 0:
            return np.ones(len(points), dtype=bool)
        centre = points[rng.choice(candidates)]
        uv, depth = self._project(points)
        uv_c, depth_c = self._project(centre[None, :])
        radius_px = self.sensor.focal_px * self.sensor.occluder_radius_m / depth_c[0]
        hit = np.linalg.norm(uv - uv_c[0], axis=1) < radius_px
        return ~(hit & (depth > depth_c[0] - 0.05))


# ------------------------------------------------------------------------------------------ helpers


def farthest_point_indices(
    points: np.ndarray, num_points: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Indices of a farthest-point sample of ``num_points`` (all indices if there are fewer). (M, 3) -> (K,)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected (M, 3), got {points.shape}")
    m = len(points)
    if m <= num_points:
        return np.arange(m)
    start = 0 if rng is None else int(rng.integers(m))
    chosen = np.empty(num_points, dtype=np.int64)
    chosen[0] = start
    # Coordinates as separate contiguous float32 rows: the loop is memory-bound.
    xyz = np.ascontiguousarray(points.T, dtype=np.float32)
    x, y, z = xyz
    dist = (x - x[start]) ** 2 + (y - y[start]) ** 2 + (z - z[start]) ** 2
    buf = np.empty_like(dist)
    acc = np.empty_like(dist)
    for i in range(1, num_points):
        nxt = int(np.argmax(dist))
        chosen[i] = nxt
        np.subtract(x, x[nxt], out=acc)
        np.multiply(acc, acc, out=acc)
        np.subtract(y, y[nxt], out=buf)
        np.multiply(buf, buf, out=buf)
        acc += buf
        np.subtract(z, z[nxt], out=buf)
        np.multiply(buf, buf, out=buf)
        acc += buf
        np.minimum(dist, acc, out=dist)
    return chosen


def rigid_motion(
    rotation_vector_rad: np.ndarray, translation_m: np.ndarray, pivot_base_m: np.ndarray | None = None
) -> np.ndarray:
    """4x4 motion: rotate by the rotation vector about ``pivot_base_m`` (origin if None), then translate."""
    rv = np.asarray(rotation_vector_rad, dtype=np.float64).reshape(3)
    t = np.asarray(translation_m, dtype=np.float64).reshape(3)
    R = rotation_exp(rv)
    pivot = np.zeros(3) if pivot_base_m is None else np.asarray(pivot_base_m, dtype=np.float64).reshape(3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot - R @ pivot + t
    return T


def random_rigid_motion(
    rng: np.random.Generator,
    *,
    max_translation_m: float = 0.05,
    max_rotation_rad: float = np.deg2rad(10.0),
    pivot_base_m: np.ndarray | None = None,
) -> np.ndarray:
    """A uniformly random direction rigid motion with |translation| <= max and angle <= max about the pivot."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    angle = rng.uniform(0.0, max_rotation_rad)
    dist = rng.uniform(0.0, max_translation_m)
    return rigid_motion(axis * angle, direction * dist, pivot_base_m)


def random_pose(rng: np.random.Generator, base: ArmPose | None = None) -> ArmPose:
    """A pose with the two joints drawn within the study's 45-degree ranges around ``base``."""
    base = base or ArmPose()
    return dataclasses.replace(
        base,
        shoulder_yaw_rad=base.shoulder_yaw_rad + rng.uniform(-np.pi / 8, np.pi / 8),
        shoulder_pitch_rad=base.shoulder_pitch_rad + rng.uniform(-np.pi / 8, np.pi / 8),
        elbow_flex_rad=float(
            np.clip(base.elbow_flex_rad + rng.uniform(-np.pi / 8, np.pi / 8), 0.0, np.pi / 4)
        ),
    )


def random_garment(rng: np.random.Generator, base: GarmentConfig | None = None) -> GarmentConfig:
    """A garment state with the boundary between mid upper arm and mid forearm and random rim gap and wrinkles."""
    base = base or GarmentConfig()
    return dataclasses.replace(
        base,
        boundary_s_m=rng.uniform(0.18, 0.42),
        rim_gap_m=rng.uniform(0.015, 0.03),
        wrinkle_amplitude_m=rng.uniform(0.003, 0.01),
        wrinkle_wavelength_m=rng.uniform(0.025, 0.05),
    )


@dataclass(frozen=True, kw_only=True)
class ArmMotion:
    """A smooth, repeatable arm motion about a base pose (joint sinusoids plus a trunk sway).

    Angles in radians, frequency in Hz; ``sleeve_speed_mps`` advances the garment boundary toward the shoulder.
    """

    yaw_amplitude_rad: float = np.deg2rad(12.0)
    pitch_amplitude_rad: float = np.deg2rad(10.0)
    elbow_amplitude_rad: float = np.deg2rad(8.0)
    frequency_hz: float = 0.5
    sway_amplitude_m: float = 0.02
    sleeve_speed_mps: float = 0.0
    phases_rad: tuple[float, float, float] = field(default=(0.0, 1.3, 2.1))

    def pose_at(self, base: ArmPose, t_s: float) -> tuple[ArmPose, np.ndarray]:
        """The pose and the trunk's rigid sway (4x4) at time t_s."""
        w = 2 * np.pi * self.frequency_hz * t_s
        p = self.phases_rad
        pose = dataclasses.replace(
            base,
            shoulder_yaw_rad=base.shoulder_yaw_rad + self.yaw_amplitude_rad * np.sin(w + p[0]),
            shoulder_pitch_rad=base.shoulder_pitch_rad + self.pitch_amplitude_rad * np.sin(w + p[1]),
            elbow_flex_rad=base.elbow_flex_rad + self.elbow_amplitude_rad * np.sin(w + p[2]),
        )
        T = np.eye(4)
        T[:3, 3] = self.sway_amplitude_m * np.array([np.sin(0.5 * w), 0.0, 0.5 * np.sin(w + 0.7)])
        return pose, T
