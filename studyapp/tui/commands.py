"""The command palette (ctrl+p): the main actions by name, and a session for each enrolled participant."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from textual.command import DiscoveryHit, Hit, Hits, Provider


class StudyCommands(Provider):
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
            ("Quit", "close the app (a running trial is stopped first)", partial(app.run_action, "quit")),
        ]  # fmt: skip
        if not getattr(app, "busy", False):
            from studyapp.study.participants import list_participants

            for p in list_participants(app.study):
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
