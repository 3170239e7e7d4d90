"""The command palette (ctrl+p): the main actions by name, and a session for each enrolled participant."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from textual.command import DiscoveryHit, Hit, Hits, Provider


class StudyCommands(Provider):
    async def startup(self) -> None:
        # the participants are read once per opening, off the UI thread (a PostgreSQL study may be far away)
        import asyncio

        from studyapp.study.participants import list_participants

        self._people = (
            []
            if getattr(self.app, "busy", False)
            else await asyncio.to_thread(list_participants, self.app.study)
        )

    def _commands(self) -> list[tuple[str, str, Callable[[], object]]]:
        app = self.app
        out: list[tuple[str, str, Callable[[], object]]] = [
            ("Dashboard", "progress, safety events and what to do next", partial(app.run_action, "go('dashboard')")),
            ("Participants", "enrol, list and withdraw participants", partial(app.run_action, "go('participants')")),
            ("Enrol a participant", "open the enrolment form", partial(app.run_action, "enrol")),
            ("Reports", "generate the report and read its tables", partial(app.run_action, "go('reports')")),
            ("Generate the report", "tables, figures and statistics, in the background",
             partial(app.run_action, "make_report")),
            ("Demonstrations and training", "record teleoperated demonstrations, train and bundle a policy",
             partial(app.run_action, "go('demos')")),
            ("Change operator", "who is at the keyboard (recorded as the actor of every change)",
             partial(app.run_action, "change_operator")),
            ("Help", "every key of this screen", partial(app.run_action, "help")),
            ("STOP the robot", "the same as F2: stops a running trial in this control cycle",
             partial(app.run_action, "stop_robot")),
            ("Quit", "close the app (not while a trial runs: stop it first)", partial(app.run_action, "quit")),
        ]  # fmt: skip
        if not getattr(app, "busy", False):
            for p in getattr(self, "_people", []):
                if not p.withdrawn:
                    out.append(
                        (f"Session {p.pseudonym}", f"{p.trials_done}/{p.trials_total} trials done",
                         partial(app.run_action, f"session('{p.pseudonym}')"))
                    )  # fmt: skip
        return out

    async def discover(self) -> Hits:
        for name, help_text, callback in self._commands():
            yield DiscoveryHit(name, callback, help=help_text)

    async def search(self, query: str) -> Hits:
        matcher = self.matcher(query)
        for name, help_text, callback in self._commands():
            score = matcher.match(name)
            if score > 0:
                yield Hit(score, matcher.highlight(name), callback, help=help_text)
