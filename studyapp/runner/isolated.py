"""Policy inference in its own process, so a chunk being sampled never holds the control loop's GIL.

The real-time loop hands each observation to a worker thread that only sends it down a pipe and waits
(``recv`` releases the GIL); the network runs in a spawned child with its own interpreter and torch threads.
The child loads the checkpoint itself, so nothing but arrays crosses the pipe.
"""

from __future__ import annotations

import multiprocessing as mp
from typing import Any

import numpy as np


def _serve(conn: Any, checkpoint: str, method: str, threads: int, seed: int) -> None:
    import torch

    torch.set_num_threads(threads)
    from policies.policy import Observation, Policy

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
    conn.send(("ready", None))
    while True:
        msg = conn.recv()
        if msg[0] == "stop":
            break
        if msg[0] == "reset":
            policy.reset(msg[1])
            conn.send(("ok", None))
            continue
        _, points, T, image = msg
        try:
            chunk = policy.predict_chunk(
                Observation(points_base=points, T_base_tcp=T, t_s=0.0, image_rgb=image)
            )
            conn.send(("poses", chunk.T_base_target))
        except Exception as exc:  # the runner sees the child's error as its own
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessPolicy:
    """A ChunkPolicy whose network runs in a child process (see module docstring)."""

    def __init__(
        self, checkpoint: str, method: str, *, threads: int = 1, seed: int = 0, timeout_s: float = 120.0
    ):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve,
            args=(child, checkpoint, method, threads, seed),
            daemon=True,
            name=f"policy-{method}",
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(timeout_s):
            self.close()
            raise RuntimeError(f"the inference process for {method} did not start within {timeout_s:g} s")
        kind, _ = self._conn.recv()
        if kind != "ready":
            raise RuntimeError(f"the inference process for {method} failed to start")

    def reset(self, seed: int | None = None) -> None:
        self._conn.send(("reset", seed))
        self._conn.recv()

    def predict_poses(self, points_base: np.ndarray, T_base_tcp: np.ndarray, image: np.ndarray | None = None):
        self._conn.send(("predict", np.ascontiguousarray(points_base), T_base_tcp, image))
        kind, value = self._conn.recv()
        if kind == "error":
            raise RuntimeError(f"inference process: {value}")
        return value

    def close(self) -> None:
        try:
            if self._proc.is_alive():
                self._conn.send(("stop", None))
                self._proc.join(timeout=5)
        except (BrokenPipeError, OSError):
            pass
        if self._proc.is_alive():
            self._proc.terminate()
