"""Replay of a trial's recording: the headless layer that the replay screen, `studyapp replay` and the bench share.

``open_attempt(study, attempt_id)`` (or ``open_recording(path)``) gives an :class:`AttemptReplay`: its recording
opened lazily and checked as ``studyapp verify`` checks it, its :class:`Timeline` (series against their limits,
events as marks, the end where it happened, values at a cursor, text lanes), and its cloud at any instant. It
only reads: nothing is written into the study or the recording. It never loads textual (the face's) or
matplotlib (only ``studyapp.replay.figure`` does, when a figure is asked for).
"""

from studyapp.replay.attempt import (
    AttemptInfo,
    AttemptReplay,
    attempt_info,
    check_attempt_id,
    open_attempt,
    open_recording,
    open_trial,
)
from studyapp.replay.reader import Integrity, LazyRecording, ReplayError
from studyapp.replay.timeline import End, Lane, Mark, Reading, Series, Timeline, shared_axis_s

__all__ = [
    "AttemptInfo",
    "AttemptReplay",
    "End",
    "Integrity",
    "Lane",
    "LazyRecording",
    "Mark",
    "Reading",
    "ReplayError",
    "Series",
    "Timeline",
    "attempt_info",
    "check_attempt_id",
    "open_attempt",
    "open_recording",
    "open_trial",
    "shared_axis_s",
]
