"""Demonstration episode store (zarr, the convention of diffusion_policy and DP3), crash-safe per episode.

Layout of a store folder::

    zarr.json            root group; attrs hold the format, crop box, camera extrinsics, preprocessing
    index.json           the authoritative list of finished episodes, rewritten atomically
    episodes/ep_000012/  one group per finished episode: arrays + attrs (garment, body model, ...)
    tmp/                 episodes being written; never read, swept on the next open for writing

diffusion_policy keeps one concatenated ``data/`` array with ``meta/episode_ends``; appending in place there
means a crash mid-append can damage what came before. Here an episode is written whole into ``tmp/``,
fsynced, renamed into ``episodes/`` (atomic on POSIX) and only then listed in a new ``index.json``
(written to a temporary file and ``os.replace``d). A crash at any point leaves every earlier episode
intact; an unlisted directory is an unfinished episode. :meth:`DemoStore.concatenated` gives the
diffusion_policy view (arrays + ``episode_ends``) for training.

Per step: ``cloud_base`` (N, 3) float32 (cropped and farthest-point sampled in the robot base frame by
:func:`policies.preprocess.sample_points_base`, the same path run time uses), ``ee_pose`` (9,) and
``action`` (9,) as [x, y, z, rot6d] in the base frame, ``timestamp_s`` and optionally ``image`` (H, W, 3)
uint8. Action t is the end-effector target commanded at timestamp t, after observation t.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policies.preprocess import POSE_DIM, PreprocessConfig, pose_to_vec9, sample_points_base

STORE_FORMAT = "studyapp.demos/1"
SOURCES = ("sim", "real")
STEP_ARRAYS = ("cloud_base", "ee_pose", "action", "timestamp_s")
# Optional per-step scalars (the simulator's progress, contact and force for model-based training) are stored
# as arrays named SIGNAL_PREFIX + name; an episode gives the same signals at every step or none.
SIGNAL_PREFIX = "signal_"


@dataclass(frozen=True, kw_only=True)
class StoreSettings:
    """What the data was recorded with; changing any of it means retraining, so it lives beside the data."""

    preprocess: PreprocessConfig
    T_base_camera: tuple[tuple[float, ...], ...]  # 4x4 camera extrinsics in the robot base frame
    control_hz: float = 15.0
    camera: dict[str, Any] = field(default_factory=dict)  # intrinsics, image size, renderer: free-form

    def __post_init__(self) -> None:
        T = np.asarray(self.T_base_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_base_camera: expected a finite (4, 4) matrix, got shape {T.shape}")
        object.__setattr__(self, "T_base_camera", tuple(tuple(float(v) for v in row) for row in T))
        if not self.control_hz > 0:
            raise ValueError(f"control_hz: expected > 0, got {self.control_hz}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "preprocess": self.preprocess.to_dict(),
            "T_base_camera": [list(r) for r in self.T_base_camera],
            "control_hz": self.control_hz,
            "camera": dict(self.camera),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StoreSettings:
        return cls(
            preprocess=PreprocessConfig.from_dict(data["preprocess"]),
            T_base_camera=tuple(tuple(r) for r in data["T_base_camera"]),
            control_hz=float(data["control_hz"]),
            camera=dict(data.get("camera", {})),
        )


@dataclass(frozen=True, kw_only=True)
class EpisodeInfo:
    """Per-episode facts. ``arm_config`` holds the arm posture (e.g. shoulder_rad, elbow_rad)."""

    garment: str
    body_model: str
    arm_config: dict[str, float]
    source: str
    operator: str

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        for name in ("garment", "body_model", "operator"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"{name}: expected a non-empty string, got {getattr(self, name)!r}")
        object.__setattr__(self, "arm_config", {str(k): float(v) for k, v in self.arm_config.items()})


@dataclass(frozen=True)
class Episode:
    id: str
    info: EpisodeInfo
    outcome: dict[str, Any]
    cloud_base: np.ndarray  # (T, N, 3) float32
    ee_pose: np.ndarray  # (T, 9)
    action: np.ndarray  # (T, 9)
    timestamp_s: np.ndarray  # (T,)
    image: np.ndarray | None  # (T, H, W, 3) uint8
    signals: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (T,) float32

    @property
    def n_steps(self) -> int:
        return int(self.timestamp_s.shape[0])


class StoreLockedError(RuntimeError):
    pass


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json_atomic(path: Path, payload: Any) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(payload, fh, indent=1, sort_keys=True)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(dirpath))


def _episode_digest(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class DemoStore:
    """An episode store folder. Open with :meth:`create` or :meth:`open`; one writer at a time (a lock
    file), any number of readers."""

    def __init__(self, path: Path, settings: StoreSettings, writable: bool, lock_fd: int | None) -> None:
        self.path = path
        self.settings = settings
        self.writable = writable
        self._lock_fd = lock_fd
        self._index = self._read_index()

    # ----------------------------------------------------------------------------- opening

    @classmethod
    def create(cls, path: str | os.PathLike[str], settings: StoreSettings) -> DemoStore:
        import zarr

        path = Path(path)
        if path.exists() and any(path.iterdir()):
            raise FileExistsError(f"{path} exists and is not empty; open it to append")
        path.mkdir(parents=True, exist_ok=True)
        root = zarr.open_group(str(path), mode="w")
        root.attrs.update({"format": STORE_FORMAT, "settings": settings.to_dict()})
        root.create_group("episodes")
        (path / "tmp").mkdir()
        _write_json_atomic(path / "index.json", {"format": STORE_FORMAT, "next_id": 0, "episodes": []})
        return cls.open(path, mode="a")

    @classmethod
    def open(cls, path: str | os.PathLike[str], mode: str = "r") -> DemoStore:
        import zarr

        path = Path(path)
        if mode not in ("r", "a"):
            raise ValueError(f"mode: expected 'r' or 'a', got {mode!r}")
        if not (path / "index.json").is_file():
            raise FileNotFoundError(f"{path} is not a demonstration store (no index.json)")
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
        if attrs.get("format") != STORE_FORMAT:
            raise ValueError(
                f"{path}: unknown store format {attrs.get('format')!r}, expected {STORE_FORMAT!r}"
            )
        settings = StoreSettings.from_dict(attrs["settings"])
        lock_fd = None
        if mode == "a":
            import fcntl

            lock_fd = os.open(path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(lock_fd)
                raise StoreLockedError(f"{path} is open for writing by another process") from None
        try:
            store = cls(path, settings, writable=mode == "a", lock_fd=lock_fd)
            if store.writable:
                store._sweep()
        except BaseException:  # an index that does not parse: the lock is not kept by a store never returned
            if lock_fd is not None:
                os.close(lock_fd)
            raise
        return store

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None
        self.writable = False

    def __enter__(self) -> DemoStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read_index(self) -> dict[str, Any]:
        with open(self.path / "index.json", encoding="utf-8") as fh:
            return json.load(fh)

    def _sweep(self) -> None:
        """Remove what a crash left behind: unfinished episodes in tmp/ and unlisted episode folders."""
        listed = {e["id"] for e in self._index["episodes"]}
        tmp = self.path / "tmp"
        tmp.mkdir(exist_ok=True)
        for child in tmp.iterdir():
            shutil.rmtree(child, ignore_errors=True)
        for child in (self.path / "episodes").iterdir():
            if child.is_dir() and child.name not in listed:
                shutil.rmtree(child, ignore_errors=True)

    # ----------------------------------------------------------------------------- reading

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """Index records (id, n_steps, garment, body_model, arm_config, source, operator, outcome, sha256)."""
        return [dict(e) for e in self._index["episodes"]]

    def __len__(self) -> int:
        return len(self._index["episodes"])

    def refresh(self) -> None:
        self._index = self._read_index()

    def read_episode(self, episode_id: str) -> Episode:
        import zarr

        record = self._record(episode_id)
        group = zarr.open_group(str(self.path / "episodes" / episode_id), mode="r")
        arrays = {name: np.asarray(group[name][:]) for name in group.array_keys()}
        info = EpisodeInfo(
            **{k: record[k] for k in ("garment", "body_model", "arm_config", "source", "operator")}
        )
        return Episode(
            id=episode_id,
            info=info,
            outcome=dict(record["outcome"]),
            cloud_base=arrays["cloud_base"],
            ee_pose=arrays["ee_pose"],
            action=arrays["action"],
            timestamp_s=arrays["timestamp_s"],
            image=arrays.get("image"),
            signals={
                name[len(SIGNAL_PREFIX) :]: a for name, a in arrays.items() if name.startswith(SIGNAL_PREFIX)
            },
        )

    def iter_episodes(self) -> Iterator[Episode]:
        for record in self._index["episodes"]:
            yield self.read_episode(record["id"])

    def _record(self, episode_id: str) -> dict[str, Any]:
        for record in self._index["episodes"]:
            if record["id"] == episode_id:
                return record
        raise KeyError(f"no episode {episode_id!r} in {self.path}")

    def data_hash(self) -> str:
        """sha256 over the settings and every listed episode's content digest, in index order."""
        h = hashlib.sha256(json.dumps(self.settings.to_dict(), sort_keys=True).encode())
        for record in self._index["episodes"]:
            h.update(record["sha256"].encode())
        return h.hexdigest()

    def verify(self) -> list[str]:
        """Ids whose stored arrays no longer match the digest recorded when they were written."""
        bad = []
        for record in self._index["episodes"]:
            ep = self.read_episode(record["id"])
            if _episode_digest(_episode_arrays(ep), _episode_meta(record)) != record["sha256"]:
                bad.append(record["id"])
        return bad

    def concatenated(self) -> dict[str, np.ndarray]:
        """diffusion_policy's ReplayBuffer view: every step array concatenated, plus ``episode_ends``."""
        episodes = list(self.iter_episodes())
        if not episodes:
            raise ValueError(f"{self.path} holds no episodes")
        out = {name: np.concatenate([getattr(e, name) for e in episodes]) for name in STEP_ARRAYS}
        if all(e.image is not None for e in episodes):
            out["image"] = np.concatenate([e.image for e in episodes])  # type: ignore[misc]
        for name in set.intersection(*(set(e.signals) for e in episodes)):
            out[SIGNAL_PREFIX + name] = np.concatenate([e.signals[name] for e in episodes])
        out["episode_ends"] = np.cumsum([e.n_steps for e in episodes])
        return out

    # ----------------------------------------------------------------------------- writing

    def _require_writable(self) -> None:
        if not self.writable:
            raise PermissionError(f"{self.path} is open read-only")

    def begin_episode(self, info: EpisodeInfo, *, replaces: str | None = None) -> EpisodeWriter:
        """Start recording; nothing is visible until :meth:`EpisodeWriter.end`. ``replaces`` names an
        episode this one re-records: the swap happens in the same atomic index write."""
        self._require_writable()
        if replaces is not None:
            self._record(replaces)
        return EpisodeWriter(self, info, replaces)

    def drop_episode(self, episode_id: str) -> None:
        self._require_writable()
        self._record(episode_id)
        index = dict(self._index)
        index["episodes"] = [e for e in index["episodes"] if e["id"] != episode_id]
        _write_json_atomic(self.path / "index.json", index)
        self._index = index
        shutil.rmtree(self.path / "episodes" / episode_id, ignore_errors=True)

    def _commit(self, writer: EpisodeWriter, outcome: dict[str, Any]) -> dict[str, Any]:
        import zarr

        episode_id = f"ep_{self._index['next_id']:06d}"
        arrays = writer.arrays()
        n_steps = int(arrays["timestamp_s"].shape[0])
        info = dataclasses.asdict(writer.info)
        record: dict[str, Any] = {
            "id": episode_id,
            "n_steps": n_steps,
            **info,
            "outcome": json.loads(json.dumps(outcome)),  # JSON-able or fail now, not at read time
            "created_unix_s": time.time(),
        }
        record["sha256"] = _episode_digest(arrays, _episode_meta(record))
        tmp = self.path / "tmp" / f"{episode_id}-{uuid.uuid4().hex[:8]}"
        group = zarr.open_group(str(tmp), mode="w")
        group.attrs.update({k: v for k, v in record.items() if k != "created_unix_s"})
        for name, data in arrays.items():
            chunks = (min(n_steps, 64), *data.shape[1:]) if name != "image" else (1, *data.shape[1:])
            group.create_array(name, data=data, chunks=chunks)
        _fsync_tree(tmp)
        final = self.path / "episodes" / episode_id
        os.rename(tmp, final)
        _fsync_dir(final.parent)
        index = dict(self._index)
        episodes = [e for e in index["episodes"] if e["id"] != writer.replaces]
        index["episodes"] = [*episodes, record]
        index["next_id"] = int(index["next_id"]) + 1
        _write_json_atomic(self.path / "index.json", index)
        self._index = index
        if writer.replaces is not None:
            shutil.rmtree(self.path / "episodes" / writer.replaces, ignore_errors=True)
        return dict(record)


def _episode_meta(record: dict[str, Any]) -> dict[str, Any]:
    keys = ("garment", "body_model", "arm_config", "source", "operator", "outcome", "n_steps")
    return {k: record[k] for k in keys}


def _episode_arrays(ep: Episode) -> dict[str, np.ndarray]:
    arrays = {name: getattr(ep, name) for name in STEP_ARRAYS}
    if ep.image is not None:
        arrays["image"] = ep.image
    arrays.update({SIGNAL_PREFIX + name: a for name, a in ep.signals.items()})
    return arrays


class EpisodeWriter:
    """Buffers one episode's steps in memory (an episode is at most a few hundred steps) and writes it
    whole at :meth:`end`. Used as a context manager, an exception discards the episode."""

    def __init__(self, store: DemoStore, info: EpisodeInfo, replaces: str | None) -> None:
        self.store, self.info, self.replaces = store, info, replaces
        self._steps: dict[str, list[np.ndarray]] = {name: [] for name in (*STEP_ARRAYS, "image")}
        self._signals: dict[str, list[float]] | None = None  # fixed by the first step
        self._open = True

    @property
    def n_steps(self) -> int:
        return len(self._steps["timestamp_s"])

    def add_step(
        self,
        *,
        points_base: np.ndarray,
        T_base_tcp: np.ndarray,
        T_base_target: np.ndarray,
        t_s: float,
        image: np.ndarray | None = None,
        signals: Mapping[str, float] | None = None,
    ) -> None:
        """One control step: the observed cloud (any size, base frame), the measured end-effector pose and
        the target commanded after seeing them (4x4 each), the observation time, optionally the RGB image
        and named scalar ``signals`` (e.g. the simulator's dressing ratio), the same names at every step."""
        if not self._open:
            raise RuntimeError("episode already ended or discarded")
        T_base_tcp, T_base_target = np.asarray(T_base_tcp), np.asarray(T_base_target)
        if T_base_tcp.shape != (4, 4) or T_base_target.shape != (4, 4):
            raise ValueError(f"poses: expected (4, 4), got {T_base_tcp.shape} and {T_base_target.shape}")
        if self._steps["timestamp_s"] and t_s <= float(self._steps["timestamp_s"][-1]):
            raise ValueError(f"t_s must increase: {t_s} after {float(self._steps['timestamp_s'][-1])}")
        if self.n_steps > 0 and (image is not None) != bool(self._steps["image"]):
            raise ValueError("image: give one at every step of an episode or at none")
        names = sorted(signals) if signals else []
        if self.n_steps > 0 and names != sorted(self._signals or {}):
            raise ValueError(f"signals: expected {sorted(self._signals or {})} at every step, got {names}")
        values = {}
        for name in names:
            if not name.isidentifier():
                raise ValueError(f"signals: {name!r} is not a valid name")
            value = float(signals[name])  # type: ignore[index]
            if not np.isfinite(value):
                raise ValueError(f"signals: {name} is {value}")
            values[name] = value
        self._steps["cloud_base"].append(sample_points_base(points_base, self.store.settings.preprocess))
        self._steps["ee_pose"].append(pose_to_vec9(T_base_tcp).astype(np.float32))
        self._steps["action"].append(pose_to_vec9(T_base_target).astype(np.float32))
        self._steps["timestamp_s"].append(np.float64(t_s))
        if image is not None:
            image = np.asarray(image)
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"image: expected (H, W, 3) uint8, got {image.shape} {image.dtype}")
            self._steps["image"].append(image)
        if self.n_steps == 1:
            self._signals = {name: [] for name in names}
        for name, value in values.items():
            self._signals[name].append(value)  # type: ignore[index]

    def arrays(self) -> dict[str, np.ndarray]:
        out = {
            "cloud_base": np.stack(self._steps["cloud_base"]).astype(np.float32),
            "ee_pose": np.stack(self._steps["ee_pose"]).reshape(-1, POSE_DIM),
            "action": np.stack(self._steps["action"]).reshape(-1, POSE_DIM),
            "timestamp_s": np.asarray(self._steps["timestamp_s"], dtype=np.float64),
        }
        if self._steps["image"]:
            out["image"] = np.stack(self._steps["image"])
        for name, values in (self._signals or {}).items():
            out[SIGNAL_PREFIX + name] = np.asarray(values, dtype=np.float32)
        return out

    def end(self, outcome: dict[str, Any]) -> dict[str, Any]:
        """Write the episode and list it; returns its index record. ``outcome`` e.g.
        {"dressing_ratio": 0.97, "insertion_success": True}."""
        if not self._open:
            raise RuntimeError("episode already ended or discarded")
        if self.n_steps == 0:
            raise ValueError("an episode needs at least one step")
        self._open = False
        return self.store._commit(self, outcome)

    def discard(self) -> None:
        self._open = False
        self._steps = {name: [] for name in self._steps}
        self._signals = None

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None or self._open:
            with contextlib.suppress(Exception):
                self.discard()
