"""Recordings: incremental, readable after a kill, sealed with a checksum that detects tampering."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from studyapp.recording import Recorder, read_recording, verify_recording


def test_roundtrip_and_checksum(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "a1", {"trial": 3}, chunk_rows=4)
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(10, 4, 4))
    for i in range(10):
        rec.record("telemetry", t_s=i * 0.02, T_base_tcp=poses[i], tool_force_n=rng.normal(size=3))
    rec.event("insertion", 0.1, ratio=0.2)
    sha = rec.close({"termination_reason": "dressing_complete"})
    data = read_recording(tmp_path / "a1")
    assert data["sealed"] and data["meta"] == {"trial": 3}
    np.testing.assert_array_equal(data["streams"]["telemetry"]["T_base_tcp"], poses)
    assert (
        data["events"][0]["kind"] == "insertion"
        and data["summary"]["termination_reason"] == "dressing_complete"
    )
    assert verify_recording(tmp_path / "a1") == sha
    (tmp_path / "a1" / "events.jsonl").write_text("tampered\n")
    with pytest.raises(ValueError, match=r"events\.jsonl does not match"):
        verify_recording(tmp_path / "a1")


def test_ragged_rows_round_trip(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r", {}, chunk_rows=3)
    clouds = [np.random.default_rng(i).normal(size=(10 + 7 * i, 3)).astype(np.float32) for i in range(7)]
    for i, c in enumerate(clouds):
        rec.record("clouds", t_s=float(i), points_base=c)
    rec.close({})
    got = read_recording(tmp_path / "r")["streams"]["clouds"]
    assert len(got["points_base"]) == 7
    for a, b in zip(got["points_base"], clouds, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(got["t_s"], np.arange(7.0))


def test_rows_must_keep_their_keys(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "a", {})
    rec.record("s", a=1)
    with pytest.raises(ValueError, match="differ"):
        rec.record("s", b=1)


WRITER = r"""
import sys, time, numpy as np
from pathlib import Path
from studyapp.recording import Recorder
rec = Recorder(Path(sys.argv[1]), {"x": 1}, chunk_rows=8)
i = 0
while True:
    rec.record("telemetry", t_s=i * 0.02, v=np.full(64, i, dtype=np.float64))
    if i % 10 == 0:
        rec.event("tick", i * 0.02, i=i)
    if i == 200:
        print("ready", flush=True)
    i += 1
"""


def test_a_kill_mid_write_leaves_a_readable_prefix(tmp_path: Path) -> None:
    path = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    data = read_recording(path)
    assert not data["sealed"]
    v = data["streams"]["telemetry"]["v"]
    assert len(v) >= 200 and len(v) % 8 == 0  # only whole chunks
    np.testing.assert_array_equal(v[:, 0], np.arange(len(v)))  # a contiguous prefix, nothing corrupt
    assert [e["i"] for e in data["events"]] == list(range(0, 10 * len(data["events"]), 10))
    with pytest.raises(ValueError, match="interrupted"):
        verify_recording(path)
