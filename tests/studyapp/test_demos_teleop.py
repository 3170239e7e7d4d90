"""`demos record --teleop spacemouse|keyboard`: a person's device drives the simulated robot live through the
same recorder. Here the "person" is a Teleop double that pushes the puck the way the scripted expert would."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.contracts import TeleopState
from hardware.sim.world import PyBulletWorld
from studyapp import demos
from studyapp.cli import main
from studyapp.demos import TeleopScales, record_teleop_demos, twist_target
from studyapp.errors import UserError


class _ExpertHand:
    """A Teleop whose twist is the scripted expert's (hardware.sim.teleop), and whose buttons are scripted."""

    def __init__(self, captured, buttons=None) -> None:
        self.captured, self.buttons, self.n, self._teleop = captured, buttons or {}, 0, None
        self.is_connected = False

    def connect(self):
        self.is_connected = True

    def disconnect(self):
        self.is_connected = False

    def get_state(self) -> TeleopState:
        from hardware.sim.teleop import ScriptedTeleop

        if self._teleop is None:
            self._teleop = ScriptedTeleop(self.captured["world"])
            self._teleop.connect()
        s = self._teleop.get_state()
        self.n += 1
        return TeleopState(
            timestamp_s=s.timestamp_s, twist=s.twist, buttons=self.buttons.get(self.n, (False, False))
        )


def _capture_world(monkeypatch) -> dict:
    captured: dict = {}
    enter = PyBulletWorld.__enter__

    def capturing(self):
        captured["world"] = self
        return enter(self)

    monkeypatch.setattr(PyBulletWorld, "__enter__", capturing)
    return captured


def test_live_teleop_records_a_kept_episode_and_honours_the_buttons(tmp_path, monkeypatch) -> None:
    captured = _capture_world(monkeypatch)
    scales = TeleopScales(linear_scale_mps=0.25, angular_scale_rad_s=1.0)  # the expert twist's own scales
    s = record_teleop_demos(tmp_path / "demos", 1, device=_ExpertHand(captured), scales=scales, realtime=False,
                            store_images=False, num_points=64)  # fmt: skip
    assert s.kept == 1 and s.reasons == {"dressing_complete": 1} and s.steps > 20
    # the discard button throws the episode away; the quit button (keyboard q) ends the session
    hand = _ExpertHand(captured, buttons={5: (False, True), 9: (False, False, True)})
    s = record_teleop_demos(tmp_path / "demos", 3, device=hand, scales=scales, realtime=False, store_images=False,
                            num_points=64)  # fmt: skip
    assert s.kept == 0 and s.reasons == {"operator_discard": 1, "operator_quit": 1} and not hand.is_connected


def test_a_store_that_cannot_be_appended_to_is_a_clean_refusal(tmp_path, monkeypatch, capsys) -> None:
    # the scripted recorder turned a store whose index does not parse into a UserError; the live one had lost
    # that and raised the ValueError (a traceback on the command line, a raw error in the app)
    captured = _capture_world(monkeypatch)
    store = tmp_path / "demos"
    record_teleop_demos(store, 1, device=_ExpertHand(captured), scales=TeleopScales(linear_scale_mps=0.25,
                        angular_scale_rad_s=1.0), realtime=False, store_images=False, num_points=64)  # fmt: skip
    index = (store / "index.json").read_text()
    (store / "index.json").write_text(index[: len(index) // 2])
    hand = _ExpertHand(captured)
    with pytest.raises(UserError, match=r"cannot be appended to"):
        record_teleop_demos(store, 1, device=hand, realtime=False, store_images=False, num_points=64)
    assert not hand.is_connected and (store / "index.json").read_text() == index[: len(index) // 2]
    # on the command line: the message and exit status 2, as the scripted recorder gives
    monkeypatch.setattr(demos, "make_live_teleop", lambda teleop, lab=None: (hand, TeleopScales()))
    args = ["demos", "record", "--teleop", "keyboard", "--episodes", "1", "--no-images", "--out", str(store)]
    assert main(args) == 2
    assert "cannot be appended to" in capsys.readouterr().err
    assert main([*args[:2], "--teleop", "scripted", *args[4:]]) == 2
    assert "cannot be appended to" in capsys.readouterr().err


def test_twist_target_is_one_control_period_of_motion() -> None:
    T = np.eye(4)
    out = twist_target(T, np.array([1.0, 0, 0, 0, 0, 1.0]), 0.1, TeleopScales(linear_scale_mps=0.2,
                                                                               angular_scale_rad_s=0.5))  # fmt: skip
    np.testing.assert_allclose(out[:3, 3], [0.02, 0, 0])
    assert np.isclose(np.arctan2(out[1, 0], out[0, 0]), 0.05)
