"""`studyapp checkpoint bundle|info`: ship a trained checkpoint with the app (EMA weights only, with provenance);
the operations: studyapp.checkpoints."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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


def _bundle(args: argparse.Namespace) -> int:
    from studyapp.checkpoints import bundle

    b = bundle(args.checkpoint, args.to, command=args.command)
    size_mb = b.checkpoint.stat().st_size / 1e6
    print(f"bundled {b.method} -> {b.checkpoint} ({size_mb:.1f} MB, sha256 {b.sha256[:16]}...)")
    return 0


def _info(args: argparse.Namespace) -> int:
    from studyapp.checkpoints import describe

    print(json.dumps(describe(args.checkpoint), indent=2, sort_keys=True, default=str))
    return 0
