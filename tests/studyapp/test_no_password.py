"""No database password reaches a file, a log line or the audit trail: a study on PostgreSQL used through every
command a rig runs, with the password in --db and in $STUDYAPP_DB, and refusals that name the database; then
every file written, every line printed or logged, the server's own log and every row of the store (the audit
trail included) are searched for it."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from cli_support import cli

pytestmark = pytest.mark.parametrize("store_backend", ["postgresql"], indirect=True)

SECRET = "s3cret-Pw-4711"


def _with_password(url: str) -> str:
    return url.replace("studyapp@", f"studyapp:{SECRET}@")  # the test server trusts its socket: any password


def test_no_password_in_files_logs_output_or_the_audit_trail(
    tmp_path: Path, store_backend, capsys, caplog, monkeypatch, dump_store
) -> None:
    caplog.set_level(logging.DEBUG)  # every logger, SQLAlchemy's and the app's, at its most talkative
    folder, out_csv = tmp_path / "study", tmp_path / "export" / "trials.csv"
    out_csv.parent.mkdir()
    url = store_backend.empty_url(tmp_path)
    printed: list[str] = []

    def run(*argv: object, expect: int | None = 0) -> None:
        code, out, err = cli(capsys, *argv)
        printed.extend([out, err])
        if expect is not None:
            assert code == expect, (argv, out, err)

    run("init", "--study", folder, "--protocol", "canonical_motion", "--seed", 3, "--db", _with_password(url))
    monkeypatch.setenv("STUDYAPP_DB", _with_password(url))  # the password the rig's shell holds
    run(
        "participant",
        "add",
        "--study",
        folder,
        "--virtual",
        "--sex",
        "m",
        "--height-cm",
        178,
        "--arm-length-cm",
        77,
    )
    run("dryrun", "--study", folder, "--limit", 1, "--method", "ours")
    run("status", "--study", folder)
    run("status", "--study", folder, "--json")
    run("verify", "--study", folder)
    run("schedule", "--study", folder, "--participant", "P01")
    run("outcome", "history", "--study", folder)
    run("export", "--study", folder, "--out", out_csv)
    run("init", "--study", tmp_path / "rig-b", "--join", "--db", _with_password(url))
    # refusals that name the database: a wrong one, a server that is not there
    wrong = _with_password(url).replace("/t", "/nodb_t", 1)
    monkeypatch.setenv("STUDYAPP_DB", wrong)
    run("status", "--study", folder, expect=None)
    gone = _with_password(url).split("?")[0] + "?host=/nonexistent-socket-dir"
    run("init", "--study", tmp_path / "rig-c", "--join", "--db", gone, expect=None)
    monkeypatch.setenv("STUDYAPP_DB", _with_password(url))

    assert SECRET not in "\n".join(printed), "a password was printed"
    logged = [r.getMessage() + (r.exc_text or "") for r in caplog.records]
    assert logged and not [line for line in logged if SECRET in line], "a password was logged"
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert any(p.name == "store.url" for p in files) and out_csv.is_file()
    leaked = [p for p in files if SECRET.encode() in p.read_bytes()]
    assert not leaked, f"a password was written to {leaked}"
    server_log = store_backend.server.socket_dir / "server.log"
    assert SECRET not in server_log.read_text(errors="replace")
    rows = dump_store(folder)  # every table, the audit trail among them
    assert any(r.startswith("audit_log:") for r in rows)
    assert not [r for r in rows if SECRET in r], "a password is in the store"
