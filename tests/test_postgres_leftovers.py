"""A test run killed outright leaves its throwaway PostgreSQL server running; the next run finds it and stops it
(tests/support/pg_support.py), and leaves alone the server of a test run that is still going."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
from pg_support import (
    PG_OWNER_FILE,
    PG_ROOT_PREFIX,
    _pg_bindir,
    _postmaster_pid,
    start_server,
    stop_leftover_servers,
)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_killed_runs_server_is_stopped_at_the_next_run_and_a_live_runs_is_not() -> None:
    bindir = _pg_bindir()
    tmp_root = Path(tempfile.mkdtemp(prefix="studyapp-pgtest-"))
    tmp_root.chmod(0o755)  # the server runs as its own user, which must reach the folders
    orphan, live = Path(tmp_root / f"{PG_ROOT_PREFIX}orphan"), Path(tmp_root / f"{PG_ROOT_PREFIX}live")
    try:
        for root in (orphan, live):
            root.mkdir()
            start_server(root, bindir)
        # the orphan's test run was killed with kill -9: its owner is gone, its server still runs
        (orphan / PG_OWNER_FILE).write_text(json.dumps({"pid": _dead_pid(), "started": time.time()}))
        orphan_pid, live_pid = _postmaster_pid(orphan / "data"), _postmaster_pid(live / "data")
        assert psutil.pid_exists(orphan_pid) and psutil.pid_exists(live_pid)
        assert stop_leftover_servers(tmp_root, bindir) == [orphan]
        assert not orphan.exists()
        deadline = time.monotonic() + 30
        while psutil.pid_exists(orphan_pid) and psutil.Process(orphan_pid).status() != psutil.STATUS_ZOMBIE:
            assert time.monotonic() < deadline, "the leftover server still runs"
            time.sleep(0.05)
        assert psutil.pid_exists(live_pid) and live.exists()  # this run's own server: left alone
    finally:
        for root in (orphan, live):
            if (root / "data").exists():
                subprocess.run(
                    ["runuser", "-u", "postgres", "--"] * (os.geteuid() == 0)
                    + [str(bindir / "pg_ctl"), "-D", str(root / "data"), "-m", "immediate", "-w", "stop"],
                    capture_output=True,
                    timeout=60,
                )
        shutil.rmtree(tmp_root, ignore_errors=True)
