"""Policy inference and the trajectory adaptation in their own processes, so neither a chunk being sampled
nor a cloud being registered ever holds the control loop's GIL or its core.

The real-time loop hands each observation to a worker thread that only sends it down a pipe and waits
(``recv`` releases the GIL); the network runs in a spawned child with its own interpreter and torch threads.
The child loads the checkpoint itself, so nothing but arrays crosses the pipe.

A child can die under a running trial (killed, out of memory). Neither class then raises into the control
loop's tick: each says so through ``fault()`` (checked by the loop every cycle: the robot is stopped in that
cycle and the trial ends as a device fault naming the process), and a call on a dead child raises
:class:`ChildProcessDied` only where a caller waits for an answer (a chunk, a new trial).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

CHILD_LOG_ENV = "STUDYAPP_CHILD_LOG"  # a file the children write their output to (the TUI sets it)


def _child_start(niceness: int) -> None:
    """First thing in a child: Ctrl-C at the terminal reaches the whole process group, and it is the operator's
    stop for the control loop to handle (the robot stops in that cycle); a child that died of it would take the
    trial down with a broken pipe instead. The parent ends its children itself. Under a full-screen face (the
    TUI) the children's output would land on the screen: it goes to the file $STUDYAPP_CHILD_LOG names."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    log = os.environ.get(CHILD_LOG_ENV)
    if log:
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    if niceness:
        os.nice(niceness)


def _spawn(target: Callable[..., None], args: tuple, name: str) -> tuple[Any, Any]:
    """A daemon child in a fresh interpreter, and the parent's end of its pipe."""
    ctx = mp.get_context("spawn")
    conn, child = ctx.Pipe()
    proc = ctx.Process(target=target, args=(child, *args), daemon=True, name=name)
    proc.start()
    child.close()
    return conn, proc


def _messages(conn: Any) -> Iterator[tuple]:
    """A child's side: say ready, then every message until "stop" or the parent going away."""
    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent went away without saying stop
            return
        if msg[0] == "stop":
            return
        yield msg


class ChildProcessDied(RuntimeError):
    """A child process a trial depends on is gone (killed, crashed, out of memory); the message names it."""


def _ended(proc: Any) -> bool:
    """Whether a child has ended, without blocking: its sentinel is readable once it exits. Unlike
    ``is_alive()`` (a waitpid) this cannot miss a death another thread is reaping at the same moment (the
    inference thread, whose pipe broke); the control loop asks every cycle."""
    return bool(multiprocessing.connection.wait([proc.sentinel], timeout=0))


def _death(proc: Any, what: str) -> str:
    """What became of a child, in words: "the inference process (policy-ours, pid 123) died: killed by SIGKILL"."""
    deadline = time.monotonic() + 1.0
    proc.join(timeout=0.05)  # reap it, so its exit code is known (a dead child is reaped at once) ...
    while proc.exitcode is None and _ended(proc) and time.monotonic() < deadline:
        time.sleep(0.005)  # ... or another thread's reaping sets it in a moment
        proc.join(timeout=0.01)
    code = proc.exitcode
    if code is None:
        how = "stopped answering"
    elif code < 0:
        try:
            import signal

            how = f"died: killed by {signal.Signals(-code).name}"
        except ValueError:
            how = f"died: killed by signal {-code}"
    else:
        how = f"died (exit status {code})"
    return f"the {what} process ({proc.name}, pid {proc.pid}) {how}"


def _stop(conn: Any, proc: Any) -> None:
    """Ask a child to stop, and terminate it if it does not within 5 s."""
    try:
        if proc.is_alive():
            conn.send(("stop", None))
            proc.join(timeout=5)
    except (BrokenPipeError, OSError):
        pass
    if proc.is_alive():
        proc.terminate()


def _serve(conn: Any, checkpoint: str, method: str, threads: int, seed: int, niceness: int = 0) -> None:
    _child_start(niceness)
    import torch

    torch.set_num_threads(threads)
    from policies.policy import Observation, Policy, observations

    policy = Policy.load(checkpoint, method=method, seed=seed)
    # Warm up before reporting ready: the first calls of the frozen network are several times slower, and a
    # trial must not pay for them in stale actions.
    lo, hi = np.asarray(policy.preprocess.crop_min_m), np.asarray(policy.preprocess.crop_max_m)
    rng = np.random.default_rng(0)
    dummy = Observation(
        points_base=rng.uniform(lo, hi, (2048, 3)).astype(np.float32),
        T_base_tcp=np.eye(4),
        t_s=0.0,
        image_rgb=np.zeros((120, 160, 3), np.uint8),
    )
    for _ in range(3):
        policy.predict_chunk(dummy)
    policy.reset(seed)
    for msg in _messages(conn):
        if msg[0] == "reset":
            policy.reset(msg[1])
            conn.send(("ok", None))
            continue
        _, points, T, image, history = msg
        try:
            chunk = policy.predict_chunk(*observations(points, T, image, history))
            conn.send(("poses", chunk.T_base_target))
        except Exception as exc:  # the runner sees the child's error as its own
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessPolicy:
    """A ChunkPolicy whose network runs in a child process (see module docstring)."""

    def __init__(
        self,
        checkpoint: str,
        method: str,
        *,
        threads: int = 1,
        seed: int = 0,
        niceness: int = 0,
        timeout_s: float = 120.0,
        answer_timeout_s: float = 30.0,
    ):
        self._conn, self._proc = _spawn(
            _serve, (checkpoint, method, threads, seed, niceness), f"policy-{method}"
        )
        self.answer_timeout_s = answer_timeout_s  # a chunk takes < 0.1 s; a child this slow is hung
        self._failure: str | None = None
        try:
            ready = self._conn.poll(timeout_s)
            kind = self._conn.recv()[0] if ready else None
        except (EOFError, OSError):
            kind = "died"
        if kind != "ready":
            self.close()
            why = "did not start within" if kind is None else "failed to start"
            raise RuntimeError(
                f"the inference process for {method} {why}"
                + (f" {timeout_s:g} s" if kind is None else f" ({_death(self._proc, 'inference')})")
            )

    def fault(self) -> str | None:
        """Why this child can answer no more (it died), or None. Cheap (a non-blocking wait on the child):
        the control loop asks every cycle."""
        if self._failure is None and _ended(self._proc):
            self._failure = _death(self._proc, "inference")
        return self._failure

    def _ask(self, *msg: Any) -> tuple:
        """Send a message and wait for the child's answer; ChildProcessDied when it cannot come."""
        if self.fault() is not None:
            raise ChildProcessDied(self._failure)
        try:
            self._conn.send(msg)
            if not self._conn.poll(self.answer_timeout_s):
                self._failure = (
                    f"the inference process ({self._proc.name}, pid {self._proc.pid}) did not answer "
                    f"within {self.answer_timeout_s:g} s"
                )
                raise ChildProcessDied(self._failure)
            return self._conn.recv()
        except (EOFError, OSError):  # the pipe broke: the child is gone
            self._failure = _death(self._proc, "inference")
            raise ChildProcessDied(self._failure) from None

    def reset(self, seed: int | None = None) -> None:
        self._ask("reset", seed)

    def predict_poses(
        self,
        points_base: np.ndarray,
        T_base_tcp: np.ndarray,
        image: np.ndarray | None = None,
        history: list[tuple] | None = None,
    ):
        kind, value = self._ask("predict", np.ascontiguousarray(points_base), T_base_tcp, image, history)
        if kind == "error":
            raise RuntimeError(f"inference process: {value}")
        return value

    def close(self) -> None:
        _stop(self._conn, self._proc)


# ---------------------------------------------------------------------------------------------------------------
# The trajectory adaptation in its own process


def _plain_diagnostics(diag: dict[str, Any]) -> dict[str, Any]:
    """What of the adapter's diagnostics crosses the pipe: numbers, flags, arrays and strings."""
    return {
        k: v for k, v in diag.items() if isinstance(v, bool | int | float | str | np.ndarray | np.generic)
    }


def _serve_adapter(conn: Any, config: Any, niceness: int, num_points: int) -> None:
    """The adaptation child. Messages, answered in order, one reply each:

    ("trial", shoulder)                   -> ("ok",)            a fresh adapter
    ("observe", generation, key, cloud, t_s, sent_at) -> ("correction", ...)
        a chunk's observation, a frame like any other whose regions are also kept under ``key``
    ("reference", generation, key)        -> ("correction", ...) or ("reference", generation)
        the observation ``key`` becomes the reference; the newest frame's regions are registered to it at once
    ("frame", generation, cloud, t_s, sent_at) -> ("correction", generation, T, diagnostics, compute_ms, sent_at)
    (``t_s``: the cloud's own time, for the adaptation's speed check; ``sent_at``: when it was handed over)
    """
    from studyapp.runtime import single_threaded_blas

    _child_start(niceness)
    single_threaded_blas()
    from policies.adaptation import TrajectoryAdapter
    from policies.preprocess import farthest_point_sample

    def cloud(points: np.ndarray) -> np.ndarray:  # the loop's observation cloud, by the one FPS
        if len(points) <= num_points:
            return points
        return farthest_point_sample(points, num_points).astype(np.float32)

    adapter = None
    observed: dict[int, Any] = {}  # key -> RegionEstimate of a chunk's observation
    newest: tuple[Any, float] | None = None  # the newest frame's estimate and when it was sent

    def correct(estimate: Any, generation: int, sent_at: float, t: float) -> None:
        T, diag = adapter.correction_for(estimate)
        compute_ms = (time.perf_counter() - t) * 1000.0
        conn.send(("correction", generation, T, _plain_diagnostics(diag), compute_ms, sent_at))

    for msg in _messages(conn):
        kind = msg[0]
        t = time.perf_counter()
        try:
            if kind == "trial":
                adapter = TrajectoryAdapter(shoulder_base_m=msg[1], config=config)
                observed.clear()
                newest = None
                conn.send(("ok", None))
                continue
            if adapter is None:
                raise RuntimeError(f"{kind!r} before a trial was started")
            if kind == "observe":
                _, generation, key, points, t_s, sent_at = msg
                estimate = observed[key] = adapter.estimate_regions(cloud(points), t_s)
                newest = (estimate, sent_at)
                correct(estimate, generation, sent_at, t)
            elif kind == "reference":
                _, generation, key = msg
                adapter.set_reference(estimate=observed.pop(key))
                for old in [k for k in observed if k < key]:
                    del observed[old]
                if newest is not None:
                    correct(newest[0], generation, newest[1], t)
                else:
                    conn.send(("reference", generation))
            else:  # frame
                _, generation, points, t_s, sent_at = msg
                estimate = adapter.estimate_regions(cloud(points), t_s)
                newest = (estimate, sent_at)
                correct(estimate, generation, sent_at, t)
        except Exception as exc:  # the runner sees the child's error as its own
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessAdapter:
    """The trajectory adaptation (a :class:`policies.adaptation.TrajectoryAdapter`) in a child process, used
    asynchronously, so the region estimate and registration of each new cloud (~8 ms on this machine) never
    sit inside a control tick.

    The controller uses it like the in-process adapter, with one more hook: ``observe`` is called when a chunk
    is requested, with the cloud the chunk is predicted from; the child registers it like any frame and keeps
    its regions, so ``set_reference`` (the chunk arrived) only installs them, and the child at once registers
    the newest frame's regions to the new reference: a chunk switch costs the child no extra region estimate
    and the loop no fresh correction. ``correction`` never waits: it hands
    the newest cloud to the child when the child is free (a cloud arriving while the child is busy replaces
    any cloud still waiting: the newest wins) and returns the newest correction the child has finished for
    the *current* reference. Corrections against an older chunk's reference are dropped; until the first one
    for a new chunk arrives the correction is the identity (exact at the chunk's own observation).
    Diagnostics say whether a correction is ``fresh`` (first returned now), its ``compute_ms`` in the child
    and its ``age_ms`` (from its cloud being handed over to its use).

    The clouds it is handed may be whole camera frames: the child farthest-point-samples any cloud larger than
    ``num_points`` (the loop's observation size) itself, so that sampling leaves the control thread too.

    ``niceness``: the child runs at a lower priority than the control loop (a positive nice value needs no
    privileges), so on a 2-core machine a busy child delays the next correction, never a control tick.
    """

    asynchronous = True  # the runner hands it whole frames and counts only fresh corrections
    # Lockstep pacing sets this: each cloud's correction is waited for (the world waits for the computation,
    # as it waits for the network), so a lockstep trial does not depend on how busy the machine is.
    wait = False

    def __init__(
        self, config: Any = None, *, num_points: int = 1024, niceness: int = 5, timeout_s: float = 60.0
    ) -> None:
        from policies.adaptation import AdapterConfig

        self.config = config if config is not None else AdapterConfig()  # what the child runs, for the record
        self._conn, self._proc = _spawn(_serve_adapter, (self.config, niceness, num_points), "adaptation")
        self.timeout_s = timeout_s
        self._failure: str | None = None  # why the child can answer no more (see fault())
        self._outstanding = 1  # replies not yet read: the "ready"
        self._generation = 0
        self._next_key = 0
        self._reset_state()
        self._expect("ready")

    def _reset_state(self) -> None:
        self._in_flight: set[float] = set()  # send stamps of the clouds with the child (replies carry them)
        self._waiting: np.ndarray | None = None  # newest cloud not yet handed over (the caller's object)
        self._waiting_t: float | None = None  # its time
        self._last_cloud: np.ndarray | None = None
        self._T = np.eye(4)
        self._diag: dict[str, Any] = {}
        self._fresh = False
        self._observed: list[tuple[int, np.ndarray]] = []  # (key, cloud) of requested chunks
        # where the clouds went: new ones seen, handed over (frames and chunk observations), replaced while
        # waiting (the newest won), corrections taken, and corrections dropped (an older chunk's reference)
        self.counts = dict.fromkeys(("clouds", "handed", "superseded", "corrections", "dropped"), 0)

    def fault(self) -> str | None:
        """Why this child can answer no more (it died), or None. Cheap (a non-blocking wait on the child):
        the control loop asks every cycle."""
        if self._failure is None and _ended(self._proc):
            self._failure = _death(self._proc, "adaptation")
        return self._failure

    def _lost(self) -> ChildProcessDied:
        if self._failure is None:
            self._failure = _death(self._proc, "adaptation")
        return ChildProcessDied(self._failure)

    def _receive(self) -> tuple:
        if self._failure is not None:
            raise ChildProcessDied(self._failure)
        try:
            answered = self._conn.poll(self.timeout_s)
            msg = self._conn.recv() if answered else None
        except (EOFError, OSError):  # the pipe broke: the child is gone
            raise self._lost() from None
        if msg is None:
            raise RuntimeError(f"the adaptation process did not answer within {self.timeout_s:g} s")
        self._outstanding -= 1
        if msg[0] == "error":
            self._in_flight.clear()
            raise RuntimeError(f"adaptation process: {msg[1]}")
        return msg

    def _expect(self, kind: str) -> tuple:
        msg = self._receive()
        if msg[0] != kind:
            raise RuntimeError(f"adaptation process: expected {kind!r}, got {msg[0]!r}")
        return msg

    def _send(self, *msg: Any) -> None:
        if self._failure is not None:
            raise ChildProcessDied(self._failure)
        try:
            self._conn.send(msg)
        except (EOFError, OSError):
            raise self._lost() from None
        self._outstanding += 1

    def _held(self) -> tuple[np.ndarray, dict[str, Any]]:
        """The child is gone: the last correction it gave, held (the loop ends the trial in this cycle, or
        goes on without the adaptation where the protocol says so)."""
        return self._T, {**self._diag, "fresh": False, "async": True, "held": True, "lost": self._failure}

    def start_trial(self, shoulder_base_m: np.ndarray) -> ProcessAdapter:
        """A fresh adapter in the child for a new trial (its shoulder source); waits for what is in flight."""
        self._drain(block=True)
        self._send("trial", np.asarray(shoulder_base_m, dtype=float))
        self._expect("ok")
        self._generation += 1
        self._reset_state()
        return self

    def _drain(self, block: bool = False) -> None:
        """Take every reply that has arrived (all of them when ``block``)."""
        while self._outstanding and (block or self._conn.poll(0)):
            msg = self._receive()
            if msg[0] == "correction":
                self._in_flight.discard(msg[5])  # (a reference's reply re-registers an older frame)
                if msg[1] != self._generation:
                    self.counts["dropped"] += 1
                else:
                    self.counts["corrections"] += 1
                    _, _, T, diag, compute_ms, sent_at = msg
                    self._T = T
                    self._diag = {
                        **diag,
                        "compute_ms": compute_ms,
                        "age_ms": (time.perf_counter() - sent_at) * 1000.0,
                    }
                    self._fresh = True

    def _send_waiting(self) -> None:
        if not self._in_flight and self._waiting is not None:
            sent_at = time.perf_counter()
            self._send(
                "frame", self._generation, np.ascontiguousarray(self._waiting), self._waiting_t, sent_at
            )
            self._in_flight.add(sent_at)
            self.counts["handed"] += 1
            self._waiting = None

    def observe(
        self, points_base: np.ndarray, *, frame: np.ndarray | None = None, t_s: float | None = None
    ) -> None:
        """A chunk is being predicted from this cloud (``t_s``: its time): the child registers it like a frame
        (a correction comes back) and keeps its regions for the chunk's reference. ``frame``: the camera frame
        the cloud was sampled from, which is then not handed over a second time."""
        key = self._next_key
        self._next_key += 1
        self._observed.append((key, points_base))  # the caller's object: set_reference finds it by identity
        del self._observed[:-4]  # a chunk is accepted or dropped long before four more are requested
        sent_at = time.perf_counter()
        try:
            self._send("observe", self._generation, key, np.ascontiguousarray(points_base), t_s, sent_at)
        except ChildProcessDied:
            return  # never raised into a tick: fault() says it
        self._in_flight.add(sent_at)
        self.counts["handed"] += 1
        if frame is not None:
            if frame is not self._last_cloud:
                self.counts["clouds"] += 1
            self._last_cloud = frame
            if self._waiting is frame:
                self._waiting = None

    def set_reference(self, points_base: np.ndarray, t_s: float | None = None) -> None:
        key = next((k for k, c in reversed(self._observed) if c is points_base), None)
        if key is None:  # not announced by observe(): announce it now (the child estimates it first)
            self.observe(points_base, t_s=t_s)
            key = self._observed[-1][0]
        try:
            self._send("reference", self._generation + 1, key)
        except ChildProcessDied:  # fault() says why; a new chunk's own observation needs no correction
            self._T, self._diag = np.eye(4), {}
            return
        self._generation += 1
        self._T, self._diag, self._fresh = np.eye(4), {}, False

    def correction(
        self, points_base: np.ndarray, t_s: float | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if self._failure is not None:
            return self._held()
        try:
            self._drain()
            if points_base is not self._last_cloud:  # a new cloud: it waits for the child (newest wins)
                self.counts["clouds"] += 1
                self.counts["superseded"] += self._waiting is not None
                self._last_cloud = self._waiting = points_base
                self._waiting_t = t_s
            self._send_waiting()
            if self.wait:
                self._drain(block=True)
        except ChildProcessDied:
            return self._held()
        fresh, self._fresh = self._fresh, False
        return self._T, {**self._diag, "fresh": fresh, "async": True}

    def close(self) -> None:
        _stop(self._conn, self._proc)
