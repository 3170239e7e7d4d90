"""Policy checkpoints: one torch file holding weights (EMA for inference, raw + optimiser for resuming),
the normalisers, the method configuration, every inference setting and the hash of the training data.

Everything inside is tensors, numbers, strings, lists and dicts, so it loads with
``torch.load(weights_only=True)``: a checkpoint can never run code. Writes are atomic (temp + rename).
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

CHECKPOINT_FORMAT = "studyapp.policy/1"


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    torch.save({"format": CHECKPOINT_FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike[str], map_location: str = "cpu") -> dict[str, Any]:
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: an empty file (0 bytes), not a {CHECKPOINT_FORMAT} checkpoint")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (OSError, MemoryError):
        raise  # the disk or the machine, not the file's content: let the caller see it as such
    except Exception as exc:
        # torch.load reports a damaged file in many ways: RuntimeError (zip reader: truncated, bad central
        # directory), pickle.UnpicklingError (weights_only refusing a foreign object, random bytes), EOFError,
        # ValueError, KeyError, IndexError... A checkpoint that does not load is one error for the caller.
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise ValueError(
            f"{path}: not a readable {CHECKPOINT_FORMAT} checkpoint (damaged, truncated or another kind of "
            f"file: {type(exc).__name__}: {first[:200]})"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return payload


def strip_for_inference(payload: dict[str, Any]) -> dict[str, Any]:
    """The payload without raw weights, optimiser and scheduler: what a bundled checkpoint needs."""
    drop = {"model_state_dict", "optimizer", "lr_scheduler", "rng", "format"}
    out = {k: v for k, v in payload.items() if k not in drop}
    out["train"] = {k: v for k, v in payload.get("train", {}).items() if k != "losses"}
    return out
