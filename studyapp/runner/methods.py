"""Loading a method for a trial: the registered configuration, its checkpoint, and the adapter to the controller.

Checkpoints are looked up in the study's own ``checkpoints/`` folder first, then in the bundled
``policies/checkpoints/``. A missing checkpoint fails preflight with the paths that were tried; no method is
ever run with a stand-in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from studyapp.recording import sha256_file
from studyapp.runner.executor import LoadedMethod, PreflightError

BUNDLED_DIR = Path(__file__).resolve().parents[2] / "policies" / "checkpoints"


class PolicyAdapter:
    """policies.policy.Policy as the controller's ChunkPolicy (target poses from an observation)."""

    def __init__(self, policy, clock=None) -> None:
        self.policy = policy
        self._t = 0.0

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)

    def predict_poses(
        self,
        points_base: np.ndarray,
        T_base_tcp: np.ndarray,
        image: np.ndarray | None = None,
        history: list[tuple] | None = None,
    ):
        # Only the poses are taken: the runner stamps the chunk with the time of the observation it handed in
        # and the controller applies the same convention as ActionChunk.times_s (action i at t_obs + i / 15 Hz).
        from policies.policy import observations

        return self.policy.predict_chunk(*observations(points_base, T_base_tcp, image, history)).T_base_target


def checkpoint_candidates(method_weights: str, study_dir: Path | None) -> list[Path]:
    out = []
    if study_dir is not None:
        out.append(study_dir / "checkpoints" / f"{method_weights}.pt")
    out.append(BUNDLED_DIR / f"{method_weights}.pt")
    return out


def resolve_checkpoint(method: str, study_dir: Path | None) -> Path:
    """The checkpoint file a method would run (the study's own before the bundled one), or PreflightError
    saying why there is none. Cheap: nothing is loaded (a sweep's driver checks this before opening attempts)."""
    from policies.methods import method_config

    try:
        config = method_config(method)
    except KeyError as exc:
        raise PreflightError(str(exc)) from None
    if not config.available:
        raise PreflightError(f"{method} is not available yet: {config.unavailable_reason}")
    paths = checkpoint_candidates(config.weights_of, study_dir)
    path = next((p for p in paths if p.is_file()), None)
    if path is None:
        raise PreflightError(
            f"no checkpoint for {method} (runs {config.weights_of}'s weights); looked in "
            + ", ".join(str(p) for p in paths)
        )
    return path


def load_refusal(path: Path, method: str, exc: BaseException) -> PreflightError:
    """The one line a trial's preflight gives for a checkpoint that does not load: the file, the method and
    what to do, never the loader's own pages (torch's ``weights_only`` text)."""
    from policies.checkpoint import CHECKPOINT_FORMAT

    if isinstance(exc, FileNotFoundError | PermissionError | IsADirectoryError):
        what = exc.strerror or type(exc).__name__
    elif isinstance(exc, OSError):
        what = f"it cannot be read ({exc.strerror or type(exc).__name__})"
    elif "not a readable" in str(exc) or "not a studyapp" in str(exc) or "empty file" in str(exc):
        what = f"it is damaged, truncated or not a {CHECKPOINT_FORMAT} checkpoint"
    else:  # it reads, but does not fit (another method's weights, another architecture)
        first = (str(exc).splitlines() or [""])[0].removeprefix(f"{path}: ")
        what = f"{type(exc).__name__}: {first[:160]}"
    bundled = Path(path).resolve().parent == BUNDLED_DIR
    todo = "reinstall studyapp" if bundled else "replace it, or remove it to run the bundled checkpoint"
    return PreflightError(f"checkpoint {path} for {method} does not load ({what}); {todo}")


_LOADS: dict[tuple[str, str, int, int], str | None] = {}


def check_loads(method: str, path: Path) -> None:
    """PreflightError (one line) unless ``path`` loads as ``method``'s checkpoint: what a sweep's driver checks
    before it opens an attempt, so a trial that cannot start writes nothing. Remembered per file version."""
    from policies.policy import Policy

    try:
        st = path.stat()
    except OSError as exc:
        raise load_refusal(path, method, exc) from None
    key = (method, str(path), st.st_size, st.st_mtime_ns)
    if key not in _LOADS:
        problem = None
        try:
            policy = Policy.load(path, method=method, device="cpu", seed=0, accelerate=False)
            if policy.config.key != method:
                problem = f"checkpoint {path} is for {policy.config.key}, not {method}"
        except Exception as exc:
            problem = str(load_refusal(path, method, exc))
        _LOADS[key] = problem
    if _LOADS[key] is not None:
        raise PreflightError(_LOADS[key])


def make_loader(study_dir: Path | None, *, device: str = "cpu", seed: int = 0, isolate: bool = False):
    """A MethodLoader for the runner: method key -> LoadedMethod, or PreflightError saying why not.

    ``isolate``: run the network in its own process (studyapp.runner.isolated), for the real-time loop.
    """
    cache: dict[str, LoadedMethod] = {}

    def load(method: str, checkpoint: Path | None = None) -> LoadedMethod:
        """``checkpoint``: a file already resolved (a sweep's driver resolved it against the study)."""
        if method in cache:
            dead = getattr(cache[method].policy, "fault", lambda: None)()
            if dead is None:
                return cache[method]
            # its inference process died (a trial ended on it as a device fault): the next trial gets a new one
            cache.pop(method).policy.close()
        from policies.methods import method_config
        from policies.policy import Policy

        path = checkpoint if checkpoint is not None else resolve_checkpoint(method, study_dir)
        config = method_config(method)
        try:
            policy = Policy.load(path, method=method, device=device, seed=seed)
        except Exception as exc:
            raise load_refusal(path, method, exc) from exc
        if policy.config.key != method:
            raise PreflightError(f"checkpoint {path} is for {policy.config.key}, not {method}")
        runner_policy = PolicyAdapter(policy)
        if isolate:
            from studyapp.runner.isolated import ProcessPolicy

            # nice +5, as the adaptation process: the control loop comes first. With the bridge hand-over a
            # slower chunk costs nothing (it has T_p - T_a actions, 267 ms, to arrive); measured in bench loop:
            # fresh corrections 50.6-51.6 -> 52.7-53.2 Hz, late ticks 0.77 % -> 0 %, inference p50 49 -> 51 ms.
            runner_policy = ProcessPolicy(str(path), method, seed=seed, niceness=5)
        loaded = LoadedMethod(
            policy=runner_policy,
            use_adaptation=bool(policy.adaptation),
            checkpoint_sha256=sha256_file(path),
            checkpoint_path=str(path),
            weights_of=config.weights_of,
            needs_image=policy.config.modality == "image",
            prediction_horizon=policy.config.horizon,
            observation_steps=policy.config.n_obs_steps if policy.config.family == "diffusion" else 1,
            execution_horizon=min(policy.config.n_action_steps, policy.config.horizon),
        )
        cache[method] = loaded
        return loaded

    def close() -> None:
        """End the policies' child processes (isolated), once the session is over."""
        for loaded in cache.values():
            stop = getattr(loaded.policy, "close", None)
            if stop is not None:
                stop()
        cache.clear()

    load.close = close  # type: ignore[attr-defined]
    return load
