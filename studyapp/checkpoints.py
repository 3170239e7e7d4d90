"""Policy checkpoints as the app handles them, headless: read one (refused as a UserError when it is not a
checkpoint of a method), describe it, and bundle it with the app (the EMA weights only, its provenance beside it
as METHOD.json). `studyapp checkpoint bundle|info` is a face over these."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from studyapp.errors import UserError
from studyapp.recording import sha256_file


def load(path: Path) -> dict[str, Any]:
    """The checkpoint's payload; a UserError for a folder, a missing or unreadable file, or a payload without
    its method and configuration (it could be neither bundled nor described)."""
    from policies.checkpoint import load_checkpoint

    if path.is_dir():
        raise UserError(f"{path} is a folder, not a checkpoint file")
    try:
        payload = load_checkpoint(path)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    missing = [k for k in ("method", "method_config") if k not in payload]
    if missing:
        raise UserError(
            f"{path}: a checkpoint without {', '.join(missing)}; it cannot be bundled or described"
        )
    return payload


def check_readable(path: Path) -> None:
    """Refuse, in a person's words, a file that is not a readable policy checkpoint (torch.load's own words name
    its internals); a UserError naming the file."""
    from policies.checkpoint import CHECKPOINT_FORMAT

    try:
        load(path)
    except UserError:
        raise UserError(f"{path} is damaged, truncated or not a {CHECKPOINT_FORMAT} checkpoint") from None


def describe(path: Path) -> dict[str, Any]:
    """Method, data hash, inference settings and training figures (without the loss rows) of a checkpoint."""
    payload = load(path)
    train = {k: v for k, v in payload.get("train", {}).items() if k not in ("losses", "epoch_rows")}
    return {k: payload.get(k) for k in ("method", "data", "inference")} | {"train": train}


@dataclass(frozen=True, kw_only=True)
class Bundled:
    method: str
    checkpoint: Path  # FOLDER/METHOD.pt
    provenance: Path  # FOLDER/METHOD.json
    sha256: str


def bundle(path: Path, folder: Path, *, command: str = "") -> Bundled:
    """Strip the training checkpoint at ``path`` to its inference part into ``folder``/METHOD.pt, with
    METHOD.json beside it: its sha256, the data it learnt from, the training ``command`` and figures."""
    from policies.checkpoint import save_checkpoint, strip_for_inference

    payload = load(path)
    method = payload["method"]
    out = folder / f"{method}.pt"
    save_checkpoint(out, strip_for_inference(payload))
    sha = sha256_file(out)
    meta = _provenance(payload, sha, command)
    provenance = folder / f"{method}.json"
    provenance.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n")
    return Bundled(method=method, checkpoint=out, provenance=provenance, sha256=sha)


def _provenance(payload: dict[str, Any], sha: str, command: str) -> dict[str, Any]:
    train = payload.get("train", {})
    return {
        "method": payload["method"],
        "checkpoint_sha256": sha,
        "data": payload.get("data"),
        "init_from": payload.get("init_from"),  # a fine-tune's starting checkpoint (path, sha256, its data)
        "training_command": command,
        "epochs": train.get("epoch"),
        "global_step": train.get("global_step"),
        "batch_size": train.get("batch_size"),
        "train_wall_s": train.get("wall_s"),
        "device": train.get("device"),
        "machine": train.get("machine"),
        "torch": train.get("torch"),
        "num_points": payload["method_config"].get("num_points"),
        "inference": payload.get("inference"),
    }
