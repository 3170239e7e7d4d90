"""The import graph inside ``studyapp``: no circles (imports inside functions included, since an import hidden in a
function is still a dependency), the store never reaching up into the runner, and the sweep worker loading no
store code. A circle put back anywhere fails here, naming the modules on it."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules(package: str) -> dict[str, Path]:
    return {_module_name(p): p for p in sorted((ROOT / package).rglob("*.py")) if "migrations" not in p.parts}


def _import_targets(path: Path, name: str, *, names: bool = True) -> set[str]:
    """Every dotted name the file imports, anywhere in it (relative imports made absolute): for ``from m import x``
    both ``m.x`` and ``m`` (x may be a module or a name in m), or ``m`` alone without ``names``."""
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_package else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            out.update([f"{base}.{a.name}" for a in node.names if names] + [base])
    return out


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """Every module of ``known`` that the file imports, anywhere in it."""
    out: set[str] = set()
    for t in _import_targets(path, name):
        # the longest known module the target names (a name imported from a module is that module)
        while t and t not in known:
            t = t.rpartition(".")[0]
        if t and t != name:
            out.add(t)
    return out


def import_graph(package: str = "studyapp") -> dict[str, set[str]]:
    mods = _modules(package)
    known = set(mods)
    return {name: _imports(path, name, known) for name, path in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of the graph as a list of modules (first = last), or None."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        colour[n] = GREY
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if colour.get(m) == GREY:
                return [*stack[stack.index(m) :], m]
            if colour.get(m) == WHITE:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        colour[n] = BLACK
        return None

    for n in sorted(graph):
        if colour[n] == WHITE:
            found = visit(n)
            if found:
                return found
    return None


def test_no_import_circle_inside_studyapp() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_circle_finder_sees_an_import_hidden_in_a_function(tmp_path: Path) -> None:
    # the check itself can fail: a circle of three, and an import that only a function body makes
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    f = tmp_path / "x.py"
    f.write_text("def later():\n    from studyapp.runner.trial import TrialRunner\n", encoding="utf-8")
    assert _imports(f, "studyapp.x", {"studyapp.runner.trial"}) == {"studyapp.runner.trial"}


@pytest.mark.parametrize(
    ("importer", "imported"),
    [  # the three circles this test replaced, each as the import that closed it
        ("studyapp.runner.isolated", "studyapp.runner.methods"),  # observations() lived in methods
        ("studyapp.study.outcomes", "studyapp.runner.trial"),  # END_REASONS lived in the runner
        ("studyapp.runner.registry", "studyapp.runner.session"),  # the backend registry lived in the session
    ],
)
def test_each_old_circle_put_back_would_be_found(importer: str, imported: str) -> None:
    graph = import_graph()
    assert find_cycle(graph) is None
    graph[importer].add(imported)
    assert find_cycle(graph) is not None


STORE_LAYER = (
    "studyapp.study",
    "studyapp.store",
    "studyapp.attempt",
    "studyapp.recording",
    "studyapp.status",
)


def test_the_store_never_imports_the_runner() -> None:
    graph = import_graph()
    bad = sorted(
        f"{m} -> {t}"
        for m, targets in graph.items()
        if m.startswith(STORE_LAYER)
        for t in targets
        if t.startswith(("studyapp.runner", "studyapp.tui", "studyapp.cli"))
    )
    assert not bad, bad


LEAVES = ("studyapp.attempt", "studyapp.recording")


def test_the_attempt_and_recording_modules_are_leaves() -> None:
    graph = import_graph()
    for leaf in LEAVES:
        inside = {t for t in graph[leaf] if t not in ("studyapp", "studyapp.errors")}
        assert not inside, f"{leaf} imports {sorted(inside)}"


@pytest.mark.parametrize("module", ["studyapp.runner.worker", "studyapp.runner.executor"])
def test_the_executor_and_the_workers_load_no_store_code(module: str) -> None:
    probe = (
        f"import sys, {module}, json; "
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith(('sqlalchemy', 'studyapp.study', "
        "'studyapp.store', 'alembic')))))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]", f"{module} loads {out.stdout.strip()}"


FACES = ("studyapp.cli", "studyapp.tui")
BEHIND_THE_HEADLESS_LAYER = ("hardware", "policies")


def face_reaches(modules: dict[str, Path] | None = None) -> list[str]:
    """``face -> target`` for every import of a device or policy module by a face, anywhere in the face's file."""
    modules = _modules("studyapp") if modules is None else modules
    return sorted(
        f"{name} -> {t}"
        for name, path in modules.items()
        if name.startswith(FACES)
        for t in _import_targets(path, name, names=False)
        if t.split(".")[0] in BEHIND_THE_HEADLESS_LAYER
    )


# Reaches still to be moved by whoever owns the face module, each with the headless name to use instead. An entry
# that no longer happens fails below, so this list only shrinks; empty, the check is whole.
PENDING_FACE_REACHES: set[str] = set()


def test_the_faces_call_headless_operations_not_devices_or_policies() -> None:
    # The CLI and the app are faces over studyapp's headless operations (and protocols' and analysis' pure
    # ones): an operation only a face can reach is one the other face cannot offer without copying it.
    reaches = face_reaches()
    gone = sorted(PENDING_FACE_REACHES - set(reaches))
    assert not gone, f"moved at last: take these out of PENDING_FACE_REACHES: {gone}"
    bad = [r for r in reaches if r not in PENDING_FACE_REACHES]
    assert not bad, (
        "a face imports past the headless layer (move the operation into studyapp/): " + ", ".join(bad)
    )


def test_the_face_check_sees_an_import_hidden_in_a_function(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text(
        "def later():\n    from hardware.sim.world import PyBulletWorld\n    import policies\n",
        encoding="utf-8",
    )
    g = tmp_path / "y.py"
    g.write_text("from studyapp.simulation import snapshot\nimport protocols.vocabulary\n", encoding="utf-8")
    reaches = face_reaches({"studyapp.cli.x": f, "studyapp.cli.y": g, "studyapp.simulation": f})
    assert reaches == ["studyapp.cli.x -> hardware.sim.world", "studyapp.cli.x -> policies"]
