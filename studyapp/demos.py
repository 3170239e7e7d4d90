"""Recording demonstrations into an episode store: simulated episodes driven by the scripted expert now; the
SpaceMouse on the real rig plugs in as another teleoperator with the same loop.

Each episode is a static arm in a varied posture (the paper's demonstrations contain no arm motion), a garment
and a body model cycled so every combination is covered; only successful episodes are kept (a failed one is
discarded and counted), and each is flushed as it ends, so a crash never costs an earlier episode.

``teleop="dart"`` records the scripted expert with DART noise injection
(:class:`hardware.sim.expert.DARTExpert`): each step executes the expert's target plus correlated noise and is
labelled with the clean target, so the demonstrations also show how to get back onto the arm's line from
where a policy drifts; successes only, like ``scripted``.

``teleop="exploratory"`` records model-based training data instead (Diff-MPC's 750 trajectories): the expert
with perturbations and exploratory excursions (:class:`hardware.sim.expert.ExploratoryExpert`), a share of
episodes with the arm moving, at most ``max_steps`` steps each, and *every* episode kept whatever its end
(misses and contacts are what a dynamics model must learn). Every step carries the simulator's signals
(``progress_ratio``, ``invalid_contact``, ``tool_force_n``) observed at the same instant as the cloud.
"""

from __future__ import annotations

import getpass
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# re-exported for a face that owns the keys (the app): it makes a KeyFeed, hands it each typed character among
# MOTION_KEYS, and records with device=key_fed_keyboard(feed), the keyboard teleop reading from the feed
from hardware.real.key_feed import MOTION_KEYS as MOTION_KEYS
from hardware.real.key_feed import KeyFeed as KeyFeed
from hardware.real.key_feed import key_fed_keyboard as key_fed_keyboard
from protocols import vocabulary as V
from studyapp.errors import StateError, UserError
from studyapp.runner.executor import COMPLETE_RATIO
from studyapp.validation import whole

MAX_STEPS = 500  # the protocol's simulation cap, in 15 Hz steps
TELEOPS = ("scripted", "dart", "exploratory")
SEED_STRIDE = 100_003  # episode seeds of recording seed s are s * SEED_STRIDE + attempt
EXPLORATORY_MAX_STEPS = 200  # a clean demonstration takes ~130 steps; beyond this an episode teaches little
EXPLORATORY_MOTION_SHARE = 0.25  # share of exploratory episodes with the arm moving (canonical motions)
EXPLORATORY_MOTION_ONSET_S = (0.5, 4.0)  # such an arm starts moving at a time drawn from this range


@dataclass
class DemoSummary:
    kept: int = 0
    discarded: int = 0
    faults: int = 0
    steps: int = 0
    wall_s: float = 0.0
    reasons: dict[str, int] = field(default_factory=dict)
    data_hash: str = ""
    last_reason: str = ""  # how the latest episode ended (a key of ``reasons``)


def store_settings(world: Any, *, store_images: bool, num_points: int = 1024):  # -> StoreSettings
    """The crop box, extrinsics and preprocessing the episodes are recorded with (a reset world's camera)."""
    from policies.dataset import StoreSettings
    from policies.preprocess import PreprocessConfig

    cam = world.config.camera
    crop = cam.crop
    T_base_camera = world.camera.get_frame().T_base_camera
    return StoreSettings(
        preprocess=PreprocessConfig(
            crop_min_m=tuple(crop.min_base), crop_max_m=tuple(crop.max_base), num_points=num_points
        ),
        T_base_camera=tuple(map(tuple, T_base_camera)),
        control_hz=world.config.control_rate_hz,
        camera={
            "width": cam.width,
            "height": cam.height,
            "renderer": "ER_TINY_RENDERER",
            "images": store_images,
        },
    )


def _episode_info(garment: str, body: str, lm: Any, ep_seed: int, operator: str):  # -> EpisodeInfo
    """What an episode of a simulated recording is: its garment, body model, the arm's posture as the reset
    world has it (``lm``: its ArmLandmarks) and the scenario seed, and who drove it."""
    from policies.dataset import EpisodeInfo

    return EpisodeInfo(
        garment=garment,
        body_model=body,
        arm_config={
            "shoulder_rad": float(lm.joint_positions_rad[0]),
            "elbow_rad": float(lm.joint_positions_rad[1]),
            "seed": float(ep_seed),
        },
        source="sim",
        operator=operator,
    )


def _add_step(writer: Any, frame: Any, state: Any, label: Any, gt: Any, *, store_images: bool) -> None:
    """One recorded step: the observation, the robot's state, its label (the target the step asked for) and what
    the simulator knew at the observation's instant (``gt``, read before the world stepped)."""
    import numpy as np

    writer.add_step(
        points_base=frame.points_base,
        T_base_tcp=state.T_base_tcp,
        T_base_target=label,
        t_s=frame.timestamp_s,
        image=frame.rgb if store_images else None,
        signals={
            "progress_ratio": gt.dressing_ratio,
            "invalid_contact": float(gt.invalid_contact),
            "tool_force_n": float(np.linalg.norm(state.tool_force_n)),
        },
    )


def _world_end(fault: bool, gt: Any) -> str | None:
    """Why the world ends an episode after a step (a fault, an invalid contact, the sleeve on), or None."""
    if fault:
        return "simulator_fault"
    if gt.invalid_contact:
        return "invalid_contact"
    if gt.dressing_ratio >= COMPLETE_RATIO:
        return "dressing_complete"
    return None


@dataclass(frozen=True, kw_only=True)
class DemoStoreInfo:
    path: Path
    n_episodes: int
    data_hash: str
    by_scene: dict[tuple[str, str], int]  # (garment, body model) -> episodes, sorted


def demo_store_info(path: Path) -> DemoStoreInfo:
    """What a demonstration store holds: its episodes, its data hash and the episodes per garment and body model.
    A UserError for a file, or a folder that is not a readable store."""
    from policies.dataset import DemoStore

    if path.exists() and not path.is_dir():
        raise UserError(f"{path} is a file; a demonstration store is a folder with an index.json")
    try:
        store = DemoStore.open(path)
    except (FileNotFoundError, NotADirectoryError, ValueError, KeyError) as exc:  # ValueError: bad JSON too
        raise UserError(f"{path}: not a readable demonstration store ({exc})") from None
    with store:
        by: dict[tuple[str, str], int] = {}
        for e in store.episodes:
            key = (e["garment"], e["body_model"])
            by[key] = by.get(key, 0) + 1
        return DemoStoreInfo(path=path, n_episodes=len(store.episodes), data_hash=store.data_hash(),
                             by_scene=dict(sorted(by.items())))  # fmt: skip


def demo_store_error(exc: BaseException) -> StateError | None:
    """The app's error for a demonstration store another process is writing; None for anything else."""
    from policies.dataset import StoreLockedError

    return StateError(str(exc)) if isinstance(exc, StoreLockedError) else None


def check_demo_store_path(out: Path) -> None:
    """Refuse an --out that cannot be a demonstration store, before the simulator is started."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; a demonstration store is a folder: choose a new --out")
    if out.is_dir() and not (out / "index.json").is_file() and any(out.iterdir()):
        raise UserError(f"{out} exists and is not a demonstration store; choose a new --out")
    parent = next((p for p in (out, *out.parents) if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise UserError(f"--out {out}: {parent} is a file, not a folder")
    if parent is not None and not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"--out {out}: {parent} cannot be written (permissions or a read-only file system)")


# ---------------------------------------------------------------------------------------------------------------
# The recorder core both recorders run on: the world and the store, the episode's scene, its steps and its end


@contextmanager
def _recording(out: Path, *, tier: str, seed: int, store_images: bool, num_points: int) -> Iterator[tuple]:
    """The simulated world and the open episode store a recording writes into, as ``(world, store)``: the world
    reset once (its camera gives a new store its settings), the store at ``out`` appended to or created. A
    store another process holds is a StateError; one whose index or attributes do not parse a UserError."""
    from hardware.sim.world import PyBulletWorld, WorldConfig, WorldSetup
    from policies.dataset import DemoStore, StoreLockedError

    with PyBulletWorld(WorldConfig(tier=tier)) as world:
        world.reset(seed, WorldSetup())
        if (out / "index.json").exists():
            try:
                store = DemoStore.open(out, mode="a")
            except StoreLockedError as exc:
                raise StateError(str(exc)) from None
            except ValueError as exc:  # an index or attributes that do not parse: not ours to append to
                raise UserError(f"{out} cannot be appended to: {exc}") from None
        else:
            store = DemoStore.create(
                out, store_settings(world, store_images=store_images, num_points=num_points)
            )
        with store:
            yield world, store


def _scene(k: int) -> tuple[str, str]:
    """The garment and body model of a recording's k-th attempt: cycled so every combination is covered."""
    return V.GARMENTS[k % len(V.GARMENTS)], V.BODY_MODELS[(k // len(V.GARMENTS)) % len(V.BODY_MODELS)]


def _end_episode(summary: DemoSummary, writer: Any, reason: str, keep: bool, outcome: dict[str, Any]) -> None:
    """Tally how the episode ended, then keep it (``outcome`` written with it) or discard it."""
    summary.reasons[reason] = summary.reasons.get(reason, 0) + 1
    summary.last_reason = reason
    if keep:
        summary.steps += writer.n_steps
        writer.end(outcome)
        summary.kept += 1
    else:
        writer.discard()
        summary.discarded += 1


# ---------------------------------------------------------------------------------------------------------------
# The simulator's experts (scripted, DART, exploratory)


@dataclass(frozen=True, kw_only=True)
class _SimRequest:
    """A scripted recording's arguments, checked: what it records and how much."""

    out: Path
    episodes: int
    teleop: str
    max_steps: int
    num_points: int
    shoulder_box: (
        tuple[float, float] | None
    )  # (lo, hi) radians to draw the posture from; None: the whole range
    elbow_box: tuple[float, float] | None

    @property
    def exploratory(self) -> bool:
        return self.teleop == "exploratory"


def _check_sim_request(
    out: Path,
    episodes: Any,
    *,
    seed: Any,
    teleop: str,
    max_steps: Any,
    num_points: Any,
    shoulder_deg,
    elbow_deg,
) -> _SimRequest:
    """Refuse bad arguments by name, before the simulator starts (in this order: the CLI's messages name the
    first one wrong)."""
    from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD

    episodes = whole("--episodes", episodes, lo=1)
    if teleop not in TELEOPS:
        raise UserError(f"--teleop: expected one of {TELEOPS}, got {teleop!r}")
    whole("--seed", seed, lo=0, hi=(2**63 - 1) // SEED_STRIDE - 1)  # episode seeds stay 64-bit
    exploratory = teleop == "exploratory"
    # None is "the default"; 0 is a value, and refused (never read as "no value given")
    max_steps = whole(
        "--max-steps",
        (EXPLORATORY_MAX_STEPS if exploratory else MAX_STEPS) if max_steps is None else max_steps,
        lo=1,
        hi=MAX_STEPS,
    )
    num_points = whole("--num-points", num_points, lo=16)
    out = Path(out)
    check_demo_store_path(out)
    return _SimRequest(
        out=out,
        episodes=episodes,
        teleop=teleop,
        max_steps=max_steps,
        num_points=num_points,
        shoulder_box=_posture_range("shoulder-deg", shoulder_deg, SHOULDER_RANGE_RAD),
        elbow_box=_posture_range("elbow-deg", elbow_deg, ELBOW_RANGE_RAD),
    )


def _posture_range(name: str, value, joint_range: tuple[float, float]) -> tuple[float, float] | None:
    """``value`` (lo, hi) degrees as radians, refused unless lo < hi within the joint's range; None: not asked."""
    import math

    import numpy as np

    if value is None:
        return None
    lo, hi = (float(v) for v in value)
    r_lo, r_hi = (math.degrees(v) for v in joint_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and r_lo - 1e-6 <= lo < hi <= r_hi + 1e-6):
        raise UserError(
            f"--{name}: expected LO,HI with {r_lo:g} <= LO < HI <= {r_hi:g} degrees, got {lo:g},{hi:g}"
        )
    return math.radians(lo), math.radians(hi)


@dataclass(frozen=True, kw_only=True)
class _SimEpisode:
    """One attempt of a scripted recording: its scene and the world it is recorded in, drawn from its seed."""

    seed: int
    garment: str
    body: str
    setup: Any  # hardware.sim.world.WorldSetup
    rng: Any  # the episode's generator, left where the motion's draws left it: the expert's noise comes next


def _draw_episode(k: int, ep_seed: int, req: _SimRequest) -> _SimEpisode:
    """Attempt k's garment and body (cycled), its motion (an exploratory episode's, at a drawn share) and its
    posture (left to the world's draw from the seed, or drawn within the sub-ranges asked for)."""
    import numpy as np

    from hardware.sim.motions import MotionSpec
    from hardware.sim.world import WorldSetup

    garment, body = _scene(k)
    rng = np.random.default_rng(ep_seed)
    motion, onset = MotionSpec(pattern="static"), None
    if req.exploratory and rng.random() < EXPLORATORY_MOTION_SHARE:
        pattern = V.CANONICAL_MOTIONS[int(rng.integers(len(V.CANONICAL_MOTIONS)))]
        motion = MotionSpec(pattern=pattern, speed_rad_s=1.0, seed=int(rng.integers(1 << 30)))
        # started at a drawn time, inserted or not: an exploratory episode may never insert, and a motion started
        # only on insertion then never moved (Diff-MPC's model never saw one)
        onset = float(rng.uniform(*EXPLORATORY_MOTION_ONSET_S))
    # posture left to the seed: uniformly within the 45 degree shoulder and elbow ranges, or within the sub-ranges
    # asked for (drawn from a stream of their own: the expert's stays as it was)
    posture = {}
    if req.shoulder_box or req.elbow_box:
        box_rng = np.random.default_rng([ep_seed, 1])
        if req.shoulder_box:
            posture["shoulder_rad"] = float(box_rng.uniform(*req.shoulder_box))
        if req.elbow_box:
            posture["elbow_rad"] = float(box_rng.uniform(*req.elbow_box))
    setup = WorldSetup(garment=garment, body_model=body, motion=motion, motion_onset_s=onset, **posture)
    return _SimEpisode(seed=ep_seed, garment=garment, body=body, setup=setup, rng=rng)


def _make_expert(teleop: str, rng: Any) -> Any:
    from hardware.sim.expert import DARTExpert, ExploratoryExpert, ScriptedExpert

    if teleop == "exploratory":
        return ExploratoryExpert(rng)
    return DARTExpert(rng) if teleop == "dart" else ScriptedExpert()


def _reset_or_count(world: Any, ep: _SimEpisode, summary: DemoSummary, episodes: int) -> bool:
    """Reset the world for the episode; False (counted as a discarded fault) when its scenario cannot be built,
    and an error once too many could not."""
    try:
        world.reset(ep.seed, ep.setup)
    except RuntimeError as exc:  # e.g. no IK solution for this posture's start pose
        summary.reasons["scenario_unreachable"] = summary.reasons.get("scenario_unreachable", 0) + 1
        summary.discarded += 1
        summary.faults += 1
        if summary.faults > episodes // 10 + 5:
            raise RuntimeError(f"{summary.faults} scenarios failed to build; last: {exc}") from exc
        return False
    return True


def _expert_episode(world: Any, expert: Any, writer: Any, max_steps: int, *, store_images: bool):
    """Drive one episode with the expert, each step recorded: returns why it ended, the final ground truth and
    the highest dressing ratio it reached."""
    reason = "step_cap"
    gt = world.ground_truth.get()
    peak_ratio = 0.0
    for _ in range(max_steps):
        frame = world.camera.get_frame()
        state = world.robot.get_state()
        action = expert.act(state, world.participant.landmarks())
        # DART executes a noisy target and labels the step with the clean one
        target, label = action if isinstance(action, tuple) else (action, action)
        _add_step(writer, frame, state, label, gt, store_images=store_images)
        world.robot.send_pose_target(target)
        fault = world.step()
        gt = world.ground_truth.get()
        peak_ratio = max(peak_ratio, gt.dressing_ratio)
        ended = _world_end(fault, gt)
        if ended is not None:
            reason = ended
            break
    return reason, gt, peak_ratio


def record_sim_demos(
    out: Path,
    episodes: int,
    *,
    seed: int = 0,
    tier: str = "fast",
    store_images: bool = True,
    operator: str | None = None,
    teleop: str = "scripted",
    max_steps: int | None = None,
    num_points: int = 1024,
    shoulder_deg: tuple[float, float] | None = None,
    elbow_deg: tuple[float, float] | None = None,
    progress: Callable[[DemoSummary], None] | None = None,
) -> DemoSummary:
    """Record `episodes` episodes into the store at `out` (created or appended): successful scripted-expert
    demonstrations (``teleop="scripted"``) or exploratory trajectories, every one kept (``"exploratory"``).
    ``num_points``: the cloud size the store keeps (after crop + FPS). ``shoulder_deg`` / ``elbow_deg``:
    (lo, hi) joint angles in degrees to draw the postures from, inside the joints' ranges (targeted
    collection where a policy is weak); default: the whole range."""
    req = _check_sim_request(out, episodes, seed=seed, teleop=teleop, max_steps=max_steps, num_points=num_points,
                             shoulder_deg=shoulder_deg, elbow_deg=elbow_deg)  # fmt: skip
    operator = operator or f"{teleop}-expert ({getpass.getuser()})"
    summary = DemoSummary()
    t0 = time.perf_counter()
    opened = _recording(req.out, tier=tier, seed=seed, store_images=store_images, num_points=req.num_points)
    with opened as (world, store):
        # Appending with the same seed continues its sequence of episode seeds instead of repeating it.
        base = seed * SEED_STRIDE
        offsets = (int(e["outcome"].get("seed", -1)) - base for e in store.episodes)
        attempt = 1 + max((o for o in offsets if 0 <= o < SEED_STRIDE), default=-1)
        if progress is not None:
            progress(summary)  # the store is open and the arguments were good: show the bar at 0
        while summary.kept < req.episodes:
            ep = _draw_episode(attempt, base + attempt, req)
            attempt += 1
            if not _reset_or_count(world, ep, summary, req.episodes):
                continue
            expert = _make_expert(teleop, ep.rng)
            writer = store.begin_episode(
                _episode_info(ep.garment, ep.body, world.participant.landmarks(), ep.seed, operator)
            )
            reason, gt, peak_ratio = _expert_episode(
                world, expert, writer, req.max_steps, store_images=store_images
            )
            keep = reason != "simulator_fault" if req.exploratory else reason == "dressing_complete"
            outcome = {
                "dressing_ratio": float(gt.dressing_ratio),
                "max_dressing_ratio": float(peak_ratio),
                "insertion_success": bool(gt.insertion_success),
                "termination_reason": reason,
                "seed": ep.seed,
                "tier": tier,
                "teleop": teleop,
                "motion": ep.setup.motion.pattern,
                "misaligned": bool(getattr(expert, "misaligned", False)),
            }
            kept = keep and (req.exploratory or gt.insertion_success)
            _end_episode(summary, writer, reason, kept, outcome)
            if not kept:
                summary.faults += reason == "simulator_fault"
                if summary.discarded > 3 * req.episodes + 10:
                    raise RuntimeError(
                        f"the scripted expert failed {summary.discarded} times for {summary.kept} kept "
                        f"episodes ({summary.reasons}); the simulator or the expert is broken"
                    )
            if progress is not None:
                progress(summary)
        summary.data_hash = store.data_hash()
    summary.wall_s = time.perf_counter() - t0
    return summary


# ---------------------------------------------------------------------------------------------------------------
# Live teleoperation of the simulated robot (the paper's 180 demonstrations were collected this way)

LIVE_TELEOPS = ("spacemouse", "keyboard")
BUTTON_DONE, BUTTON_DISCARD, BUTTON_QUIT = 0, 1, 2  # SpaceMouse: left / right button; both at once: quit


@dataclass(frozen=True, kw_only=True)
class TeleopScales:
    """Full deflection -> these TCP speeds (the lab's [spacemouse] settings on the rig)."""

    linear_scale_mps: float = 0.10
    angular_scale_rad_s: float = 0.5


def twist_target(T_base_tcp, twist, dt_s: float, scales: TeleopScales):
    """The TCP target a base-frame twist in [-1, 1] asks for over one control period (translation added in the
    base frame, rotation applied about the TCP's position in the base frame). (4, 4)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    twist = np.asarray(twist, dtype=float)
    T = np.array(T_base_tcp, dtype=float)
    out = np.eye(4)
    out[:3, 3] = T[:3, 3] + twist[:3] * scales.linear_scale_mps * dt_s
    out[:3, :3] = Rotation.from_rotvec(twist[3:] * scales.angular_scale_rad_s * dt_s).as_matrix() @ T[:3, :3]
    return out


class LiveView:
    """What the operator looks at: the rendered camera frame, in a window where a display exists, else written
    to ``path`` (open it in an image viewer that reloads) about twice a second."""

    def __init__(self, path: Path, *, every_s: float = 0.5, window: bool = True) -> None:
        self.path, self.every_s = path, every_s
        self._t = 0.0
        self._window = None
        # window=False: the file only (a terminal app records from a worker thread, where no GUI may open)
        if window and (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            try:
                import matplotlib.pyplot as plt

                plt.ion()
                _fig, ax = plt.subplots(num="studyapp demos: camera")
                ax.set_axis_off()
                self._window = (plt, ax, None)
            except Exception:  # no GUI backend: fall back to the file
                self._window = None

    def show(self, rgb, text: str) -> None:
        now = time.monotonic()
        if rgb is None or now - self._t < self.every_s:
            return
        self._t = now
        if self._window is not None:
            plt, ax, im = self._window
            if im is None:
                im = ax.imshow(rgb)
                self._window = (plt, ax, im)
            else:
                im.set_data(rgb)
            ax.set_title(text)
            plt.pause(0.001)
        else:
            import matplotlib.image

            matplotlib.image.imsave(self.path, rgb)


class TeleopControl:
    """The operator's requests to a live recording, from another thread (the terminal app's keys); the loop
    takes at most one at each control step. ``done`` ends the episode (kept when the sleeve is on, as the done
    button), ``drop`` discards it (the discard button), ``redo`` discards it and starts the same scenario again,
    ``stop`` ends the session (the episode under way is discarded; it stays requested once asked)."""

    REQUESTS = ("done", "drop", "redo", "stop")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: str | None = None
        self._stop = threading.Event()

    def request(self, what: str) -> None:
        if what not in self.REQUESTS:
            raise ValueError(f"request: expected one of {self.REQUESTS}, got {what!r}")
        with self._lock:
            self._pending = what
        if what == "stop":
            self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def take(self) -> str | None:
        """The pending request (then cleared), ``"stop"`` for good once the session was asked to stop."""
        with self._lock:
            what, self._pending = self._pending, None
        return "stop" if self._stop.is_set() else what


@dataclass(frozen=True, kw_only=True)
class TeleopStep:
    """One control step of a live recording as the operator sees it (``step`` 0: the episode has begun)."""

    episode: int  # 1-based count of this session's episodes, kept, discarded and re-recorded alike
    garment: str
    body_model: str
    seed: int
    step: int  # steps recorded in this episode
    duration_s: float  # the episode's recorded length: steps x the control period
    twist: Any  # (6,) the device's twist, [-1, 1]
    buttons: tuple[bool, ...]
    dressing_ratio: float
    kept: int
    discarded: int


def make_live_teleop(teleop: str, lab=None):  # -> (hardware.contracts.Teleop, TeleopScales)
    """The device for ``--teleop spacemouse|keyboard`` (the same adapters as on the rig)."""
    if teleop == "spacemouse":
        from hardware.real.spacemouse import SpaceMouseConfig, SpaceMouseTeleop

        cfg = lab.spacemouse_config() if lab is not None else SpaceMouseConfig()
        scales = (
            TeleopScales(
                linear_scale_mps=lab.spacemouse.linear_scale_mps,
                angular_scale_rad_s=lab.spacemouse.angular_scale_rad_s,
            )
            if lab is not None
            else TeleopScales()
        )
        return SpaceMouseTeleop(cfg), scales
    if teleop == "keyboard":
        from hardware.real.keyboard import KeyboardTeleop

        return KeyboardTeleop(), TeleopScales()
    raise UserError(f"--teleop: expected one of {LIVE_TELEOPS}, got {teleop!r}")


def check_teleop_request(out: Path, episodes: Any, max_steps: Any) -> tuple[int, int]:
    """What a live recording refuses before it starts (the CLI and the app's form ask the same): the episodes
    to keep and the step cap, as whole numbers, and a store path that is, or can become, a store."""
    episodes = whole("--episodes", episodes, lo=1)
    max_steps = whole("--max-steps", MAX_STEPS if max_steps is None else max_steps, lo=1, hi=MAX_STEPS)
    check_demo_store_path(Path(out))
    return episodes, max_steps


@contextmanager
def _connected(device: Any, teleop: str) -> Iterator[None]:
    """The operator's device, connected for the session and disconnected on every way out; one that will not
    connect is a StateError (with the keyboard suggested in the SpaceMouse's place)."""
    from hardware.contracts import DeviceError

    try:
        device.connect()
    except DeviceError as exc:
        hint = "; try --teleop keyboard" if teleop == "spacemouse" else ""
        raise StateError(f"{exc}{hint}") from None
    try:
        yield
    finally:
        device.disconnect()


class _Buttons:
    """The operator's requests at one control step, from the device's buttons (acted on as presses, so a held
    button or a lost release repeats nothing) and from ``control`` (another thread's)."""

    def __init__(self, control: TeleopControl | None) -> None:
        self.control = control
        self.pressed: tuple[bool, ...] = ()

    def ending(self, buttons: tuple[bool, ...], dressed: bool) -> str | None:
        """Why the operator ends the episode at this step (``operator_quit`` ends the session), or None."""
        edges = [b and not (i < len(self.pressed) and self.pressed[i]) for i, b in enumerate(buttons)]
        self.pressed = buttons
        both = len(buttons) > 1 and all(buttons[:2])
        asked = self.control.take() if self.control is not None else None
        if asked == "stop" or both or (len(edges) > BUTTON_QUIT and edges[BUTTON_QUIT]):
            return "operator_quit"
        if asked == "redo":
            return "operator_redo"
        if asked == "drop" or (len(edges) > BUTTON_DISCARD and edges[BUTTON_DISCARD]):
            return "operator_discard"
        if asked == "done" or (edges and edges[BUTTON_DONE]):
            return "dressing_complete" if dressed else "operator_done"
        return None


def _teleop_episode(
    world: Any,
    device: Any,
    writer: Any,
    scales: TeleopScales,
    *,
    max_steps: int,
    store_images: bool,
    realtime: bool,
    control: TeleopControl | None,
    view: LiveView | None,
    title: str,
    shown: Callable[..., None] | None,
):
    """One live episode: each step the camera frame and the robot state are recorded with the target the
    operator's twist asks for, the target is sent, the world steps and (``realtime``) the loop waits out the
    control period. Returns why it ended and the final ground truth. ``shown(step=..., ...)`` tells the operator
    each step (``on_step``, the episode's fields already given)."""
    import numpy as np

    dt = world.config.control_dt_s
    reason, buttons = "step_cap", _Buttons(control)
    gt = world.ground_truth.get()
    if shown is not None:
        shown(step=0, duration_s=0.0, twist=np.zeros(6), buttons=(), dressing_ratio=float(gt.dressing_ratio))
    for _ in range(max_steps):
        t_step = time.monotonic()
        if world.participant.is_moving:  # the static-arm rule: demonstrations hold the arm still
            raise RuntimeError("the participant's arm moved during a demonstration")
        frame = world.camera.get_frame()
        state = world.robot.get_state()
        cmd = device.get_state()
        asked = buttons.ending(cmd.buttons, gt.dressing_ratio >= COMPLETE_RATIO)
        if asked is not None:
            reason = asked
            break
        target = twist_target(state.T_base_tcp, cmd.twist, dt, scales)
        _add_step(writer, frame, state, target, gt, store_images=store_images)
        world.robot.send_pose_target(target)
        fault = world.step()
        gt = world.ground_truth.get()
        if view is not None:
            view.show(frame.rgb, f"{title}: {gt.dressing_ratio:.0%}")
        if shown is not None:
            shown(step=writer.n_steps, duration_s=writer.n_steps * dt, twist=cmd.twist, buttons=tuple(cmd.buttons),
                  dressing_ratio=float(gt.dressing_ratio))  # fmt: skip
        ended = _world_end(fault, gt)
        if ended is not None:
            reason = ended
            break
        if realtime:
            time.sleep(max(0.0, dt - (time.monotonic() - t_step)))
    return reason, gt


def _reporter(on_step: Callable[[TeleopStep], None] | None, summary: DemoSummary, **episode: Any):
    """What ``_teleop_episode`` calls to show each step (``shown(step=..., ...)``): ``on_step`` given the
    episode's fields and the session's counts as they are then; None without an ``on_step``."""
    if on_step is None:
        return None

    def shown(**step: Any) -> None:
        on_step(TeleopStep(**episode, **step, kept=summary.kept, discarded=summary.discarded))

    return shown


def record_teleop_demos(
    out: Path,
    episodes: int,
    *,
    teleop: str = "spacemouse",
    device=None,
    scales: TeleopScales | None = None,
    lab=None,
    seed: int = 0,
    tier: str = "fast",
    store_images: bool = True,
    operator: str | None = None,
    max_steps: int | None = None,
    num_points: int = 1024,
    realtime: bool = True,
    view: LiveView | None = None,
    progress: Callable[[DemoSummary], None] | None = None,
    control: TeleopControl | None = None,
    on_step: Callable[[TeleopStep], None] | None = None,
) -> DemoSummary:
    """A person drives the simulated robot live with the SpaceMouse or the keyboard; the same store, episode
    rule and static arm as the scripted recordings. Each step: the camera frame and the robot state are
    recorded with the target the operator's twist asks for (the label), the target is sent, the world steps,
    and (``realtime``) the loop waits out the control period. An episode ends kept when the sleeve is on (or on
    the *done* button if the ground truth says dressed), discarded on an invalid contact, the *discard* button
    or the step cap; the *quit* button (keyboard q, or both SpaceMouse buttons) ends the session.

    ``control`` takes the same requests from another thread (and *redo*: the same scenario again); ``on_step``
    is called on this thread after each step (and as each episode begins) with what the operator should see:
    keep it short, the control period is waiting."""
    from hardware.sim.world import WorldSetup

    episodes, max_steps = check_teleop_request(out, episodes, max_steps)
    num_points = whole("--num-points", num_points, lo=16)
    out = Path(out)
    if device is None:
        device, default_scales = make_live_teleop(teleop, lab)
        scales = scales or default_scales
    scales = scales or TeleopScales()
    operator = operator or f"{teleop} ({getpass.getuser()})"
    summary = DemoSummary()
    t0 = time.perf_counter()
    opened = _recording(out, tier=tier, seed=seed, store_images=store_images, num_points=num_points)
    with _connected(device, teleop), opened as (world, store):
        view = view if view is not None else (LiveView(out / "live_view.png") if realtime else None)
        attempt, n_episode, quit_ = len(store.episodes), 0, False
        while summary.kept < episodes and not quit_ and not (control is not None and control.stopped):
            k, attempt, n_episode = attempt, attempt + 1, n_episode + 1
            garment, body = _scene(k)
            ep_seed = seed * SEED_STRIDE + k
            world.reset(ep_seed, WorldSetup(garment=garment, body_model=body))
            writer = store.begin_episode(
                _episode_info(garment, body, world.participant.landmarks(), ep_seed, operator)
            )
            shown = _reporter(
                on_step, summary, episode=n_episode, garment=garment, body_model=body, seed=ep_seed
            )
            reason, gt = _teleop_episode(world, device, writer, scales, max_steps=max_steps,
                                         store_images=store_images, realtime=realtime, control=control, view=view,
                                         title=f"{garment} on {body}", shown=shown)  # fmt: skip
            quit_ = reason == "operator_quit"
            if reason == "operator_redo":
                attempt = k  # the same garment, body and posture once more
            keep = reason == "dressing_complete" and gt.insertion_success and writer.n_steps > 0
            outcome = {"dressing_ratio": float(gt.dressing_ratio), "insertion_success": True,
                       "termination_reason": reason, "seed": ep_seed, "tier": tier, "teleop": teleop,
                       "motion": "static"}  # fmt: skip
            _end_episode(summary, writer, reason, keep, outcome)
            if progress is not None:
                progress(summary)
        summary.data_hash = store.data_hash()
    summary.wall_s = time.perf_counter() - t0
    return summary
