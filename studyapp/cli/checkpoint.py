"""`studyapp checkpoint bundle|info`: ship a trained checkpoint with the app (EMA weights only, with provenance)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from studyapp.recording import sha256_file
from studyapp.runner.methods import BUNDLED_DIR


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("checkpoint", help="bundle or inspect policy checkpoints")
    csub = p.add_subparsers(dest="checkpoint_cmd", metavar="ACTION", parser_class=type(p))
    csub.required = True
    b = csub.add_parser("bundle", help="strip a training checkpoint to its EMA weights and bundle it")
    b.add_argument("checkpoint", type=Path)
    b.add_argument("--command", default="", help="the exact training command, recorded beside the bundle")
    b.add_argument("--to", type=Path, default=BUNDLED_DIR, help=f"folder (default {BUNDLED_DIR})")
    b.set_defaults(func=_bundle)
    i = csub.add_parser("info", help="method, data hash, training and inference settings of a checkpoint")
    i.add_argument("checkpoint", type=Path)
    i.set_defaults(func=_info)


def _load(path: Path) -> dict:
    from policies.checkpoint import load_checkpoint
    from studyapp.errors import UserError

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


def _bundle(args: argparse.Namespace) -> int:
    from policies.checkpoint import save_checkpoint, strip_for_inference

    payload = _load(args.checkpoint)
    method = payload["method"]
    out = args.to / f"{method}.pt"
    save_checkpoint(out, strip_for_inference(payload))
    sha = sha256_file(out)
    train = payload.get("train", {})
    meta = {
        "method": method,
        "checkpoint_sha256": sha,
        "data": payload.get("data"),
        "init_from": payload.get("init_from"),  # a fine-tune's starting checkpoint (path, sha256, its data)
        "training_command": args.command,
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
    (args.to / f"{method}.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n")
    print(f"bundled {method} -> {out} ({out.stat().st_size / 1e6:.1f} MB, sha256 {sha[:16]}...)")
    return 0


def _info(args: argparse.Namespace) -> int:
    payload = _load(args.checkpoint)
    train = {k: v for k, v in payload.get("train", {}).items() if k not in ("losses", "epoch_rows")}
    print(
        json.dumps(
            {k: payload.get(k) for k in ("method", "data", "inference")} | {"train": train},
            indent=2,
            sort_keys=True,
            default=str,
        )
    )
    return 0
