"""Training and bundling as background jobs: the real CLI (``python -m studyapp train --progress-json ...``,
``python -m studyapp checkpoint bundle ...``) in a child process of its own (so neither the UI nor its GIL waits
on torch), its progress lines parsed into typed records, cancellable. The terminal app's training panel is a
face over this module; it imports no textual and no torch."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from studyapp.errors import StateError, UserError


def check_train_request(method: str, demos: Path, epochs: int | None) -> None:
    """What `studyapp train` refuses before it starts (the CLI and the app's form ask the same)."""
    from policies.methods import METHOD_CONFIGS, trainable_methods

    if method not in METHOD_CONFIGS:
        raise UserError(f"--method: unknown method {method!r}; trainable: {', '.join(trainable_methods())}")
    config = METHOD_CONFIGS[method]
    if not config.available:
        raise UserError(f"--method {method}: not available yet ({config.unavailable_reason})")
    if not config.owns_weights:
        raise UserError(
            f"--method {method} runs {config.weights_of!r}'s weights "
            f"(TA {'on' if config.adaptation else 'off'}); train --method {config.weights_of}"
        )
    if not (Path(demos) / "index.json").is_file():
        raise UserError(f"--demos: {demos} is not a demonstration store (no index.json)")
    if epochs is not None and epochs < 1:
        raise UserError(f"--epochs: expected >= 1, got {epochs}")


def trainable_methods() -> list[str]:
    """The methods with weights of their own to train, in the registry's order (the app's method list)."""
    from policies.methods import trainable_methods as registry_trainable

    return registry_trainable()


def training_config(
    method: str, profile: str = "cpu", prediction_type: str | None = None
):  # -> MethodConfig | None
    """The registry's configuration of ``method`` with the diffusion target set to ``prediction_type``; None
    without one (the trainer takes the registry's own). A UserError for an unknown or a non-diffusion method."""
    if prediction_type is None:
        return None
    import dataclasses

    from policies.methods import method_config

    try:
        base = method_config(method, profile)
    except KeyError as exc:
        raise UserError(str(exc)) from None
    if base.diffusion is None:
        raise UserError(f"--prediction-type: {method} is not a diffusion method")
    return dataclasses.replace(
        base, diffusion=dataclasses.replace(base.diffusion, prediction_type=prediction_type)
    )


def train_policy(*, threads: int | None = None, **train_args: Any):  # -> policies.train.TrainResult
    """`studyapp train` in this process: torch's CPU threads set (``threads``), then policies.train.train with
    ``train_args`` (config, method, demos, out, epochs, seed, device, resume, init_from, profile, num_points,
    batch_size, show_progress, log, on_step, on_epoch). What the trainer refuses (a mismatched store, a checkpoint
    to resume that does not fit) is a UserError."""
    from policies.train import TrainingError, train

    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    try:
        return train(**train_args)
    except TrainingError as exc:
        raise UserError(str(exc)) from exc


def free_checkpoint_path(folder: Path, method: str) -> Path:
    """``folder/METHOD.pt``, or METHOD-2.pt, -3... when taken (train refuses to overwrite without --force)."""
    path, n = Path(folder) / f"{method}.pt", 1
    while path.exists():
        n += 1
        path = Path(folder) / f"{method}-{n}.pt"
    return path


@dataclass(frozen=True, kw_only=True)
class TrainRequest:
    method: str
    demos: Path
    out: Path
    epochs: int | None = None  # None: the method's own
    threads: int = 1  # torch threads of the child: it shares the cores with the app (and the robot's loop)
    seed: int = 0

    def cli_args(self) -> list[str]:
        """`studyapp train` arguments, as a person would type them (recorded with a bundle)."""
        args = ["train", "--method", self.method, "--demos", str(self.demos), "--out", str(self.out)]
        if self.epochs is not None:
            args += ["--epochs", str(self.epochs)]
        return [*args, "--threads", str(self.threads), "--seed", str(self.seed)]

    def argv(self, python: str = sys.executable) -> list[str]:
        return [python, "-m", "studyapp", *self.cli_args(), "--progress-json"]

    def command_line(self) -> str:
        return shlex.join(["studyapp", *self.cli_args()])


def bundle_argv(checkpoint: Path, to: Path, command: str, python: str = sys.executable) -> list[str]:
    """`studyapp checkpoint bundle CKPT --to FOLDER --command "..."` under this interpreter."""
    return [python, "-m", "studyapp", "checkpoint", "bundle", str(checkpoint), "--to", str(to),
            "--command", command]  # fmt: skip


# ---- what a job reports (each from the reader thread, in the order the child wrote it)


@dataclass(frozen=True, kw_only=True)
class TrainStarted:
    method: str
    out: str
    epochs: int | None  # None: the method's default (known from the first step)


@dataclass(frozen=True, kw_only=True)
class TrainStep:
    epoch: int  # 1-based, the epoch under way
    epochs: int
    step: int  # optimiser steps done
    steps_total: int
    loss: float  # the latest batch's
    elapsed_s: float


@dataclass(frozen=True, kw_only=True)
class TrainEpoch:
    epoch: int
    epochs: int | None
    loss: float  # the epoch's mean
    elapsed_s: float


@dataclass(frozen=True, kw_only=True)
class TrainDone:
    method: str
    out: str
    epochs_done: int
    global_step: int
    last_loss: float | None
    data_hash: str
    wall_s: float
    curve_png: str


@dataclass(frozen=True, kw_only=True)
class JobLog:
    text: str  # a line the child wrote that is no progress record (its log, a warning, its error)


@dataclass(frozen=True, kw_only=True)
class JobExit:
    returncode: int
    cancelled: bool
    error: str | None  # why it failed, from its last words; None when it succeeded or was cancelled

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and not self.cancelled


JobRecord = TrainStarted | TrainStep | TrainEpoch | TrainDone | JobLog | JobExit

_EVENTS: dict[str, type] = {"start": TrainStarted, "step": TrainStep, "epoch": TrainEpoch, "done": TrainDone}


def parse_line(line: str) -> JobRecord:
    """One line of a child's output as a record: a `--progress-json` object, else the text as a JobLog."""
    text = line.rstrip("\r\n")
    if text.startswith("{"):
        try:
            obj = json.loads(text)
        except json.JSONDecodeError:
            return JobLog(text=text)
        event = obj.pop("event", None) if isinstance(obj, dict) else None
        if event == "log":
            return JobLog(text=str(obj.get("message", "")))
        kind = _EVENTS.get(event)  # type: ignore[arg-type]
        if kind is not None:
            try:
                return kind(**{k: obj[k] for k in kind.__dataclass_fields__})
            except (KeyError, TypeError):
                pass  # a record of another version: shown as it is rather than lost
    return JobLog(text=text)


def _last_words(lines: Sequence[str]) -> str | None:
    for line in reversed(lines):
        if line.startswith("studyapp: error:"):
            return line.removeprefix("studyapp: error:").strip()
    return next((line for line in reversed(lines) if line.strip()), None)


class Job:
    """One child process. ``start()`` spawns it with a reader thread that turns each line of its output
    (stdout and stderr together) into a record and hands it to ``on_record`` on that thread; the last
    record is always a :class:`JobExit`. ``cancel()`` interrupts it as Ctrl-C would (a training run keeps the
    checkpoint of its last finished epoch), and kills it after ``grace_s`` if it has not stopped."""

    def __init__(
        self,
        argv: Sequence[str],
        on_record: Callable[[JobRecord], None],
        *,
        cwd: Path | None = None,
        env: dict[str, str] | None = None,
        grace_s: float = 5.0,
    ) -> None:
        self.argv = list(argv)
        self.on_record = on_record
        self.cwd, self.grace_s = cwd, grace_s
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg", **(env or {})}
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._cancelled = threading.Event()
        self.tail: list[str] = []  # the child's last non-record lines (its error, when it fails)

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    def start(self) -> None:
        if self._proc is not None:
            raise StateError("this job was started already; make a new one")
        try:
            self._proc = subprocess.Popen(
                self.argv, cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True,
            )  # fmt: skip
        except OSError as exc:
            raise StateError(f"cannot start {self.argv[0]}: {exc.strerror or exc}") from None
        self._reader = threading.Thread(target=self._read, name="training-job", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        for line in proc.stdout:
            record = parse_line(line)
            if isinstance(record, JobLog):
                self.tail = [*self.tail[-19:], record.text]
            self.on_record(record)
        rc = proc.wait()
        cancelled = self.cancelled
        error = None if rc == 0 or cancelled else (_last_words(self.tail) or f"exit status {rc}")
        self.on_record(JobExit(returncode=rc, cancelled=cancelled, error=error))

    def cancel(self) -> None:
        """Interrupt the child (SIGINT), then kill it after grace_s; returns at once."""
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return
        self._cancelled.set()
        try:
            proc.send_signal(signal.SIGINT)
        except ProcessLookupError:
            return
        threading.Thread(target=self._kill_later, args=(proc,), daemon=True).start()

    def _kill_later(self, proc: subprocess.Popen[str]) -> None:
        try:
            proc.wait(timeout=self.grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()

    def wait(self, timeout_s: float | None = None) -> int | None:
        """The exit status once the child and its reader have finished (None if still running at timeout)."""
        if self._proc is None:
            return None
        try:
            rc = self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None
        if self._reader is not None:
            self._reader.join(timeout_s)
        return rc
