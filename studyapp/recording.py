"""Per-attempt recordings, written incrementally while the trial runs and sealed with a checksum at the end.

Layout of ``recordings/<attempt>/``: ``meta.json``; ``events.jsonl`` (one JSON object a line, fsynced each
event); one folder per stream (``telemetry/``, ``clouds/``, ``adaptation/``, ...) of numbered ``.npz`` chunks,
each written to a temporary name, fsynced and renamed, so a kill leaves only whole chunks; ``MANIFEST.json``
(sha256 of every file and of the whole) written last. A recording without a manifest was interrupted; it is
still readable up to its last whole chunk.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

MANIFEST = "MANIFEST.json"
RAGGED = "__lengths"  # suffix of the per-row lengths of a ragged array in a chunk


def _fsync_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Recorder:
    """Append-only writer of one attempt's recording, called from one thread (the control loop).

    Full chunks are stacked, compressed and fsynced by a background writer thread, so a disk that stalls for a
    few milliseconds never delays a control tick; ``flush()`` waits until everything handed over is on disk.
    Events are written and fsynced at once (they are rare and must survive whatever comes next).
    """

    def __init__(self, path: Path, meta: Mapping[str, Any], *, chunk_rows: int = 64) -> None:
        import queue
        import threading

        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=False)
        self.chunk_rows = chunk_rows
        self._buffers: dict[str, list[dict[str, np.ndarray]]] = {}
        self._chunk_index: dict[str, int] = {}
        self._queue: queue.Queue[tuple[str, list[dict[str, np.ndarray]]] | None] = queue.Queue()
        self._writer_error: BaseException | None = None
        self._writer = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._writer.start()
        self._events = open(self.path / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self.closed = False
        _fsync_write(
            self.path / "meta.json", json.dumps(dict(meta), indent=2, sort_keys=True, default=str).encode()
        )

    def record(self, stream: str, **values: Any) -> None:
        """Buffer one row of `stream`; every row of a stream must have the same keys and shapes."""
        self._raise_writer_error()
        row = {k: np.array(v) for k, v in values.items()}  # a copy: the caller may reuse its arrays
        buf = self._buffers.setdefault(stream, [])
        if buf and buf[0].keys() != row.keys():
            raise ValueError(f"stream {stream!r}: row keys {sorted(row)} differ from {sorted(buf[0])}")
        buf.append(row)
        if len(buf) >= self.chunk_rows:
            self._flush(stream)

    def event(self, kind: str, t_s: float, **data: Any) -> None:
        line = json.dumps({"kind": kind, "t_s": t_s, "wall_time": time.time(), **data}, default=_json_default)
        self._events.write(line + "\n")
        self._events.flush()
        os.fsync(self._events.fileno())

    def _flush(self, stream: str) -> None:
        buf = self._buffers.get(stream)
        if not buf:
            return
        self._buffers[stream] = []
        self._queue.put((stream, buf))

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._writer_error is None:
                    self._write_chunk(*item)
            except BaseException as exc:  # reported to the control thread at its next call
                self._writer_error = exc
            finally:
                self._queue.task_done()

    def _raise_writer_error(self) -> None:
        if self._writer_error is not None:
            raise RuntimeError(
                f"recording {self.path}: writing failed: {self._writer_error}"
            ) from self._writer_error

    def _write_chunk(self, stream: str, buf: list[dict[str, np.ndarray]]) -> None:
        arrays: dict[str, np.ndarray] = {}
        for k in buf[0]:
            values = [r[k] for r in buf]
            if len({v.shape for v in values}) == 1:
                arrays[k] = np.stack(values)
            else:  # ragged rows (a cropped cloud's point count varies): concatenated, with each row's length
                arrays[k] = np.concatenate(
                    [v.reshape(-1, *v.shape[1:]) if v.ndim else v[None] for v in values]
                )
                arrays[f"{k}{RAGGED}"] = np.array([len(v) for v in values], dtype=np.int64)
        idx = self._chunk_index.get(stream, 0)
        folder = self.path / stream
        folder.mkdir(exist_ok=True)
        import io

        bio = io.BytesIO()
        np.savez(bio, **arrays)
        _fsync_write(folder / f"{idx:06d}.npz", bio.getvalue())
        self._chunk_index[stream] = idx + 1

    def flush(self) -> None:
        """Hand over every buffered row and wait until all of it is on disk."""
        for stream in list(self._buffers):
            self._flush(stream)
        self._queue.join()
        self._raise_writer_error()

    def close(self, summary: Mapping[str, Any]) -> str:
        """Flush everything, write the summary and the manifest; return the recording's sha256."""
        if self.closed:
            raise RuntimeError("recording already closed")
        self.flush()
        self._queue.put(None)
        self._writer.join()
        self._events.close()
        _fsync_write(
            self.path / "summary.json",
            json.dumps(dict(summary), indent=2, sort_keys=True, default=_json_default).encode(),
        )
        files = {
            str(p.relative_to(self.path)): sha256_file(p) for p in sorted(self.path.rglob("*")) if p.is_file()
        }
        total = hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()
        _fsync_write(self.path / MANIFEST, json.dumps({"files": files, "sha256": total}, indent=2).encode())
        self.closed = True
        return total


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def sha256_file(path: Path) -> str:
    """The sha256 of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def verify_recording(path: Path) -> str:
    """Check a sealed recording against its manifest; return its sha256 or raise ValueError saying what is wrong."""
    path = Path(path)
    mf = path / MANIFEST
    if not mf.exists():
        raise ValueError(f"{path}: no {MANIFEST} (the recording was interrupted before it was sealed)")
    manifest = json.loads(mf.read_text())
    for name, digest in manifest["files"].items():
        p = path / name
        if not p.exists():
            raise ValueError(f"{path}: {name} is missing")
        if sha256_file(p) != digest:
            raise ValueError(f"{path}: {name} does not match its checksum")
    total = hashlib.sha256(json.dumps(manifest["files"], sort_keys=True).encode()).hexdigest()
    if total != manifest["sha256"]:
        raise ValueError(f"{path}: manifest checksum mismatch")
    return total


def read_recording(path: Path) -> dict[str, Any]:
    """Everything in a recording (sealed or interrupted): meta, events, summary and each stream's arrays."""
    path = Path(path)
    out: dict[str, Any] = {"meta": json.loads((path / "meta.json").read_text()), "streams": {}}
    events = []
    ev = path / "events.jsonl"
    if ev.exists():
        for line in ev.read_text(encoding="utf-8").splitlines():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a kill mid-line: everything before it is whole
    out["events"] = events
    summary = path / "summary.json"
    out["summary"] = json.loads(summary.read_text()) if summary.exists() else None
    out["sealed"] = (path / MANIFEST).exists()
    for folder in sorted(p for p in path.iterdir() if p.is_dir()):
        chunks = [dict(np.load(c)) for c in sorted(folder.glob("*.npz"))]
        if not chunks:
            continue
        keys = [k for k in chunks[0] if not k.endswith(RAGGED)]
        stream: dict[str, Any] = {}
        for k in keys:
            if any(f"{k}{RAGGED}" in c for c in chunks):
                rows: list[np.ndarray] = []  # a list of arrays of different lengths
                for c in chunks:
                    if f"{k}{RAGGED}" in c:
                        rows.extend(np.split(c[k], np.cumsum(c[f"{k}{RAGGED}"])[:-1]))
                    else:
                        rows.extend(list(c[k]))
                stream[k] = rows
            else:
                stream[k] = np.concatenate([c[k] for c in chunks])
        out["streams"][folder.name] = stream
    return out
