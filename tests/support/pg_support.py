"""The throwaway PostgreSQL servers of the tests (tests/conftest.py starts one per session): finding the server's
binaries, starting one owned by this test run, and stopping the ones test runs killed outright left behind.

A server's folder (``studyapp-pg-*`` in the temporary folder) names the test run that owns it (PG_OWNER_FILE: its
pid and start time); :func:`stop_leftover_servers` stops the servers whose owner is gone and removes their
folders, and leaves those of test runs still going (another shell's) alone.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

PG_BINDIR_ENV = (
    "STUDYAPP_PG_BINDIR"  # another distribution's server binaries; Debian's are found by themselves
)
PG_SERVER_USER = "postgres"  # the server refuses to run as root; Debian's package makes this user
PG_ROOT_PREFIX = "studyapp-pg-"
PG_OWNER_FILE = "owner.json"  # {"pid": ..., "started": ...}: the test run that started the server
OWNERLESS_GRACE_S = 600.0  # a folder with no owner file and no server is removed once this old


def _pg_bindir() -> Path:
    if os.environ.get(PG_BINDIR_ENV):
        candidates = [Path(os.environ[PG_BINDIR_ENV])]
    else:
        found = glob.glob("/usr/lib/postgresql/*/bin")
        candidates = sorted((Path(d) for d in found), key=lambda d: int(d.parent.name), reverse=True)
    for d in candidates:
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    pytest.fail(
        "PostgreSQL's server is not installed (no initdb/pg_ctl under /usr/lib/postgresql/*/bin): install "
        "Debian's `postgresql` package (`./dev setup` does) or name the binaries' folder in $" + PG_BINDIR_ENV
    )


def _as_server_user(cmd: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return cmd
    import pwd

    try:
        pwd.getpwnam(PG_SERVER_USER)
    except KeyError:
        pytest.fail(f"the tests run as root and there is no {PG_SERVER_USER!r} user to run PostgreSQL as")
    return ["runuser", "-u", PG_SERVER_USER, "--", *cmd]


def _run_alive(owner: dict) -> bool:
    """Whether the test run an owner file names is still running (its pid, with the same start time)."""
    import psutil

    try:
        return abs(psutil.Process(int(owner["pid"])).create_time() - float(owner["started"])) < 1.0
    except (psutil.Error, KeyError, TypeError, ValueError):
        return False


def _postmaster_pid(data: Path) -> int | None:
    try:
        return int((data / "postmaster.pid").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def stop_leftover_servers(
    tmp_root: Path | None = None, bindir: Path | None = None, timeout_s: float = 60.0
) -> list[Path]:
    """Stop every test server under ``tmp_root`` whose owning test run is gone, and remove its folder (a folder
    without an owner file and without a running server, too). Returns the folders removed."""
    import psutil

    tmp_root = Path(tmp_root or tempfile.gettempdir())
    removed = []
    for root in sorted(tmp_root.glob(PG_ROOT_PREFIX + "*")):
        data = root / "data"
        try:
            owner = json.loads((root / PG_OWNER_FILE).read_text())
        except (OSError, ValueError):
            owner = None
        pid = _postmaster_pid(data)
        running = pid is not None and psutil.pid_exists(pid)
        if owner is not None and _run_alive(owner):
            continue  # another test run's, still going
        if owner is None and (running or time.time() - root.stat().st_mtime < OWNERLESS_GRACE_S):
            continue  # a conftest's from before owner files: its run may still be going (or just starting)
        if running:
            subprocess.run(
                _as_server_user(
                    [
                        str((bindir or _pg_bindir()) / "pg_ctl"),
                        "-D",
                        str(data),
                        "-m",
                        "immediate",
                        "-w",
                        "stop",
                    ]
                ),
                capture_output=True,
                timeout=timeout_s,
            )
            if psutil.pid_exists(pid):  # pg_ctl could not: end the postmaster itself
                with contextlib.suppress(psutil.Error):
                    psutil.Process(pid).kill()
        shutil.rmtree(root, ignore_errors=True)
        removed.append(root)
    return removed


def start_server(root: Path, bindir: Path) -> None:
    """initdb and start a throwaway server in ``root`` (socket there, no TCP), owned by this test run."""
    import psutil

    if os.geteuid() == 0:
        shutil.chown(root, user=PG_SERVER_USER)
    me = psutil.Process()
    (root / PG_OWNER_FILE).write_text(json.dumps({"pid": me.pid, "started": me.create_time()}))
    data, log = root / "data", root / "server.log"
    run = {"check": True, "capture_output": True, "text": True, "timeout": 120}
    subprocess.run(
        _as_server_user(
            [str(bindir / "initdb"), "-D", str(data), "-U", "studyapp", "--auth=trust", "--no-sync", "-E", "UTF8",
             "--no-locale"]
        ),
        **run,
    )  # fmt: skip
    # Durability off (a throwaway server); no TCP listener at all, only the socket in `root`.
    options = (
        f"-c listen_addresses='' -c unix_socket_directories='{root}' -c fsync=off "
        "-c synchronous_commit=off -c full_page_writes=off -c max_connections=200"
    )
    subprocess.run(
        _as_server_user([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60", "-o", options,
                         "start"]),
        **run,
    )  # fmt: skip
