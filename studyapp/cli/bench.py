"""`studyapp bench NAME [--json]`: run one benchmark and print its figures."""

from __future__ import annotations

import argparse
import importlib
import json

from studyapp.bench import BENCHES


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a benchmark and print its figures")
    bench_sub = parser.add_subparsers(dest="bench", metavar="NAME", parser_class=type(parser))
    bench_sub.required = True
    for name, (module_name, help_text) in BENCHES.items():
        p = bench_sub.add_parser(name, help=help_text)
        p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
        p.set_defaults(func=_run, bench_module=module_name)
        importlib.import_module(module_name).add_arguments(p)  # a broken benchmark module fails loudly


def _run(args: argparse.Namespace) -> int:
    module = importlib.import_module(args.bench_module)
    result = module.run(args)
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        print(module.format_text(result))
    return 0
