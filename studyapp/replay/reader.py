"""A recording opened for replay: an index of its chunk files, chunks read on demand and cached, and its integrity.

Opening reads meta.json, events.jsonl, summary.json and, of each chunk, only its time column (an ``.npz`` is a zip:
one member is read without the others), so a long recording with clouds opens in milliseconds; a column or a
row is read when asked for. The recording is checked as ``studyapp verify`` checks it (its manifest, and the
sha256 the store recorded when given): sealed and matching, interrupted (no manifest: replayed up to its last
whole chunk, and said so), or failing verification (replayed all the same, with that warning). Nothing is
ever written.
"""

from __future__ import annotations

import json
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from studyapp.recording import MANIFEST, RAGGED, verify_recording

TIME_KEYS = ("t_s", "t_obs_s")  # a stream's time column: ticks and corrections by t_s, clouds by t_obs_s
CHUNK_CACHE = 8  # whole chunks kept in memory (a cloud chunk of 64 x 1024 points is 0.8 MB)
_UNREADABLE = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile)


class ReplayError(ValueError):
    """The folder cannot be replayed at all (no recording there, or not even its meta.json is readable)."""


Status = Literal["sealed", "interrupted", "failed"]


@dataclass(frozen=True, kw_only=True)
class Integrity:
    """How far the recording can be trusted: sealed and matching, interrupted, or failing verification."""

    status: Status
    detail: str  # one line a person reads

    @property
    def warning(self) -> str | None:
        """What a face must show beside the replay (None for a sealed recording that matches)."""
        if self.status == "sealed":
            return None
        head = "INTERRUPTED" if self.status == "interrupted" else "FAILS VERIFICATION"
        return f"{head}: {self.detail}"


@dataclass(frozen=True)
class Chunk:
    path: Path
    rows: int
    t_first: float
    t_last: float


class StreamIndex:
    """One stream's chunks in order, their row offsets and the stream's time column (read at open)."""

    def __init__(self, name: str, chunks: list[Chunk], keys: tuple[str, ...], ragged: frozenset[str],
                 time_key: str, times: np.ndarray, problem: str | None) -> None:  # fmt: skip
        self.name = name
        self.chunks = chunks
        self.keys = keys  # the row keys (a ragged key's lengths column aside)
        self.ragged = ragged  # keys whose rows differ in length in some chunk
        self.time_key = time_key
        self.times = times  # (N,) float
        self.offsets = np.cumsum([0] + [c.rows for c in chunks])  # (C + 1,)
        self.problem = problem  # a chunk that could not be read: the stream stops before it

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, row: int) -> tuple[int, int]:
        """(chunk number, row within it) of a row of the stream."""
        if not 0 <= row < len(self):
            raise IndexError(f"{self.name}: row {row} out of range 0..{len(self) - 1}")
        c = int(np.searchsorted(self.offsets, row, side="right") - 1)
        return c, row - int(self.offsets[c])

    def at_or_before(self, t_s: float) -> int | None:
        """The last row stamped at or before `t_s` (a tolerance of 1 µs), or None."""
        i = int(np.searchsorted(self.times, t_s + 1e-6, side="right")) - 1
        return i if i >= 0 else None


def _load_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _read_events(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """The events, and whether the file ended in a torn line (a kill mid-write: everything before is whole)."""
    if not path.exists():
        return [], False
    events = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            e = json.loads(line)
        except json.JSONDecodeError:
            return events, True
        if isinstance(e, dict) and isinstance(e.get("t_s"), int | float):
            events.append(e)
    return events, False


def _index_stream(folder: Path) -> StreamIndex | None:
    chunks: list[Chunk] = []
    times: list[np.ndarray] = []
    keys: tuple[str, ...] = ()
    ragged: set[str] = set()
    time_key = ""
    problem = None
    for f in sorted(folder.glob("*.npz")):
        try:
            with np.load(f) as z:
                names = z.files
                key = next((k for k in TIME_KEYS if k in names), None)
                if key is None:
                    raise KeyError(f"no time column ({' or '.join(TIME_KEYS)})")
                t = np.asarray(z[key], dtype=np.float64).reshape(-1)
        except _UNREADABLE as exc:
            problem = f"{folder.name}/{f.name} cannot be read ({type(exc).__name__}: {exc}); the stream stops before it"
            break
        if not keys:
            keys, time_key = tuple(k for k in names if not k.endswith(RAGGED)), key
        ragged.update(k.removesuffix(RAGGED) for k in names if k.endswith(RAGGED))
        if len(t):
            chunks.append(Chunk(f, len(t), float(t[0]), float(t[-1])))
            times.append(t)
    if not chunks and problem is None:
        return None
    return StreamIndex(folder.name, chunks, keys, frozenset(ragged), time_key,
                       np.concatenate(times) if times else np.zeros(0), problem)  # fmt: skip


def check_integrity(path: Path, *, expected_sha256: str | None = None, running: bool = False) -> Integrity:
    """The recording's state as ``studyapp verify`` judges it. ``expected_sha256`` is the checksum the store
    recorded when the attempt was sealed (None: the store holds none); ``running``: the store says the attempt is
    still running."""
    if not (path / MANIFEST).exists():
        if expected_sha256 is not None:
            return Integrity(status="failed", detail=f"no {MANIFEST}, but the store recorded this recording "
                             "as sealed: its manifest was removed")  # fmt: skip
        what = "still being recorded" if running else "not sealed"
        return Integrity(status="interrupted", detail=f"{what}; replayed up to its last whole chunk")
    try:
        total = verify_recording(path)
    except (ValueError, KeyError, TypeError) as exc:
        detail = str(exc).removeprefix(f"{path}: ")
        if not isinstance(exc, ValueError) or isinstance(exc, json.JSONDecodeError):
            detail = f"its {MANIFEST} is unreadable ({exc})"
        return Integrity(status="failed", detail=detail)
    if expected_sha256 is not None and total != expected_sha256:
        return Integrity(status="failed", detail="its manifest matches its files but not the checksum the "
                         "store recorded when the trial ended (the recording was rewritten since)")  # fmt: skip
    return Integrity(status="sealed", detail="sealed; every file matches its manifest")


class LazyRecording:
    """A recording folder, read on demand. ``column(stream, key)`` is a whole column (cached); ``value(stream,
    key, row)`` one row's value (its chunk read once and kept among the last few)."""

    def __init__(self, path: Path, *, expected_sha256: str | None = None, running: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise ReplayError(f"{self.path}: no recording there")
        problems: list[str] = []
        meta_file = self.path / "meta.json"
        if not any(self.path.iterdir()):
            raise ReplayError(f"{self.path}: the recording folder is empty")
        self.meta: dict[str, Any] = {}
        try:
            self.meta = _load_json(meta_file)
        except FileNotFoundError:
            problems.append("meta.json is missing")
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            problems.append(f"meta.json is unreadable ({exc})")
        self.events, self.torn_events = _read_events(self.path / "events.jsonl")
        summary = self.path / "summary.json"
        self.summary: dict[str, Any] | None = None
        try:
            self.summary = _load_json(summary) if summary.exists() else None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            problems.append(f"summary.json is unreadable ({exc})")
        self.streams: dict[str, StreamIndex] = {}
        for folder in sorted(p for p in self.path.iterdir() if p.is_dir()):
            s = _index_stream(folder)
            if s is not None:
                self.streams[s.name] = s
                if s.problem:
                    problems.append(s.problem)
        integrity = check_integrity(self.path, expected_sha256=expected_sha256, running=running)
        # A matching manifest and an unreadable file cannot both be; should it happen, it is said
        if problems and integrity.status == "sealed":
            integrity = Integrity(status="failed", detail="; ".join(problems))
        elif problems:
            integrity = Integrity(status=integrity.status, detail="; ".join([integrity.detail, *problems]))
        self.integrity = integrity
        self._columns: dict[tuple[str, str], Any] = {}
        self._chunks: OrderedDict[Path, dict[str, np.ndarray]] = OrderedDict()
        self.chunk_reads = 0  # whole chunks read so far (the bench and the tests count them)

    # -- reading ------------------------------------------------------------------------------------------------
    def has(self, stream: str, key: str) -> bool:
        s = self.streams.get(stream)
        return s is not None and key in s.keys

    def length(self, stream: str) -> int:
        s = self.streams.get(stream)
        return 0 if s is None else len(s)

    def times(self, stream: str) -> np.ndarray:
        s = self.streams.get(stream)
        return np.zeros(0) if s is None else s.times

    def column(self, stream: str, key: str) -> np.ndarray | list[np.ndarray] | None:
        """A whole column of a stream, or None when the stream or the key is not recorded. A ragged column (rows
        of different lengths) is a list of arrays."""
        return self.columns(stream, [key]).get(key)

    def columns(self, stream: str, keys: list[str]) -> dict[str, Any]:
        """Several whole columns of a stream, read in one pass over its chunks (cached); the keys the stream
        does not record are left out."""
        s = self.streams.get(stream)
        if s is None:
            return {}
        wanted = [k for k in keys if k in s.keys and (stream, k) not in self._columns]
        if wanted:
            parts: dict[str, list[Any]] = {k: [] for k in wanted}
            for c in s.chunks:
                with np.load(c.path) as z:
                    for k in wanted:
                        if k not in z.files:  # a key the later chunks lack: the column ends there
                            continue
                        lengths = z[f"{k}{RAGGED}"] if f"{k}{RAGGED}" in z.files else None
                        if k in s.ragged:
                            parts[k].extend(_split(z[k], lengths, c.rows))
                        else:
                            parts[k].append(z[k])
            for k in wanted:
                col: Any = parts[k] if k in s.ragged else np.concatenate(parts[k])
                if len(col) != len(s):  # rows that do not line up with the stream's time column: not usable
                    col = None
                self._columns[(stream, k)] = col
        return {k: self._columns[(stream, k)] for k in keys if self._columns.get((stream, k)) is not None}

    def value(self, stream: str, key: str, row: int) -> np.ndarray | None:
        """One row's value of a column (None when not recorded)."""
        if not self.has(stream, key):
            return None
        s = self.streams[stream]
        c, r = s.locate(row)
        chunk = self._chunk(s.chunks[c].path)
        if key not in chunk:  # a key that later chunks lack
            return None
        lengths = chunk.get(f"{key}{RAGGED}")
        if lengths is not None:
            return _split(chunk[key], lengths, s.chunks[c].rows)[r]
        return chunk[key][r]

    def _chunk(self, path: Path) -> dict[str, np.ndarray]:
        hit = self._chunks.get(path)
        if hit is not None:
            self._chunks.move_to_end(path)
            return hit
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        self.chunk_reads += 1
        self._chunks[path] = data
        while len(self._chunks) > CHUNK_CACHE:
            self._chunks.popitem(last=False)
        return data


def _split(values: np.ndarray, lengths: np.ndarray | None, rows: int) -> list[np.ndarray]:
    if lengths is None:
        return list(values) if len(values) == rows else [values]
    return np.split(values, np.cumsum(lengths)[:-1])
