"""`studyapp bench tui` refuses a bad terminal size or repeat count before it starts any trial (the full
benchmark runs two real-time trials and is run by hand: its figures are in the issue notes)."""

from __future__ import annotations

import pytest

from studyapp.cli import main


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--size", "80by24"], "--size: expected COLSxROWS such as 80x24, got '80by24'"),
        (["--size", "30x10"], "--size: the app needs at least 40x12, got '30x10'"),
        (["--repeats", "0"], "--repeats: expected >= 1, got 0"),
    ],
)
def test_bench_tui_refuses_bad_arguments_before_any_trial(capsys, argv, message) -> None:
    assert main(["bench", "tui", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
