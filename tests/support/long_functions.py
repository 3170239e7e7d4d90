"""Functions longer than a limit, for the house rule "no function over ~80 lines, or say why it reads better
whole". Counts from the ``def`` line to the last line of the body, signature and docstring included.

    python tests/support/long_functions.py [--limit 80] [--fail] [PATH ...]   # default: the four packages

Not a test (yet): ``--fail`` exits 1 when any function is over the limit, for a check once the tree passes it.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

PACKAGES = ("hardware", "analysis", "policies", "studyapp")


def long_functions(paths: list[Path], limit: int) -> list[tuple[int, str, str]]:
    """(lines, "file:line", qualified name) of every function over ``limit`` lines, longest first."""
    found = []
    for root in paths:
        files = [root] if root.is_file() else sorted(root.rglob("*.py"))
        for path in files:
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            found.extend(_walk(tree, path, limit, prefix=""))
    return sorted(found, reverse=True)


def _walk(node: ast.AST, path: Path, limit: int, prefix: str) -> list[tuple[int, str, str]]:
    out = []
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            name = f"{prefix}{child.name}"
            n = child.end_lineno - child.lineno + 1
            if not isinstance(child, ast.ClassDef) and n > limit:
                out.append((n, f"{path}:{child.lineno}", name))
            out.extend(_walk(child, path, limit, prefix=f"{name}."))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", type=Path)
    parser.add_argument("--limit", type=int, default=80)
    parser.add_argument("--fail", action="store_true", help="exit 1 when any function is over the limit")
    args = parser.parse_args(argv)
    rows = long_functions(args.paths or [Path(p) for p in PACKAGES], args.limit)
    for n, where, name in rows:
        print(f"{n:4d}  {where}  {name}")
    return 1 if (args.fail and rows) else 0


if __name__ == "__main__":
    sys.exit(main())
