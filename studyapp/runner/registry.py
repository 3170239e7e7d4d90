"""The runner's registries: which backend a name means (sim, real, replay) and which trajectory adapter each trial
gets. Used by the session (studyapp/runner/session.py) and by the sweep workers (studyapp/runner/worker.py)
alike, so neither needs the other.
"""

from __future__ import annotations

from typing import Any

from studyapp.runner.executor import LoopSettings

BACKENDS: dict[str, str] = {
    # name -> "module:factory"; factory(tier=..., seed=...) -> TrialBackend
    "sim": "studyapp.runner.sim_backend:make_sim_backend",
    "real": "studyapp.rig.backend:make_rig_backend",  # the UR10e, D435i and the lab settings
    "replay": "studyapp.rig.backend:make_replay_backend",  # the camera side of a trial from a recording
}
# Their outcomes are not a real person's (the simulator's; a replayed camera's): virtual participants only.
SIMULATED_BACKENDS = frozenset({"sim", "replay"})


def make_backend(name: str, **kwargs: Any):  # -> TrialBackend
    import importlib

    from studyapp.errors import UserError

    if name not in BACKENDS:
        raise UserError(f"--backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    module, _, factory = BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), factory)(**kwargs)


def make_adapter_factory(*, isolate: bool = False):  # -> AdapterFactory
    """The trajectory adapter of each trial, its shoulder source from the backend. ``isolate`` (real time):
    one adaptation process for the session, restarted for every trial (studyapp.runner.isolated), and
    started anew where the last one died; close the factory when done."""
    from studyapp.runner.sim_backend import adapter_for_scenario

    return IsolatedAdapters() if isolate else adapter_for_scenario


class IsolatedAdapters:
    """An AdapterFactory whose adapters run in one child process (started on first use)."""

    def __init__(self, num_points: int | None = None) -> None:
        self._adapter = None
        self.num_points = num_points or LoopSettings().observation_points

    def __call__(self, scenario, backend, config=None):
        from studyapp.runner.isolated import ProcessAdapter

        if self._adapter is not None and config is not None and self._adapter.config != config:
            self.close()  # the child runs the configuration it was started with: start one with this one
        if self._adapter is not None and self._adapter.fault() is not None:
            self.close()  # it died under an earlier trial (that trial ended as a device fault): a new one
        if self._adapter is None:
            self._adapter = ProcessAdapter(config, num_points=self.num_points)
        return self._adapter.start_trial(backend.shoulder_estimate_base())

    def close(self) -> None:
        if self._adapter is not None:
            self._adapter.close()
            self._adapter = None
